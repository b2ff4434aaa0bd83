"""Closed loops with a policy behind a real policy server: ``stereopatch eval`` and ``workbench
rollout`` take ``ws://HOST:PORT``; the rollout's contract check refuses a policy that does not fit;
a policy that returns NaN never moves the robot (the server refuses the chunk, the runner holds)."""

from __future__ import annotations

import json

import numpy as np
import pytest

import remote_helpers as H


@pytest.fixture(scope="module")
def misfit(tmp_path_factory):
    return H.save_misfit_policy(tmp_path_factory.mktemp("misfit") / "misfit_act")


def _replay_matches(episode, local_act) -> int:
    """Every recorded step of a rollout against the local checkpoint on the same observations: the
    predicted chunk and the executor's action (temporal ensembling) within 1e-5. Returns the steps."""
    from stereopatch.core.executor import ChunkExecutor
    from stereopatch.data.episode import open_episode

    ep = open_episode(episode)
    ex = ChunkExecutor(local_act)
    for t in range(len(ep)):
        o = ep.observation(t)
        local = ex.step(o)
        assert np.abs(local - o.extras["policy_action"]).max() <= 1e-5, t
        assert np.abs(ex.last_output.actions[0] - o.extras["predicted_actions"]).max() <= 1e-5, t
    return len(ep)


def test_workbench_rollout_with_a_remote_policy(server, local_act, tmp_path):
    rec = tmp_path / "rec"
    r = H.run_cli("-m", "workbench.cli", "rollout", "--policy", server.url, "--env", "sim:pick_place",
                  "--max-steps", "6", "--rate", "0", "--record", str(rec), "--json", "--quiet")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["error"] is None and out["episodes"] == 1 and out["policy"] == server.url
    (path,) = [x["path"] for x in out["results"]]
    assert _replay_matches(path, local_act) == 6


def test_eval_with_a_remote_policy_equals_local(server, local_act, tmp_path):
    """The evaluation campaign (what ``stereopatch eval`` runs) on 2 episodes through the server:
    every recorded action equals the local checkpoint's on the same observation."""
    from stereopatch.evaluation.evaluate import evaluate

    rec = tmp_path / "eval_rec"
    out = evaluate(server.url, "pick_place", 2, seed=1000, record=str(rec), env_kw={"max_steps": 5},
                   results=str(tmp_path / "remote.results.jsonl"), progress=False)
    assert out["episodes"] == 2
    head = json.loads((tmp_path / "remote.results.jsonl").read_text().splitlines()[0])
    assert head["campaign"]["policy"] == server.url
    assert head["campaign"]["policy_id"].startswith("remote:sha256:")
    from stereopatch.core.executor import ChunkExecutor
    from stereopatch.data.episode import list_episodes, open_episode

    eps = list_episodes(rec)
    assert len(eps) == 2
    for p in eps:
        ep = open_episode(p)
        ex = ChunkExecutor(local_act)
        acts = ep.array("action")
        for t in range(len(ep)):
            assert np.abs(ex.step(ep.observation(t)) - acts[t]).max() <= 1e-5


def test_stereopatch_eval_command_takes_ws(server, tmp_path):
    r = H.run_cli("-m", "stereopatch.cli", "eval", "--policy", "ws://10.9.9.9:1", "--task", "pick_place",
                  "--episodes", "1", "--results", str(tmp_path / "x.results.jsonl"), "--quiet")
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1] == (
        "stereopatch eval: policy server ws://10.9.9.9:1: refused: policy 'ws://10.9.9.9:1': only loopback policy "
        "servers are allowed unless HOST:PORT is listed (allow=... or $STEREOPATCH_POLICY_ALLOW)")


def test_rollout_refuses_a_policy_that_does_not_fit(misfit):
    r = H.run_cli("-m", "workbench.cli", "rollout", "--policy", misfit, "--env", "sim:pick_place", "--max-steps", "3",
                  "--rate", "0", "--quiet")
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert lines == ["rollout: mismatch: wrist: image shape differ (policy: (48, 48, 3); data: (64, 64, 3))",
                     f"rollout: refused: policy {misfit!r} does not match 'sim:pick_place' (1 mismatch; see "
                     "workbench policy check)"]


def test_service_checks_before_it_moves(server, misfit, tmp_path):
    from workbench.policycheck import ContractMismatch
    from workbench.rollout.service import RolloutService
    from pathlib import Path

    paths = {"misfit": Path(misfit)}
    svc = RolloutService(lambda n: paths[n], lambda folder: [str(folder)], tmp_path / "recs")
    try:
        with pytest.raises(ContractMismatch) as ei:
            svc.start(env="sim:pick_place", policy="misfit", rate=0, max_steps=3)
        assert ei.value.status == 422
        assert "wrist: image shape differ (policy: (48, 48, 3); data: (64, 64, 3))" in str(ei.value)
        assert svc.status()["state"] == "idle"
        st = svc.start(env="sim:pick_place", policy=server.url, rate=0, max_steps=3)
        assert st["config"]["policy"] == server.url
        assert svc.wait(120)
        st = svc.status()
        assert st["error"] is None and len(st["run_recorded"]) == 1
    finally:
        svc.close()


def test_nan_actions_never_move_the_robot(tmp_path):
    """A served policy that starts returning NaN: the server answers nan_output instead of the chunk,
    the controller fails, the runner holds the robot and ends the run; every executed action is finite."""
    from stereopatch.data.episode import open_episode
    from stereopatch_policy_server.server import serve
    from workbench.rollout.service import RolloutService

    srv = serve(H.nan_adapter(nan_from=3))
    svc = RolloutService(lambda n: None, lambda folder: [str(folder)], tmp_path / "recs")
    try:
        svc.start(env="sim:pick_place", policy=srv.url, rate=0, max_steps=10)
        assert svc.wait(120)
        st = svc.status()
        assert "nan_output" in st["error"] and "non-finite actions" in st["error"]
        assert svc.runner.stats()["holds"] >= 1
        (path,) = [r["path"] for r in svc.runner.results]
        ep = open_episode(path)
        assert 1 <= len(ep) < 10 and np.isfinite(ep.array("action")).all()
    finally:
        svc.close()
        srv.close()
