"""``--head-backend aten|onednn`` of ``stereopatch eval`` and ``workbench rollout``: the option reaches
the loaded policy (its fusion and ACT head report ``onednn``; the first chunk equals ``aten``'s within
1e-5), is recorded in the campaign when not ``aten``, and bad names, the expert, a Diffusion Policy and
a policy server are refused in one line (exit 2). The bundled policies on the built-in simulator;
nothing closed-loop is compared across backends or kernels."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from stereopatch.core.linear import onednn_available
from stereopatch.evaluation import controllers as C

ROOT = Path(__file__).resolve().parents[2]
ACT = str(ROOT / "sample_data" / "policies" / "stereopatch_act")
DP = str(ROOT / "sample_data" / "policies" / "stereopatch_dp")
pytestmark = pytest.mark.skipif(not onednn_available(), reason="this torch has no oneDNN")
DP_WHY = "head backend 'onednn' is for ACT heads; this policy's head is 'dp' (known: aten)"


@pytest.fixture(scope="module")
def env():
    from stereopatch.envs import make_env

    e = make_env("stack_extract")
    yield e
    e.close()


def test_the_backend_reaches_the_policy_and_its_actions_equal_aten(env):
    from workbench.rollout.controllers import make_controller

    obs = env.reset(seed=5)
    ref = C.make_controller(ACT, env).policy
    assert ref.head_backend == "aten" and ref.fusion_backend == "aten"
    for inference in ("sync", "async"):
        ctrl = make_controller(ACT, env, inference=inference, head_backend="onednn")
        try:
            pol = ctrl.policy
            assert pol.head_backend == "onednn" and pol.fusion_backend == "onednn"
            assert pol.perception.fusion.linear_backend == "onednn" and pol.head.linear_backend == "onednn"
            a, b = pol.infer(obs), ref.infer(obs)
            np.testing.assert_allclose(a.actions_normalized, b.actions_normalized, rtol=0, atol=1e-5)
        finally:
            getattr(ctrl, "close", lambda: None)()


def test_library_refusals_name_the_flag(env):
    with pytest.raises(C.ExecutionError, match="--head-backend onednn: " + DP_WHY.replace("(", r"\(").replace(")", r"\)")):
        C.make_controller(DP, env, head_backend="onednn")
    with pytest.raises(C.ExecutionError, match="--head-backend is for a policy: the scripted expert runs no network"):
        C.make_controller("expert", env, head_backend="onednn")
    with pytest.raises(C.ExecutionError, match="--head-backend onednn is for a policy checkpoint: a policy server"):
        C.open_with_backend("ws://127.0.0.1:9", head_backend="onednn")
    with pytest.raises(C.ExecutionError, match="--head-backend mkl: unknown head linear backend 'mkl'; known: aten, onednn"):
        C.open_with_backend(ACT, head_backend="mkl")
    assert C.make_controller(DP, env, head_backend="aten").policy.head_backend == "aten"


def test_eval_runs_records_and_refuses(tmp_path, capsys):
    from stereopatch.evaluation.evaluate import Campaign, EpisodeRunner, eval_cli

    for kw, msg in [({"head_backend": "fast"}, "eval: --head-backend must be aten or onednn (got 'fast')"),
                    ({"policy": DP, "head_backend": "onednn"}, "eval: --head-backend onednn: " + DP_WHY),
                    ({"policy": "expert", "head_backend": "onednn"}, "eval: --head-backend is for a policy")]:
        args = {"policy": ACT, "episodes": 1, "quiet": True, "json_out": str(tmp_path / "bad.json"), **kw}
        assert eval_cli(**args) == 2
        err = capsys.readouterr().err
        assert msg in err and len(err.strip().splitlines()) == 1
        assert not (tmp_path / "bad.results.jsonl").exists()
    camp = Campaign(ACT, "stack_extract", 1, 100000, head_backend="onednn")
    assert camp.identity()["head_backend"] == "onednn"
    assert "head_backend" not in Campaign(ACT, "stack_extract", 1, 100000).identity()  # old headers unchanged
    runner = EpisodeRunner(camp)  # what every worker builds from the campaign
    try:
        assert runner.ctrl.policy.head_backend == "onednn" and runner.ctrl.policy.fusion_backend == "onednn"
    finally:
        runner.close()
    out = tmp_path / "eval.json"
    assert eval_cli(policy=ACT, episodes=1, seed=100000, head_backend="onednn", json_out=str(out), quiet=True) == 0
    header = json.loads((tmp_path / "eval.results.jsonl").read_text().splitlines()[0])
    assert header["campaign"]["head_backend"] == "onednn"
    assert json.loads(out.read_text())["episodes"] == 1


def test_rollout_runs_and_refuses_with_exit_2(capsys):
    from workbench.rollout.cli import rollout

    common = {"env": "sim:stack_extract", "episodes": 1, "rate": 0.0, "max_steps": 4, "quiet": True}
    for pol, kw, msg in [(ACT, {"head_backend": "fast"}, "rollout: --head-backend must be aten or onednn (got 'fast')"),
                         (DP, {"head_backend": "onednn"}, "rollout: --head-backend onednn: " + DP_WHY),
                         ("expert", {"head_backend": "onednn"}, "rollout: --head-backend is for a policy")]:
        assert rollout(pol, **common, **kw) == 2
        err = capsys.readouterr().err
        assert msg in err and len(err.strip().splitlines()) == 1
    assert rollout(ACT, **common, head_backend="onednn", json_out=True) == 0
    s = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert s["steps"] == 4 and s["episodes"] == 1
