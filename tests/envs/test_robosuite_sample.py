"""The bundled robosuite recordings (sample_data/robosuite/): real robosuite episodes that
``workbench serve`` (``make run``) lists by default and the viewer's API serves like any other."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
LIFT = ROOT / "sample_data" / "robosuite" / "Lift"


def test_bundled_episodes_are_small_complete_robosuite_recordings():
    from stereopatch.data.store import list_episodes, open_episode

    paths = list_episodes(LIFT)
    assert [p.name for p in paths] == ["episode_000000", "episode_000001"]
    total = sum(f.stat().st_size for f in LIFT.rglob("*") if f.is_file())
    assert total < 1_200_000, f"{total} bytes: keep the bundled robosuite episodes small"
    for i, p in enumerate(paths):
        ep = open_episode(p)
        assert ep.complete and ep.task == "robosuite/Lift" and ep.outcome["seed"] == 90000 + i
        assert ep.outcome["success"] is True and ep.outcome["milestones"] == {"reach": True, "grasp": True, "lift": True}
        assert ep.meta.source["simulator"].startswith("robosuite 1.5.2 on mujoco 3.3")
        f = ep.frame(0)
        assert f["rgb"].shape == (80, 160, 3) and f["wrist"].shape == (32, 32, 3) and f["state"].shape == (4,)
        d = f["depth"]
        assert d.dtype == np.float32 and 0.5 < float(np.median(d)) < 2.5  # metres to the table


def test_workbench_lists_and_serves_them_by_default():
    from fastapi.testclient import TestClient

    from workbench.api import ApiConfig, create_app
    from workbench.session import Session, default_episode_dirs

    dirs = default_episode_dirs()
    assert LIFT in dirs and (ROOT / "sample_data" / "episodes" / "stack_extract") in dirs
    with TestClient(create_app(Session([], [LIFT]), ApiConfig())) as c:
        r = c.get("/api/episodes")
        assert r.status_code == 200
        eps = [e for e in r.json()["episodes"] if e["task"] == "robosuite/Lift"]
        assert len(eps) == 2
        eid = eps[0]["id"]
        fr = c.get(f"/api/episodes/{eid}/frames/10")
        assert fr.status_code == 200, fr.text
        body = fr.json()
        assert body["image_hw"] == [80, 160] and body["wrist_hw"] == [32, 32] and len(body["state"]) == 4
        assert body["camera"]["width"] == 160 and "right" not in body["images"]
        for image in ("rgb", "wrist", "depth_color"):
            png = c.get(f"/api/episodes/{eid}/frames/10/{image}.png")
            assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"
        assert c.get(f"/api/episodes/{eid}/frames/10/right.png").status_code == 404


@pytest.mark.parametrize("name", ["README.md"])
def test_the_bundle_says_how_it_was_made(name):
    text = (ROOT / "sample_data" / "robosuite" / name).read_text()
    assert "collect_episodes('robosuite/Lift', 2" in text and "seed=90000" in text
