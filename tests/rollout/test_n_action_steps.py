"""Chunk reuse between inferences (``--n-action-steps N`` of ``stereopatch eval`` and ``workbench rollout``):
infer once, execute the chunk's first N actions, then infer again. The bundled ``stereopatch_act``
(chunk 10, its config's n_action_steps 5, temporal ensembling) on the built-in simulator.

Counts and equalities are within one run (never a closed-loop trajectory compared across kernels)."""

from __future__ import annotations

import json
import re
import math
from pathlib import Path

import numpy as np
import pytest

from stereopatch.evaluation import controllers as C

ROOT = Path(__file__).resolve().parents[2]
POLICY = str(ROOT / "sample_data" / "policies" / "stereopatch_act")


@pytest.fixture(scope="module")
def env():
    from stereopatch.envs import make_env

    e = make_env("stack_extract")
    yield e
    e.close()


def _drive(ctrl, env, steps: int, seed: int = 3) -> tuple[int, list]:
    """``steps`` closed-loop steps; how often the policy's ``infer`` ran, and each step's Decision."""
    calls = [0]
    inner = ctrl.policy.infer

    def counted(*a, **k):  # the real inference, counted
        calls[0] += 1
        return inner(*a, **k)

    ctrl.policy.infer = counted
    try:
        ctrl.reset(seed)
        obs = env.reset(seed=seed)
        out = []
        for _ in range(steps):
            a = ctrl.act(obs)
            out.append(ctrl.last)
            obs, _info = env.step(a)
    finally:
        del ctrl.policy.infer
    return calls[0], out


@pytest.mark.parametrize("k", [1, 3, 4, 10])
def test_one_inference_every_k_steps_and_the_chunks_first_k_actions(env, k):
    ctrl = C.make_controller(POLICY, env, n_action_steps=k)
    assert ctrl.mode == "queue" and ctrl.executor.n_action_steps == k
    T = 13
    calls, steps = _drive(ctrl, env, T)
    assert calls == math.ceil(T / k)
    assert [d.replanned for d in steps] == [t % k == 0 for t in range(T)]
    for t0 in range(0, T, k):
        chunk = steps[t0].chunk
        assert chunk.shape == (10, 4)
        for j, d in enumerate(steps[t0:t0 + k]):
            assert np.array_equal(d.action, chunk[j]), (t0, j)


def test_n_equal_to_the_config_is_todays_queue_and_one_infers_every_step(env):
    default_queue = C.make_controller(POLICY, env, mode="queue")
    n_cfg = int(default_queue.policy.cfg.n_action_steps)
    assert n_cfg == 5
    same = C.make_controller(POLICY, env, n_action_steps=n_cfg)
    T = 12
    ca, a = _drive(default_queue, env, T)
    cb, b = _drive(same, env, T)
    assert ca == cb == math.ceil(T / n_cfg)
    assert all(np.array_equal(x.action, y.action) for x, y in zip(a, b))
    # N = 1: an inference every step (as the default temporal ensembling), each step the newest chunk's first action
    ens = C.make_controller(POLICY, env)
    assert ens.mode == "ensemble"
    c1, one = _drive(C.make_controller(POLICY, env, n_action_steps=1), env, T)
    ce, _ = _drive(ens, env, T)
    assert c1 == ce == T
    assert all(np.array_equal(d.action, d.chunk[0]) for d in one)


def test_bad_n_is_refused_naming_the_flag_and_the_chunk_length(env):
    with pytest.raises(C.ExecutionError, match=r"--n-action-steps must be in 1\.\.10 \(the policy's chunk length is 10\), got 11"):
        C.make_controller(POLICY, env, n_action_steps=11)
    with pytest.raises(C.ExecutionError, match=r"--n-action-steps must be in >= 1, got 0"):
        C.make_controller(POLICY, env, n_action_steps=0)
    with pytest.raises(C.ExecutionError, match="--mode ensemble infers every step: give one of them"):
        C.make_controller(POLICY, env, mode="ensemble", n_action_steps=3)
    with pytest.raises(C.ExecutionError, match="the scripted expert predicts no chunks"):
        C.make_controller("expert", env, n_action_steps=3)
    assert C.reuse_mode("queue", None) == "queue" and C.reuse_mode(None, None) is None
    assert C.reuse_mode("queue", 10, 10) == "queue"


