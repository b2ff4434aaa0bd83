"""The policy contract: the bundled StereoPatch policies satisfy it with real data (token layouts
against the tensors the model builds, the spec against a sample episode), and a policy that lacks a
capability gets the one-line ``policy X lacks ...`` error from the engine and from the API."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from stereopatch.core.types import Observation
from workbench.diagnostics.adapter import StereoPatchDiagnosable, as_diagnosable
from workbench.diagnostics.contract import (BatchedPredictor, Capability, CameraSpec, DiagnosablePolicy,
                                            MissingCapability, ObservationSpec, TokenLayout, TokenSlot)
from workbench.diagnostics.engine import (FrameAnalysis, analyze_frame, frame_attention, frame_saliency,
                                          frame_tokens, predict_fn)

ROOT = Path(__file__).resolve().parents[2] / "sample_data"
EID = "stack_extract:episode_000000"


class MeanColourPolicy:
    """A real minimal policy outside the bundle: the action chunk is a fixed linear map of the scene
    image's mean colour (in [0, 1]) and the state, one step long. It offers batched inference only:
    no attention capture, no saliency, no patch grid, no depth input."""

    name = "mean_colour"

    def __init__(self, state_dim: int = 4, action_dim: int = 4, hw: tuple[int, int] = (160, 320)):
        rng = np.random.default_rng(0)
        self.M = rng.normal(size=(action_dim, 3 + state_dim))
        self.b = rng.normal(size=action_dim)
        self.state_dim, self.action_dim, self.hw = state_dim, action_dim, hw

    def act(self, obs: list[Observation]) -> np.ndarray:  # (B, 1, A) robot units
        x = np.stack([np.concatenate([o.rgb.reshape(-1, 3).mean(0) / 255.0, np.asarray(o.state, float)]) for o in obs])
        return (x @ self.M.T + self.b)[:, None, :]

    def observation_spec(self) -> ObservationSpec:
        return ObservationSpec(cameras=(CameraSpec("rgb", (*self.hw, 3)),), state_dim=self.state_dim,
                               action_dim=self.action_dim)

    def capabilities(self) -> frozenset[Capability]:
        return frozenset({Capability.BATCHED, Capability.SWAPS_RGB})

    def lacks(self, capability: Capability) -> str:
        return "it reads only the mean colour of the image"

    def token_layout(self) -> TokenLayout:
        return TokenLayout((TokenSlot("other"), TokenSlot("state")))

    def attention_layout(self) -> TokenLayout:
        return TokenLayout(())

    def predictor(self, steps=None, hold=None):
        return BatchedPredictor(lambda obs, noise: (self.act(obs), self.act(obs)), hold)

    def sample_noise(self, n, seed, steps=None):
        return None

    def analyze(self, obs, *, noise=None, seed=0, steps=None, units="normalized", with_points=True, saliency=True):
        A = self.act([obs])[0].astype(np.float32)
        return FrameAnalysis(actions_normalized=A, actions=A, attention=None, saliency=None, trace=None)

    def saliency(self, obs, **kw):
        raise AssertionError("the engine must check the capability before asking")

    def profile(self, obs, **kw):
        raise AssertionError("the engine must check the capability before asking")


@pytest.fixture(scope="module")
def session():
    from workbench.session import PolicyEntry, Session

    s = Session([ROOT / "policies" / n for n in ("stereopatch_act", "stereopatch_dp", "appearance_act")],
                [ROOT / "episodes" / "stack_extract"], data_roots=[ROOT], feature_cache=False)
    s.policies["mean_colour"] = PolicyEntry(name="mean_colour", path=ROOT, info={"state_dim": 4},
                                            policy=MeanColourPolicy())
    return s


@pytest.fixture(scope="module")
def obs(session):
    return session.observation(EID, 5)


@pytest.mark.parametrize("name", ["stereopatch_act", "stereopatch_dp"])
def test_bundled_policies_satisfy_the_contract(session, obs, name):
    pol = session.policy(name)
    d = as_diagnosable(pol)
    assert isinstance(d, DiagnosablePolicy) and isinstance(d, StereoPatchDiagnosable)
    assert as_diagnosable(pol) is d and as_diagnosable(d) is d  # wrapped once
    assert not isinstance(pol, DiagnosablePolicy)  # the raw Policy is not the contract itself
    assert set(Capability) == d.capabilities()  # the fused StereoPatch policies offer everything

    # the spec against a sample episode's arrays
    spec, ep = d.observation_spec(), session.episode(EID)
    assert spec.camera("rgb").image_shape == ep.array("rgb").shape[1:] == obs.rgb.shape
    assert spec.camera("rgb").has_depth and ep.array("depth").shape[1:] == spec.camera("rgb").image_shape[:2]
    assert spec.camera("wrist").image_shape == ep.array("wrist").shape[1:] and not spec.camera("wrist").has_depth
    assert spec.state_dim == ep.array("state").shape[1] and spec.action_dim == ep.array("action").shape[1]
    assert spec.grid == (10, 20)

    # the captured attention: its keys are the scene camera's cells, each once
    att = frame_attention(pol, obs, with_points=False)
    al = d.attention_layout()
    assert len(al) == att.alpha.shape[-1] == att.alpha.shape[-2] == 10 * 20
    cells = al.camera_cells("rgb")
    assert len(cells) == len(set(cells)) == 200 and set(cells) == {(r, c) for r in range(10) for c in range(20)}
    np.testing.assert_array_equal(att.alpha, analyze_frame(pol, obs, with_points=False, saliency=False).attention.alpha)

    # the head's memory: O_t as the model assembles it, plus ACT's latent token in front
    tl = d.token_layout()
    ft = frame_tokens(pol, obs, capture=False)
    with torch.no_grad():
        s_n = pol.normalizer.normalize_state(ft.state)
        O = pol.obs(ft.T_sp[:, None], ft.wrist[:, None], s_n[:, None])  # (1, N_step, D)
    off = 1 if pol.head_kind == "act" else 0
    assert len(tl) == O.shape[1] + off
    assert tl.counts()["latent"] == off and (off == 0 or tl.slots[0].kind == "latent")
    if off:
        assert pol.head.latent_pos.shape[0] == 1
    pooled = tl.grids[("rgb", "rgbd")]
    assert pooled == (5, 10)  # token_pool 2 on the 10x20 grid
    mem_cells = tl.camera_cells("rgb", "rgbd")
    assert len(mem_cells) == len(set(mem_cells)) == 50
    assert set(mem_cells) == {(r, c) for r in range(5) for c in range(10)}
    wi = tl.indices("wrist") - off
    assert wi.tolist() == list(range(50, 50 + ft.wrist.shape[1]))
    torch.testing.assert_close(O[0, wi], ft.wrist[0], rtol=0, atol=0)  # the wrist tokens sit there as they are
    si = tl.indices("state") - off
    assert si.tolist() == [O.shape[1] - 1]
    with torch.no_grad():
        torch.testing.assert_close(O[0, si[0]], pol.obs.state_embed(s_n)[0])


def test_bundled_policy_without_attention(session, obs):
    pol = session.policy("appearance_act")
    d = as_diagnosable(pol)
    assert Capability.ATTENTION not in d.capabilities() and Capability.DEPTH_INPUT not in d.capabilities()
    assert not d.observation_spec().camera("rgb").has_depth
    with pytest.raises(MissingCapability) as e:
        frame_attention(pol, obs)
    msg = str(e.value)
    assert msg == ("policy 'appearance_act' lacks attention capture: its perception variant 'appearance' has no "
                   "cross-attention (only StereoPatch fusion has)")
    # the frame analysis behaves as before: actions and saliency, no attention
    a = analyze_frame(pol, obs, with_points=False)
    assert a.attention is None and a.saliency is not None and a.actions.shape == (10, 4)


def test_policy_without_capabilities_engine(obs):
    pol = MeanColourPolicy()
    assert isinstance(pol, DiagnosablePolicy) and as_diagnosable(pol) is pol
    with pytest.raises(MissingCapability) as e:
        frame_attention(pol, obs)
    assert str(e.value) == "policy 'mean_colour' lacks attention capture: it reads only the mean colour of the image"
    with pytest.raises(MissingCapability, match=r"^policy 'mean_colour' lacks input saliency: it reads only"):
        analyze_frame(pol, obs)
    with pytest.raises(MissingCapability, match="lacks input saliency"):
        frame_saliency(pol, obs)
    from workbench.diagnostics.probes import run_depth_edit
    from workbench.diagnostics.engine import profile_policy

    with pytest.raises(MissingCapability, match="^policy 'mean_colour' lacks per-stage latency"):
        profile_policy(pol, obs)
    with pytest.raises(MissingCapability, match="^policy 'mean_colour' lacks a patch grid"):
        run_depth_edit(pol, [])
    # what it does offer goes through the same entry points: the actions by its definition
    x = np.concatenate([obs.rgb.reshape(-1, 3).mean(0) / 255.0, obs.state])
    a = analyze_frame(pol, obs, saliency=False)
    np.testing.assert_allclose(a.actions[0], pol.M @ x + pol.b, rtol=1e-6)
    other = obs.replace(rgb=np.full_like(obs.rgb, 255))
    A_n, A = predict_fn(pol)([obs, other], None)
    assert A.shape == (2, 1, 4)
    np.testing.assert_allclose(A[1, 0] - A[0, 0], pol.M[:, :3] @ (1.0 - obs.rgb.reshape(-1, 3).mean(0) / 255.0))
    with pytest.raises(MissingCapability, match="lacks the diagnostics contract"):
        as_diagnosable(object())


def test_policy_without_capabilities_api(session):
    from fastapi.testclient import TestClient

    from workbench.api import ApiConfig, create_app

    with TestClient(create_app(session, ApiConfig(version="test", viewer_url="http://127.0.0.1:1/"))) as c:
        r = c.post("/api/diagnostics/attention", json={"policy": "mean_colour", "episode": EID, "frame": 0})
        assert r.status_code == 422, r.text
        assert r.json()["detail"] == ("policy 'mean_colour' lacks attention capture: it reads only the mean colour "
                                      "of the image")
        r = c.post("/api/diagnostics/saliency", json={"policy": "mean_colour", "episode": EID, "frame": 0})
        assert r.status_code == 422, r.text
        msg = r.json()["detail"]
        assert msg == "policy 'mean_colour' lacks input saliency: it reads only the mean colour of the image"
        r = c.post("/api/diagnostics/deletion", json={"policy": "mean_colour", "episodes": [EID], "frames": [3]})
        assert r.status_code == 422 and r.json()["detail"] == msg
    with pytest.raises(MissingCapability) as e:  # the latency panel's session call
        session.profile("mean_colour", EID, 0, reps=1, warmup=0)
    assert str(e.value) == "policy 'mean_colour' lacks per-stage latency: it reads only the mean colour of the image"
