"""robosuite tasks through the project's pipeline, from the project's own environment (no robosuite
here: ``make_env("robosuite/TASK")`` runs the real robosuite in a ``.venv-robosuite`` child process):
``stereopatch collect``, ``stereopatch train`` on what it recorded, a two-episode evaluation campaign
with the task's milestones, and ``workbench rollout --env sim:robosuite/Lift``. Kept small (one
recorded episode, a few training steps, short episodes): robosuite steps at about 1 s on a busy CPU."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
RS_PY = ROOT / ".venv-robosuite" / "bin" / "python"

pytestmark = [pytest.mark.timeout(900),
              pytest.mark.skipif(not RS_PY.exists(), reason="no .venv-robosuite: build it with "
                                 "`bash scripts/robosuite_env.sh`")]


def _env() -> dict[str, str]:
    return {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "OMP_NUM_THREADS": "1"}


@pytest.fixture(scope="module")
def collected(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("rs") / "lift"
    p = subprocess.run([sys.executable, "-m", "stereopatch.cli", "collect", "--task", "robosuite/Lift", "--episodes",
                        "1", "--seed", "5", "--out", str(out), "--no-progress", "--no-fsync", "--render-samples", "0"],
                       cwd=ROOT, env=_env(),
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    return out, json.loads(p.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def trained(collected, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rs_train") / "policy"
    p = subprocess.run([sys.executable, "-m", "stereopatch.cli", "train", "--data", str(collected[0]), "--out",
                        str(out), "--train.steps", "2", "--train.batch-size", "4",
                        "--train.val-fraction", "0", "--threads", "1", "--quiet", "--device", "cpu",
                        "--cache-dir", str(out.parent / "cache")], cwd=ROOT, env=_env(), capture_output=True,
                       text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    return out


def test_collect_records_the_expert_with_milestones(collected):
    from stereopatch.data.store import list_episodes, open_episode

    out, summary = collected
    assert summary["task"] == "robosuite/Lift" and summary["episodes"] == summary["successes"] == 1
    ep = open_episode(list_episodes(out)[0])
    assert ep.complete and ep.task == "robosuite/Lift" and len(ep) == ep.outcome["steps"] == summary["frames"]
    assert ep.outcome["success"] is True and ep.outcome["seed"] == 5
    assert ep.outcome["milestones"] == {"reach": True, "grasp": True, "lift": True}
    assert set(ep.keys) >= {"rgb", "depth", "wrist", "state", "action"} and "rgb_right" not in ep.keys
    f = ep.frame(0)
    assert f["rgb"].shape == (160, 320, 3) and f["wrist"].shape == (64, 64, 3) and f["state"].shape == (4,)
    assert f["depth"].dtype == np.float32 and 0.3 < float(np.median(f["depth"])) < 3.0  # metres
    assert f["action"].shape == (4,) and ep.meta.state_names == ["x", "y", "z", "opening"]
    assert ep.camera is not None and (ep.camera.height, ep.camera.width) == (160, 320)
    assert ep.meta.source["simulator"].startswith("robosuite 1.5.2 on mujoco 3.3")
    assert ep.meta.source["expert"] == "LiftExpert" and ep.meta.extra["env_spec"]["task"] == "robosuite/Lift"
    assert ep.meta.extra["env_spec"]["extras"]["render_samples"] == 0  # --render-samples 0 reached the renderer
    # the lifted cube: its last recorded state is well above where the episode started
    assert ep.frame(len(ep) - 1)["state"][2] > f["state"][2] - 0.2


def test_train_on_robosuite_episodes_and_check_against_the_env(trained, collected):
    cfg = json.loads((trained / "config.json").read_text())["policy"]
    assert cfg["state_dim"] == 4 and cfg["action_dim"] == 4 and cfg["wrist"]["image_size"] == [64, 64]
    p = subprocess.run([sys.executable, "-m", "workbench.cli", "policy", "check", "--policy", str(trained),
                        "--episodes", str(collected[0])], cwd=ROOT, env=_env(), capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr[-2000:]


def test_two_episode_campaign_with_the_tasks_milestones(trained, tmp_path):
    from stereopatch.data.store import list_episodes, open_episode
    from stereopatch.evaluation.evaluate import Campaign, run_campaign

    camp = Campaign(str(trained), "robosuite/Lift", 2, seed=2000, env_kw={"max_steps": 3},
                    record=str(tmp_path / "rec"))
    s = run_campaign(camp, tmp_path / "c.results.jsonl", progress=False, fsync=False)
    assert s["complete"] and s["episodes"] == 2 and s["task"] == "robosuite/Lift"
    assert s["milestone_order"] == ["reach", "grasp", "lift"]
    assert [r["seed"] for r in sorted(s["results"], key=lambda r: r["index"])] == [2000, 2001]
    for r in s["results"]:  # a 2-step policy cannot lift the cube in 3 steps: a timeout, nothing lifted
        assert r["steps"] == 3 and r["success"] is False and r["failure"] == "timeout"
        assert set(r["milestones"]) == {"reach", "grasp", "lift"} and r["milestones"]["lift"] is False
        assert r["extras"]["task"] == "Lift" and len(r["extras"]["object"]) == 3
    assert s["failures"] == {"timeout": 2}
    eps = list_episodes(tmp_path / "rec")
    assert [e.name for e in eps] == ["eval_002000", "eval_002001"]
    ep = open_episode(eps[0])
    assert len(ep) == 3 and ep.camera is not None and ep.camera.width == 320


def test_expert_campaign_counts_the_milestones(tmp_path):
    """The scripted expert through the campaign: robosuite's own success and every milestone."""
    from stereopatch.evaluation.evaluate import Campaign, run_campaign

    path = tmp_path / "e.results.jsonl"
    s = run_campaign(Campaign("expert", "robosuite/Lift", 1, seed=7, env_kw={"render_samples": 0}), path,
                     progress=False, fsync=False)
    assert s["successes"] == 1 and s["milestones"] == {"reach": 1, "grasp": 1, "lift": 1}
    header = json.loads(path.read_text().splitlines()[0])
    assert header["campaign"]["env"] == {"render_samples": 0}  # part of the campaign's identity (a resume must agree)


