"""``workbench policy check``: a policy's features against episodes and environments, for a
checkpoint folder and a policy server; every mismatch listed, exit 2; the JSON report."""

from __future__ import annotations

import json

import numpy as np
import pytest

import remote_helpers as H

from stereopatch.remote.features import Feature, PolicyFeatures
from workbench.policycheck import DataFeatures, check, env_features, episodes_features


@pytest.fixture(scope="module")
def misfit(tmp_path_factory):
    return H.save_misfit_policy(tmp_path_factory.mktemp("misfit") / "misfit_act")


def test_matching_episodes_exit_0():
    r = H.run_cli("-m", "workbench.cli", "policy", "check", "--policy", H.ACT, "--episodes", H.PICK_EPISODES)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().endswith("policy check: stereopatch_act matches episodes "
                                     f"{H.PICK_EPISODES!r} (1 episode)")
    assert "mismatch" not in r.stdout


def test_mismatching_episodes_listed_exit_2(misfit):
    r = H.run_cli("-m", "workbench.cli", "policy", "check", "--policy", misfit, "--episodes", H.PICK_EPISODES)
    assert r.returncode == 2, r.stderr
    lines = r.stdout.strip().splitlines()
    assert "mismatch: wrist: image shape differ (policy: (48, 48, 3); data: (64, 64, 3))" in lines
    assert lines[-1] == f"policy check: misfit_act does not match episodes {H.PICK_EPISODES!r} (1 episode): 1 mismatch"


def test_json_report(misfit):
    r = H.run_cli("-m", "workbench.cli", "policy", "check", "--policy", misfit, "--env", "sim:pick_place", "--json")
    assert r.returncode == 2, r.stderr
    rep = json.loads(r.stdout)
    assert rep["ok"] is False and rep["policy"] == "misfit_act" and rep["data"].startswith("sim:pick_place")
    assert [m["feature"] for m in rep["mismatches"]] == ["wrist"]
    assert rep["mismatches"][0] == {"feature": "wrist", "problem": "image shape differ", "policy": "(48, 48, 3)",
                                    "data": "(64, 64, 3)"}
    feats = {f["key"]: f for f in rep["data_features"]["features"]}
    assert feats["state"]["names"] == ["x", "y", "z", "opening"] and feats["rgb"]["camera"] == "left"


def test_remote_policy_against_the_simulator_exit_0(server):
    r = H.run_cli("-m", "workbench.cli", "policy", "check", "--policy", server.url, "--env", "sim:pick_place", "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["ok"] is True and rep["mismatches"] == [] and rep["policy"] == "stereopatch_act"
    assert rep["policy_features"]["extras"]["url"] == server.url


def test_bad_input_is_one_line(tmp_path):
    r = H.run_cli("-m", "workbench.cli", "policy", "check", "--policy", H.ACT, "--episodes", str(tmp_path / "none"))
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0
    assert "does not exist" in r.stderr
    r = H.run_cli("-m", "workbench.cli", "policy", "check", "--policy", H.ACT)
    assert r.returncode != 0 and "give one of --episodes DIR and --env" in r.stderr
    r = H.run_cli("-m", "workbench.cli", "policy", "check", "--policy", "ws://127.0.0.1:1", "--env", "sim:pick_place")
    assert r.returncode == 2 and "cannot open policy 'ws://127.0.0.1:1'" in r.stderr and "unreachable" in r.stderr


def _feats(**over) -> PolicyFeatures:
    base = dict(name="p", chunk=10, stats_mode="meanstd",
                inputs=(Feature("rgb", (160, 320, 3), "uint8"), Feature("depth", (160, 320), "float32", units="m"),
                        Feature("wrist", (64, 64, 3), "uint8"),
                        Feature("state", (4,), "float32", names=("x", "y", "z", "opening"), units="m (xyz, opening)")),
                outputs=(Feature("action", (4,), "float32", names=("x", "y", "z", "gripper")),),
                stats={k: {"mean": [0.0] * 4, "std": [1.0] * 4} for k in ("state", "action")})
    base.update(over)
    return PolicyFeatures(**base)


def test_every_kind_of_mismatch_against_the_episodes():
    data = episodes_features(H.PICK_EPISODES)
    assert check(_feats(), data) == []  # names and units as the episodes record them
    bad = _feats(inputs=(Feature("rgb", (120, 160, 3), "uint8"), Feature("depth", (160, 320), "float16"),
                         Feature("wrist", (64, 64, 3), "uint8"),
                         Feature("state", (6,), "float32", units="rad"), Feature("rgb_left", (1, 1, 3), "uint8", camera="left")),
                 outputs=(Feature("action", (4,), "float32", names=("x", "y", "z", "grip")),),
                 stats={"state": {"mean": [0.0] * 6, "std": [1.0, np.nan, 1, 1, 1, 1]}, "action": {"mean": [0.0] * 4}})
    lines = [m.line() for m in check(bad, data)]
    assert lines == [
        "rgb: image shape differ (policy: (120, 160, 3); data: (160, 320, 3))",
        "depth: dtypes differ (policy: float16; data: float32)",
        "state: dimensions differ (policy: (6,); data: (4,))",
        "state: units differ (policy: rad; data: m (xyz, opening))",
        f"rgb_left: the policy reads rgb_left (camera 'left') but episodes {H.PICK_EPISODES!r} (1 episode) has no "
        "'rgb_left' (policy: (1, 1, 3); data: missing)",
        "action: dimension names differ (policy: x, y, z, grip; data: x, y, z, gripper)",
        "stats.state.std: not finite at dimension(s) 1",
        "stats.action.std: normalisation statistic missing",
    ]


def test_env_features_name_the_cameras():
    class Spec:  # an EnvSpec's fields as a bridge would announce them
        camera_names = ("front", "front_right", "arm_wrist")
        image_sizes = {"front": (96, 128), "front_right": (96, 128), "arm_wrist": (64, 64)}
        state_names = ("x", "y", "z", "opening")
        action_names = ("x", "y", "z", "gripper")
        state_dim, action_dim, task = 4, 4, "t"

    d = env_features(Spec(), "ws://127.0.0.1:9")
    assert d.cameras == {"rgb": "front", "wrist": "arm_wrist", "rgb_right": "front_right"}
    assert d.features["depth"].shape == (96, 128) and d.features["wrist"].shape == (64, 64, 3)
    lines = [m.line() for m in check(_feats(), d)]
    assert lines[:2] == ["rgb: image shape differ (policy: (160, 320, 3); data: (96, 128, 3))",
                         "depth: image shape differ (policy: (160, 320); data: (96, 128))"]
    assert isinstance(d, DataFeatures) and len(lines) == 2


def test_against_a_robot_bridge(misfit):
    """``--env ws://`` observes a bridge (the observer role: nothing is driven)."""
    proc, url = H.start_bridge("sim:pick_place")
    try:
        ok = H.run_cli("-m", "workbench.cli", "policy", "check", "--policy", H.ACT, "--env", url)
        bad = H.run_cli("-m", "workbench.cli", "policy", "check", "--policy", misfit, "--env", url, "--json")
    finally:
        proc.terminate()
        proc.wait(20)
    assert ok.returncode == 0, ok.stderr
    assert ok.stdout.strip() == f"policy check: stereopatch_act matches {url} (task pick_place)"
    assert bad.returncode == 2
    rep = json.loads(bad.stdout)
    assert rep["lines"] == ["wrist: image shape differ (policy: (48, 48, 3); data: (64, 64, 3))"]