def test_eval_records_n_and_refuses_bad_values(tmp_path, capsys):
    from stereopatch.evaluation.evaluate import Campaign, eval_cli
    from stereopatch.evaluation.results import identity_mismatch

    for kw, msg in [({"n_action_steps": 11}, "eval: --n-action-steps must be in 1..10 (the policy's chunk length is 10), got 11"),
                    ({"n_action_steps": 0}, "eval: --n-action-steps must be in >= 1, got 0"),
                    ({"policy": "expert", "n_action_steps": 2}, "the scripted expert predicts no chunks")]:
        args = {"policy": POLICY, "episodes": 1, "quiet": True, "json_out": str(tmp_path / "bad.json"), **kw}
        assert eval_cli(**args) == 2
        assert msg in capsys.readouterr().err
        assert not (tmp_path / "bad.results.jsonl").exists()
    out = tmp_path / "eval.json"
    assert eval_cli(policy=POLICY, episodes=1, seed=100000, n_action_steps=10, json_out=str(out), quiet=True) == 0
    s = json.loads(out.read_text())
    assert s["n_action_steps"] == 10 and s["episodes"] == 1
    assert "10 actions per inference" in capsys.readouterr().out
    header = json.loads((tmp_path / "eval.results.jsonl").read_text().splitlines()[0])
    assert header["campaign"]["n_action_steps"] == 10
    # a resume with another N (or without one) belongs to another campaign; a campaign without N keeps
    # the header it always had (older results files resume as before)
    base = Campaign(POLICY, "stack_extract", 1, 100000)
    assert "n_action_steps" not in base.identity()
    assert identity_mismatch(header["campaign"], base.identity()) == [
        "n_action_steps: the file has 10, this campaign None"]
    with pytest.raises(SystemExit, match="belongs to another campaign.*n_action_steps: the file has 10, this campaign 5"):
        eval_cli(policy=POLICY, episodes=1, seed=100000, n_action_steps=5, json_out=str(out), resume=True, quiet=True)


def test_rollout_runs_with_n_and_refuses_bad_values_with_exit_2(capsys):
    from workbench.rollout.cli import rollout

    common = {"env": "sim:stack_extract", "episodes": 1, "rate": 0.0, "max_steps": 6, "quiet": True}
    for kw, msg in [({"n_action_steps": 11}, "rollout: --n-action-steps must be in 1..10 (the policy's chunk length is 10), got 11"),
                    ({"n_action_steps": 3, "mode": "ensemble"},
                     "rollout: --n-action-steps 3 reuses the chunk between inferences (queue execution); "
                     "--mode ensemble infers every step: give one of them"),
                    ({"n_action_steps": 11, "inference": "async"}, "got 11")]:
        assert rollout(POLICY, **common, **kw) == 2
        err = capsys.readouterr().err
        assert msg in err and len(err.strip().splitlines()) == 1
    assert rollout("expert", **common, n_action_steps=2) == 2
    assert "the scripted expert predicts no chunks" in capsys.readouterr().err
    assert rollout(POLICY, **common, n_action_steps=3, json_out=True) == 0
    s = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert s["mode"] == "queue" and s["n_action_steps"] == 3 and s["steps"] == 6 and s["episodes"] == 1
    assert rollout(POLICY, **common, json_out=True) == 0  # the default: the policy's temporal ensembling
    s = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert s["mode"] == "ensemble" and s["n_action_steps"] is None


def test_a_study_spec_passes_n_to_its_evaluations_and_checks_it_against_the_chunk():
    from stereopatch.study.spec import SpecError, parse_spec

    raw = {"study": {"name": "reuse", "task": "stack_extract", "variants": ["patch_mlp"]},
           "coverage": [{"demos": 2}], "train": {"steps": 3, "chunk": 8}, "eval": {"episodes": 2, "seed": 70000}}
    plain = parse_spec(raw).cells[0]
    assert "n_action_steps" not in plain.eval
    reuse = parse_spec({**raw, "eval": {**raw["eval"], "n_action_steps": 8}}).cells[0]
    assert reuse.eval["n_action_steps"] == 8 and reuse.key != plain.key and reuse.train_key == plain.train_key
    for bad, msg in [(9, "[eval].n_action_steps: expected an integer <= 8, got 9"),
                     (0, "[eval].n_action_steps: expected an integer >= 1, got 0")]:
        with pytest.raises(SpecError, match=re.escape(msg)):
            parse_spec({**raw, "eval": {**raw["eval"], "n_action_steps": bad}})
