"""LeRobot ACT and Diffusion Policy through the policy server, for real: tiny policies built by
LeRobot's own classes in .venv-lerobot (tests/lerobot/lerobot_tiny.py, with LeRobot's own answers),
saved as pretrained_model folders, served by ``workbench policy serve-lerobot`` (the server package's
LeRobot adapter in .venv-lerobot, a separate process) and inspected and rolled out from here through
the project's client (RemotePolicy), its chunk executor and the diagnostics contract."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from process_helpers import stop

ROOT = Path(__file__).resolve().parents[2]
LEROBOT_PY = ROOT / ".venv-lerobot" / "bin" / "python"
TINY = Path(__file__).with_name("lerobot_tiny.py")
READY = LEROBOT_PY.exists() and (ROOT / ".venv-lerobot" / ".installed").exists()
needs_lerobot = pytest.mark.skipif(not READY, reason="no .venv-lerobot with LeRobot 0.4.4 (bash scripts/lerobot_env.sh "
                                                     "builds it; `make test` runs it before these tests)")
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
TOL = 1e-5


def _tiny(cmd: str, kind: str, out: Path) -> dict:
    r = subprocess.run([str(LEROBOT_PY), str(TINY), cmd, kind, str(out)], capture_output=True, text=True, env=ENV,
                       timeout=600, cwd=str(ROOT))
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def _serve(folder: Path, *extra: str) -> tuple[subprocess.Popen, dict]:
    p = subprocess.Popen([sys.executable, "-m", "workbench.cli", "policy", "serve-lerobot", "--checkpoint", str(folder),
                          "--threads", "1", *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=ENV, cwd=str(ROOT))
    line = p.stdout.readline()
    if not line:
        p.wait(30)
        raise AssertionError(f"serve-lerobot did not start: {p.stderr.read()[-3000:]}")
    return p, json.loads(line)


class Tiny:
    def __init__(self, kind: str, root: Path):
        self.kind, self.dir = kind, root / kind
        self.built = _tiny("all", kind, self.dir)  # build, LeRobot's answers, and the in-process checks
        self.check = self.built["check"]
        self.ref = dict(np.load(self.dir / "reference.npz"))
        self.proc, self.info = _serve(self.dir / "pretrained_model", *(("--no-token",) if kind == "diffusion" else ()))
        from stereopatch.remote.client import RemotePolicy

        url = self.info["url"] + (f"?token-file={self.info['token_file']}" if self.info["token_file"] else "")
        self.remote = RemotePolicy(url)

    def obs(self, prefix: str):
        from stereopatch.core.types import Observation

        r = self.ref
        return Observation(rgb=r[f"{prefix}.rgb"], depth=r[f"{prefix}.depth"], wrist=r[f"{prefix}.wrist"],
                           state=r[f"{prefix}.state"])

    def close(self):
        self.remote.close()
        stop(self.proc, wait_s=15)


@pytest.fixture(scope="module")
def act(tmp_path_factory):
    t = Tiny("act", tmp_path_factory.mktemp("lerobot"))
    yield t
    t.close()


@pytest.fixture(scope="module")
def dp(tmp_path_factory):
    t = Tiny("diffusion", tmp_path_factory.mktemp("lerobot"))
    yield t
    t.close()


# ---------------------------------------------------------------------------------------------- ACT


@needs_lerobot
def test_act_hello_spec_and_token_layout(act):
    r = act.remote
    assert act.info["policy"].startswith("lerobot-act") and act.info["token_file"]
    assert {"batched", "attention", "saliency", "depth_input", "profile", "normalized_actions"} <= r.capabilities
    assert "seeded" not in r.capabilities
    cams = {c["name"]: c for c in r.spec["cameras"]}
    assert cams["rgb"]["image_shape"] == [64, 96, 3] and cams["rgb"]["has_depth"]
    assert cams["wrist"]["image_shape"] == [32, 32, 3] and not cams["wrist"]["has_depth"]
    assert (r.chunk, r.action_dim, r.state_dim) == (10, 4, 4)
    assert r.cfg.n_action_steps == 5 and r.cfg.temporal_ensemble is None
    assert r.spec["state_names"] == ["x", "y", "z", "opening"] and r.spec["action_names"] == ["x", "y", "z", "gripper"]
    dq = r.spec["extras"]["depth_image"]  # the training dataset's quantiser, read from its meta/info.json
    assert (dq["feature"], dq["camera"], dq["depth_max"], dq["shift"]) == ("observation.images.depth", "rgb", 4.0, 1.0)
    assert r.spec["extras"]["lacks"]["seeded"].startswith("ACT is deterministic")
    assert r.spec["normalization"]["mode"] == "meanstd" and len(r.spec["normalization"]["action"]["std"]) == 4
    assert r.features().stats_problems() == []  # the contract check finds the processor's statistics whole
    lay = r.token_layout  # [latent, state, rgb grid, depth grid, wrist grid] in LeRobot's memory order
    grids = {(g["camera"], g["stream"]): g["grid"] for g in lay["grids"]}
    assert grids == {("rgb", None): [2, 3], ("rgb", "depth"): [2, 3], ("wrist", None): [1, 1]}
    assert [s["kind"] for s in lay["slots"][:2]] == ["latent", "state"]
    assert lay["slots"][2] == {"kind": "camera_cell", "camera": "rgb", "cell": [0, 0], "stream": None, "step": 0}
    assert lay["slots"][7]["cell"] == [1, 2] and lay["slots"][8]["stream"] == "depth"
    assert lay["length"] == 2 + 6 + 6 + 1 and r.spec["extras"]["backbone_stride"] == 32


@needs_lerobot
def test_act_actions_equal_lerobot_select_action(act):
    n = act.built["n_action_steps"]
    obs = [act.obs(f"obs.{i}") for i in range(3)]
    A, An, _ = act.remote.infer_batch(obs)  # one request, batch 3
    for i in range(3):
        ref = act.ref[f"select.{i}"]
        assert np.abs(A[i, :n] - ref).max() <= TOL, (i, np.abs(A[i, :n] - ref).max())
        one = act.remote.infer(obs[i]).actions  # alone = in the batch
        np.testing.assert_allclose(one, A[i], atol=TOL, rtol=0)
    assert np.abs(A).max() > 0.05 and An.shape == A.shape and not np.allclose(An, A)


@needs_lerobot
def test_act_per_head_attention_sums_to_one_and_averages_to_mha(act):
    cap = act.remote.capture(act.obs("obs.0"))
    L = cap["token_layout"]["length"]
    names = [la["name"] for la in cap["layers"]]
    assert names == ["encoder.layers.0.self_attn", "encoder.layers.1.self_attn", "decoder.layers.0.multihead_attn",
                     "decoder.layers.1.multihead_attn"]
    for la in cap["layers"]:
        w = la["weights"]
        assert w.shape == ((4, L, L) if la["kind"] == "self" else (4, 10, L)), (la["name"], w.shape)
        assert np.abs(w.sum(-1) - 1).max() <= TOL
        avg = act.ref[f"mha_avg.{la['name']}"]  # nn.MultiheadAttention's own head average, in LeRobot's forward
        assert np.abs(w.mean(0) - avg).max() <= TOL, la["name"]
        assert np.abs(w - w.mean(0)).max() > 1e-3  # heads differ: per head, not the average repeated
    np.testing.assert_allclose(cap["actions"][0], act.remote.infer(act.obs("obs.0")).actions, atol=TOL, rtol=0)


@needs_lerobot
def test_act_rollout_capture_on_equals_off_and_lerobot_step_for_step(act):
    """The project's chunk executor over the protocol equals LeRobot's select_action rollout (queue of
    n_action_steps), with capture and saliency requests between the steps or without."""
    from stereopatch.evaluation.controllers import PolicyController

    def rollout(capture: bool) -> np.ndarray:
        ctl = PolicyController(act.remote, name="lerobot_act")
        ctl.reset(seed=0)
        out = []
        for t in range(12):
            o = act.obs(f"roll.{t}")
            if capture:
                act.remote.capture(o)
                act.remote.saliency_maps(o)
            out.append(ctl.act(o))
        return np.stack(out)

    on, off = rollout(True), rollout(False)
    assert np.array_equal(on, off)
    assert np.abs(off - act.ref["rollout"]).max() <= TOL
    # temporal ensembling on this side (a chunk every step, k = 0.01) = LeRobot's ACTTemporalEnsembler
    ctl = PolicyController(act.remote, mode="ensemble", n_action_steps=1, k=0.01, name="lerobot_act")
    ctl.reset(seed=0)
    ens = np.stack([ctl.act(act.obs(f"roll.{t}")) for t in range(12)])
    assert np.abs(ens - act.ref["rollout_ensemble"]).max() <= TOL and np.abs(ens - off).max() > 1e-3


@needs_lerobot
def test_act_in_the_workbench_contract(act):
    """The diagnostics contract over the served LeRobot ACT: one frame's analysis keeps every layer
    with its layout; saliency reaches each camera image, the depth map and the state; profile stages."""
    from workbench.diagnostics.adapter import as_diagnosable

    d = as_diagnosable(act.remote)
    fa = d.analyze(act.obs("obs.1"), units="normalized")
    assert len(fa.layers) == 4 and fa.layout is not None and len(fa.layout.slots) == 15
    # the encoder's self-attention from each RGB cell over the depth cells: the attention panels' maps
    alpha = fa.attention.alpha
    assert alpha.shape == (2, 4, 6, 6) and fa.attention.grid == (2, 3) and np.abs(alpha.sum(-1) - 1).max() <= TOL
    w = fa.layers[1]["weights"][:, 2:8, 8:14]  # rows: rgb cells (slots 2-7), columns: depth cells (8-13)
    np.testing.assert_allclose(alpha[1], w / w.sum(-1, keepdims=True), atol=TOL, rtol=0)
    sal = act.remote.saliency_maps(act.obs("obs.1"))
    assert set(sal["images"]) == {"rgb", "wrist"} and sal["images"]["rgb"].shape == (64, 96, 3)
    assert sal["depth"]["rgb"].shape == (64, 96) and np.abs(sal["depth"]["rgb"]).sum() > 0
    assert all(np.abs(g).sum() > 0 for g in sal["images"].values()) and np.abs(sal["state"]).sum() > 0
    np.testing.assert_allclose(sal["actions"][0], act.remote.infer(act.obs("obs.1")).actions, atol=TOL, rtol=0)
    prof = act.remote.profile_stages(act.obs("obs.1"), repeats=2)
    assert {"preprocessor", "backbone", "encoder", "decoder", "postprocessor"} <= {s["name"] for s in prof["stages"]}


@needs_lerobot
def test_act_capture_leaves_lerobot_queue_and_ensembler_untouched(act):
    """In LeRobot's environment: capture, saliency and profile between LeRobot's own select_action
    calls change nothing, with the action queue and with temporal ensembling."""
    res = act.check
    assert res["queue_rollout_max_abs_diff"] == 0.0 and res["ensemble_rollout_max_abs_diff"] == 0.0


# ----------------------------------------------------------------------------------- Diffusion Policy


@needs_lerobot
def test_dp_seeded_actions_equal_lerobot_select_action(dp):
    r = dp.remote
    assert {"seeded", "attention", "saliency", "depth_input"} <= r.capabilities and "batched" not in r.capabilities
    assert (r.chunk, r.cfg.n_action_steps) == (4, 4) and r.spec["extras"]["n_obs_steps"] == 2
    obs = [dp.obs(f"obs.{i}") for i in range(3)]
    A, _, _ = r.infer_batch(obs, seed=7)
    for i in range(3):
        assert np.abs(A[i] - dp.ref[f"select.{i}"]).max() <= TOL, i
    np.testing.assert_array_equal(r.infer_batch(obs[1:2], seed=7)[0][0], A[1])  # alone = in the batch
    assert np.abs(r.infer_batch(obs[:1], seed=8)[0][0] - A[0]).max() > 1e-3  # the seed is the sampler's noise


@needs_lerobot
def test_dp_rollout_with_history_equals_lerobot_select_action_step_for_step(dp):
    """n_obs_steps = 2: the project's chunk executor over the protocol sends each chunk's request the
    previous step's observation (the server keeps none) and equals LeRobot's own select_action rollout
    (observation queue filled with the first observation after reset, a chunk when the action queue is
    empty) over three chunks, with the seeds the executor draws; a reset forgets the last episode's
    steps; capture and saliency requests between the steps (with a history of their own) change
    nothing."""
    from stereopatch.evaluation.controllers import PolicyController

    r, ref = dp.remote, dp.ref["rollout"]
    assert "history" in r.capabilities and r.n_obs_steps == 2
    ctl = PolicyController(r, name="lerobot_dp")
    assert ctl.executor.n_action_steps == 4 and len(ref) == 12

    def rollout(diagnose: bool, steps: int = 12) -> np.ndarray:
        out = []
        for t in range(steps):
            o = dp.obs(f"roll.{t}")
            if diagnose:  # a recorded frame with its own previous frame, and one given none
                r.capture(dp.obs("obs.1"), seed=3, history=[dp.obs("obs.0")])
                r.saliency_maps(dp.obs("obs.2"), seed=3)
            out.append(ctl.act(o))
        return np.stack(out)

    ctl.reset(seed=0)
    rollout(False, steps=6)  # an episode cut short: its steps must not reach the next one
    ctl.reset(seed=0)
    off = rollout(False)
    assert np.abs(off - ref).max() <= TOL, np.abs(off - ref).max(axis=1)
    ctl.reset(seed=0)
    assert np.array_equal(rollout(True), off)
    # without the history the second and third chunks would differ (the frame repeated)
    seeds = [int(s) for s in dp.ref["rollout_seeds"]]
    alone = r.infer_batch([dp.obs("roll.4")], seed=seeds[1])[0][0]
    assert np.abs(alone - ref[4:8]).max() > 1e-3
    with_prev = r.infer_batch([dp.obs("roll.4")], seed=seeds[1], history=[[dp.obs("roll.3")]])[0][0]
    assert np.abs(with_prev - ref[4:8]).max() <= TOL
    # a diagnostic call's history: the recorded frame before it (else the frame repeated, = no history)
    cap = r.capture(dp.obs("roll.4"), seed=seeds[1], history=[dp.obs("roll.3")])
    np.testing.assert_allclose(cap["actions"][0], ref[4:8], atol=TOL, rtol=0)
    sal = r.saliency_maps(dp.obs("roll.4"), seed=seeds[1], history=[dp.obs("roll.3")])
    np.testing.assert_allclose(sal["actions"][0], ref[4:8], atol=TOL, rtol=0)
    np.testing.assert_allclose(r.capture(dp.obs("roll.4"), seed=seeds[1])["actions"][0], alone, atol=TOL, rtol=0)


@needs_lerobot
def test_dp_spatial_softmax_maps_and_keypoints(dp):
    cap = dp.remote.capture(dp.obs("obs.0"), seed=7)
    lay = cap["token_layout"]
    grids = {(g["camera"], g["stream"]): tuple(g["grid"]) for g in lay["grids"]}
    assert grids == {("rgb", None): (2, 3), ("rgb", "depth"): (2, 3)}  # the 48 x 80 centre crop's feature grid
    assert [la["name"] for la in cap["layers"]] == ["spatial_softmax:rgb", "spatial_softmax:rgb:depth"]
    start = 0
    for la, key in zip(cap["layers"], ("observation.images.rgb", "observation.images.depth")):
        w = la["weights"]
        assert w.shape == (1, 8, lay["length"]) and np.abs(w.sum(-1) - 1).max() <= TOL
        m = w[0, :, start:start + 6]
        assert np.abs(m.sum(-1) - 1).max() <= TOL
        gy, gx = np.meshgrid(np.linspace(-1, 1, 2), np.linspace(-1, 1, 3), indexing="ij")
        xy = np.stack([m @ gx.reshape(-1), m @ gy.reshape(-1)], -1)  # expected position = LeRobot's keypoints
        assert np.abs(xy - dp.ref[f"keypoints.{key}"]).max() <= TOL
        start += 6
    np.testing.assert_allclose(cap["actions"][0], dp.ref["select.0"], atol=TOL, rtol=0)
    res = dp.check
    assert res["queue_rollout_max_abs_diff"] == 0.0
    kp = np.asarray(res["keypoints"]["rgb"])  # pixels of the 64 x 96 image, inside the centre crop
    assert kp.shape == (8, 2) and (kp[:, 0] >= 8 - 0.5).all() and (kp[:, 0] <= 88 - 0.5).all()
    assert (kp[:, 1] >= 8 - 0.5).all() and (kp[:, 1] <= 56 - 0.5).all()


@needs_lerobot
def test_dp_saliency_through_the_sampler_from_a_fixed_seed(dp):
    o = dp.obs("obs.2")
    s1 = dp.remote.saliency_maps(o, seed=3)
    s2 = dp.remote.saliency_maps(o, seed=3)
    s3 = dp.remote.saliency_maps(o, seed=4)
    g1, g2, g3 = s1["images"]["rgb"], s2["images"]["rgb"], s3["images"]["rgb"]
    assert g1.shape == (64, 96, 3) and np.abs(g1).sum() > 0 and np.array_equal(g1, g2)
    assert not np.allclose(g1, g3)
    assert np.abs(s1["depth"]["rgb"]).sum() > 0 and np.abs(s1["state"]).sum() > 0
    # outside the centre crop the sampler never sees the image: no gradient there
    assert np.abs(g1[:8]).sum() == 0 and np.abs(g1[:, :8]).sum() == 0 and np.abs(g1[8:56, 8:88]).sum() > 0
    np.testing.assert_allclose(s1["actions"][0], dp.remote.infer_batch([o], seed=3)[0][0], atol=TOL, rtol=0)


# ------------------------------------------------------------------------------------ bad checkpoints


@needs_lerobot
def test_pickle_checkpoint_refused(act, tmp_path):
    bad = tmp_path / "pretrained_model"
    shutil.copytree(act.dir / "pretrained_model", bad)
    (bad / "optimizer_state.pt").write_bytes(b"\x80\x04N.")
    r = subprocess.run([sys.executable, "-m", "workbench.cli", "policy", "serve-lerobot", "--checkpoint", str(bad)],
                       capture_output=True, text=True, env=ENV, timeout=60, cwd=str(ROOT))
    assert r.returncode == 2 and "optimizer_state.pt" in r.stderr and "pickle" in r.stderr and not r.stdout
    # the server package's own entry point in LeRobot's environment refuses it the same way
    r = subprocess.run([str(LEROBOT_PY), "-m", "stereopatch_policy_server.lerobot", "--checkpoint", str(bad)],
                       capture_output=True, text=True, env=ENV, timeout=120)
    assert r.returncode == 2 and "pickle" in r.stderr and "refused" in r.stderr
    (bad / "optimizer_state.pt").unlink()
    (bad / "model.safetensors").unlink()
    r = subprocess.run([sys.executable, "-m", "workbench.cli", "policy", "serve-lerobot", "--checkpoint", str(bad)],
                       capture_output=True, text=True, env=ENV, timeout=60, cwd=str(ROOT))
    assert r.returncode == 2 and "model.safetensors missing" in r.stderr


def test_depth_image_is_the_exports_lerobot_profile(rng):
    """The server turns metric depth into exactly the frame the lerobot-0.4 export profile writes."""
    from stereopatch.data.exporters.lerobot import depth_image
    from stereopatch_policy_server.lerobot import DEFAULT_DEPTH_IMAGE, depth_to_image

    d = rng.uniform(0.0, 12.0, (40, 50)).astype(np.float32)
    d[0, :5] = [0.0, -1.0, np.nan, np.inf, 10.0]
    for q in (dict(DEFAULT_DEPTH_IMAGE), {"depth_min": 0.05, "depth_max": 4.0, "shift": 1.0, "use_log": True}):
        q = {k: v for k, v in q.items() if k != "bits"}
        np.testing.assert_array_equal(depth_to_image(d, q), depth_image(d, q))


def test_serve_lerobot_without_the_environment_says_what_to_do(tmp_path):
    folder = tmp_path / "pretrained_model"
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps({"type": "act"}))
    (folder / "model.safetensors").write_bytes(b"")
    r = subprocess.run([sys.executable, "-m", "workbench.cli", "policy", "serve-lerobot", "--checkpoint", str(folder),
                        "--python", str(tmp_path / "no-such-python")], capture_output=True, text=True, env=ENV,
                       timeout=60, cwd=str(ROOT))
    assert r.returncode == 2 and "not an executable Python" in r.stderr
    (folder / "config.json").write_text(json.dumps({"type": "pi0"}))
    r = subprocess.run([sys.executable, "-m", "workbench.cli", "policy", "serve-lerobot", "--checkpoint", str(folder)],
                       capture_output=True, text=True, env=ENV, timeout=60, cwd=str(ROOT))
    assert r.returncode == 2 and "policy type 'pi0' is not served (supported: act, diffusion)" in r.stderr
    r = subprocess.run([sys.executable, "-m", "workbench.cli", "policy", "serve-lerobot", "--help"], capture_output=True,
                       text=True, env=ENV, timeout=60, cwd=str(ROOT))
    assert r.returncode == 0 and "--checkpoint" in r.stdout and ".venv-lerobot" in r.stdout