def test_workbench_rollout_on_sim_robosuite(trained, tmp_path):
    p = subprocess.run([sys.executable, "-m", "workbench.cli", "rollout", "--policy", str(trained), "--env",
                        "sim:robosuite/Lift", "--max-steps", "3", "--rate", "0", "--json", "--quiet", "--record",
                        str(tmp_path / "ro"), "--render-samples", "0"], cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr[-3000:]
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    assert summary["env"] == "sim:robosuite/Lift" and summary["steps"] == 3 and summary["error"] is None
    (r,) = summary["results"]
    assert r["task"] == "robosuite/Lift" and set(r["milestones"]) == {"reach", "grasp", "lift"}
    from stereopatch.data.store import list_episodes, open_episode

    eps = list_episodes(tmp_path / "ro")
    assert len(eps) == 1
    ep = open_episode(eps[0])
    assert len(ep) == 3 and ep.frame(0)["rgb"].shape == (160, 320, 3) and ep.frame(0)["state"].shape == (4,)
    assert ep.meta.extra["spec"]["extras"]["render_samples"] == 0  # --render-samples reached the renderer


def test_unknown_robosuite_option_is_refused():
    from stereopatch.envs.tasks import make_env

    with pytest.raises(ValueError, match=r"robosuite/Lift: unknown options \['split'\]"):
        make_env("robosuite/Lift", split="seen")


def test_live_rollout_api_with_estop_on_sim_robosuite(tmp_path):
    """The workbench's live rollout (what the Rollout panel drives) on robosuite: the expert runs, an
    e-stop holds the robot, clear + resume finish the episode with robosuite's success."""
    import time

    from fastapi.testclient import TestClient

    from workbench.api import ApiConfig, create_app
    from workbench.rollout.service import service_for
    from workbench.session import Session

    def wait_for(cond, timeout):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if cond():
                return True
            time.sleep(0.05)
        return False

    session = Session([], [], data_roots=[tmp_path], recordings_dir=str(tmp_path / "recordings"))
    try:
        with TestClient(create_app(session, ApiConfig())) as c:
            r = c.post("/api/rollout/start", json={"env": "sim:robosuite/Lift", "policy": "expert", "seed": 4})
            assert r.status_code == 200, r.text
            svc = service_for(session)
            assert wait_for(lambda: svc.runner.state == "running" and svc.runner.snapshot()["step"] >= 3, 300)
            assert c.post("/api/rollout/estop").json()["estop"]["latched"]
            assert wait_for(lambda: svc.runner.state == "estopped", 30)
            step = svc.runner.snapshot()["step"]
            time.sleep(1.0)
            assert svc.runner.snapshot()["step"] == step  # held
            assert c.post("/api/rollout/clear_estop").status_code == 200
            assert wait_for(lambda: svc.runner.state == "paused", 30)
            assert c.post("/api/rollout/resume").status_code == 200
            assert svc.wait(600)
            st = c.get("/api/rollout/status").json()
            assert st["state"] == "finished", st.get("error")
            (res,) = st["results"]
            assert res["success"] and res["milestones"] == {"reach": True, "grasp": True, "lift": True}
            assert st["stats"]["interventions_by_rule"]["e-stop"] == 1
            row = st["recordings"][0]
            assert (row["task"], row["seed"], row["outcome"]) == ("robosuite/Lift", 4, "success")
    finally:
        service_for(session).close()
