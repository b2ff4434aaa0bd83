"""`stereopatch collect`: expert episodes land in the native store with their outcome."""

from __future__ import annotations

import json

import numpy as np

from stereopatch.cli import main
from stereopatch.data.store import list_episodes, open_episode
from stereopatch.envs.collect import collect_episodes


def test_collect_writes_episodes(tmp_path):
    out = tmp_path / "demos"
    s = collect_episodes("stack_extract", 2, out, seed=3, progress=False, fsync=False,
                         env_kwargs={"image_size": (80, 160), "wrist_size": (32, 32)})
    assert s["episodes"] == 2 and s["successes"] == 2 and s["success_rate"] == 1.0
    paths = list_episodes(out)
    assert [p.name for p in paths] == ["episode_000000", "episode_000001"]
    ep = open_episode(paths[1])
    assert ep.complete and len(ep) == ep.outcome["steps"] > 10
    assert ep.outcome["success"] is True and ep.outcome["failure_class"] is None
    assert ep.outcome["milestones"] == {"reach": True, "grasp": True, "lift": True} and ep.outcome["seed"] == 4
    assert set(ep.keys) >= {"rgb", "rgb_right", "depth", "wrist", "state", "action"}
    f = ep.frame(0)
    assert f["rgb"].shape == (80, 160, 3) and f["wrist"].shape == (32, 32, 3) and f["depth"].dtype == np.float32
    assert f["action"].shape == (4,) and f["state"].shape == (4,)
    assert ep.camera is not None and ep.camera.width == 160
    assert ep.meta.source["seed"] == 4 and ep.meta.extra["stereo_baseline"] > 0
    obs = ep.observation(0)
    assert obs.camera is not None and obs.rgb_right is not None


def test_collect_cli(tmp_path, capsys):
    out = tmp_path / "pp"
    rc = main(["collect", "--task", "pick_place", "--episodes", "1", "--out", str(out), "--seed", "0",
               "--no-progress", "--no-fsync", "--split", "beyond"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["episodes"] == 1 and summary["successes"] == 1
    ep = open_episode(out / "episode_000000")
    assert ep.outcome["success"] and ep.task == "pick_place"
    assert ep.meta.source["options"] == {"split": "beyond"}
