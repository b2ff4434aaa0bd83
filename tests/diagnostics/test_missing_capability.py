"""Every diagnostic entry point says in one line which capability a policy lacks, instead of failing:
the HTTP API (422, the line as ``detail``), the Session calls the viewer's panels make, and the
``workbench`` diagnostics commands (exit status 2, the line on stderr).

The policy is a real minimal :class:`DiagnosablePolicy` written here: it predicts one fixed chunk
and offers no capability at all (no batched inference, attention capture, saliency, patch grid,
depth input or latency profile), so every entry point meets the first capability it needs missing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stereopatch.core.types import Observation
from workbench.diagnostics.contract import (Capability, CameraSpec, DiagnosablePolicy, MissingCapability,
                                            ObservationSpec, TokenLayout, TokenSlot)
from workbench.diagnostics.stereopatch_paths import FrameAnalysis

ROOT = Path(__file__).resolve().parents[2] / "sample_data"
EPISODES = ROOT / "episodes" / "stack_extract"
EID = "stack_extract:episode_000000"
WHY = "it predicts one fixed chunk"


def line(cap: Capability) -> str:
    return f"policy 'fixed' lacks {cap.value}: {WHY}"


class FixedChunkPolicy:
    """The action chunk is a fixed (3, 4) array whatever the observation; no capability."""

    name = "fixed"
    chunk = np.arange(12, dtype=np.float32).reshape(3, 4) / 10

    def observation_spec(self) -> ObservationSpec:
        return ObservationSpec(cameras=(CameraSpec("rgb", (160, 320, 3), has_depth=True),), state_dim=4,
                               action_dim=4)

    def capabilities(self) -> frozenset[Capability]:
        return frozenset()

    def lacks(self, capability: Capability) -> str:
        return WHY

    def token_layout(self) -> TokenLayout:
        return TokenLayout((TokenSlot("other"),))

    def attention_layout(self) -> TokenLayout:
        return TokenLayout(())

    def predictor(self, steps=None, hold=None):
        raise AssertionError("the entry point must check BATCHED before asking for a predictor")

    def sample_noise(self, n, seed, steps=None):
        return None

    def analyze(self, obs: Observation, *, noise=None, seed=0, steps=None, units="normalized", with_points=True,
                saliency=True):
        assert not saliency, "the entry point must check SALIENCY before asking for it"
        return FrameAnalysis(actions_normalized=self.chunk, actions=self.chunk, attention=None, saliency=None,
                             trace=None)

    def saliency(self, obs, **kw):
        raise AssertionError("the entry point must check SALIENCY before asking")

    def profile(self, obs, **kw):
        raise AssertionError("the entry point must check LATENCY before asking")


@pytest.fixture(scope="module")
def session():
    from workbench.session import PolicyEntry, Session

    s = Session([], [EPISODES], data_roots=[ROOT], feature_cache=False)
    s.policies["fixed"] = PolicyEntry(name="fixed", path=ROOT, info={"state_dim": 4}, policy=FixedChunkPolicy())
    return s


def test_the_policy_is_the_contract():
    from workbench.diagnostics.adapter import as_diagnosable

    pol = FixedChunkPolicy()
    assert isinstance(pol, DiagnosablePolicy) and as_diagnosable(pol) is pol and not pol.capabilities()


# (route, body, capability named): every diagnostics route
ROUTES = [
    ("attention", {"policy": "fixed", "episode": EID, "frame": 1}, Capability.ATTENTION),
    ("saliency", {"policy": "fixed", "episode": EID, "frame": 1}, Capability.SALIENCY),
    ("swap", {"policy": "fixed", "base": {"episode": EID, "frame": 1}, "donor": {"episode": EID, "frame": 2}},
     Capability.BATCHED),
    ("swap", {"policy": "fixed", "auto": True}, Capability.BATCHED),
    ("support", {"policies": ["fixed"], "episode": EID, "frame": 1, "box": [100, 40, 140, 80]}, Capability.SALIENCY),
    ("profile", {"policy": "fixed", "episode": EID, "frame": 1, "reps": 1, "warmup": 0}, Capability.LATENCY),
    ("depth-edit", {"policy": "fixed", "episodes": [EID], "frames": [3]}, Capability.BATCHED),
    ("deletion", {"policy": "fixed", "episodes": [EID], "frames": [3]}, Capability.SALIENCY),
]


def test_every_route_answers_422_with_the_line(session):
    from fastapi.testclient import TestClient

    from workbench.api import ApiConfig, create_app

    with TestClient(create_app(session, ApiConfig(version="test", viewer_url="http://127.0.0.1:1/"))) as c:
        for route, body, cap in ROUTES:
            r = c.post(f"/api/diagnostics/{route}", json=body)
            assert r.status_code == 422, (route, r.text)
            assert r.json()["detail"] == line(cap), route
        r = c.get(f"/api/episodes/{EID}/frames/1", params={"policy": "fixed"})  # the frame with its analysis
        assert r.status_code == 422 and r.json()["detail"] == line(Capability.SALIENCY), r.text


def test_every_panel_call_of_the_session_names_the_capability(session):
    calls = {
        "analysis (attention, saliency, compare panels)": (lambda: session.analysis("fixed", EID, 1), Capability.SALIENCY),
        "saliency timeline": (lambda: session.saliency_timeline("fixed", EID), Capability.SALIENCY),
        "swap": (lambda: session.swap("fixed", (EID, 1), (EID, 2)), Capability.BATCHED),
        "automatic swaps": (lambda: session.auto_swaps("fixed"), Capability.BATCHED),
        "support": (lambda: session.support(["fixed"], EID, 1, (100, 40, 140, 80)), Capability.SALIENCY),
        "latency": (lambda: session.profile("fixed", EID, 1, reps=1, warmup=0), Capability.LATENCY),
        "depth edit": (lambda: session.depth_edit("fixed", [EID], frames=[3]), Capability.BATCHED),
        "deletion": (lambda: session.deletion("fixed", [EID], frames=[3]), Capability.SALIENCY),
    }
    for what, (fn, cap) in calls.items():
        with pytest.raises(MissingCapability) as e:
            fn()
        assert str(e.value) == line(cap), what
        assert e.value.status == 422
    # the timeline's frame change needs no capability: the prediction is the policy's chunk
    np.testing.assert_array_equal(session.prediction("fixed", EID, 1).actions, FixedChunkPolicy.chunk)


# (command, keywords, capability named): every diagnostics command, called with the policy object
COMMANDS = [
    ("attention", {}, Capability.ATTENTION),
    ("saliency", {}, Capability.SALIENCY),
    ("support", {"box": (100.0, 40.0, 140.0, 80.0)}, Capability.SALIENCY),
    ("swap", {"donor_episode": "1", "donor_frame": 2}, Capability.BATCHED),
    ("profile", {"reps": 1, "warmup": 0}, Capability.LATENCY),
    ("depth_edit", {"frames": (3,)}, Capability.BATCHED),
    ("deletion", {"frames": (3,)}, Capability.SALIENCY),
]


@pytest.mark.parametrize("command, kw, cap", COMMANDS, ids=[c for c, _, _ in COMMANDS])
def test_every_command_exits_2_with_the_line(capsys, command, kw, cap):
    from workbench.commands import diagnostics

    pol = FixedChunkPolicy()
    fn = getattr(diagnostics, command)
    rc = fn((pol,) if command == "support" else pol, str(EPISODES), **kw)
    err = capsys.readouterr().err
    name = command.replace("_", "-")
    assert rc == 2 and err == f"workbench {name}: {line(cap)}\n", err
