"""rerun export: entities and frames read back with rerun's own reader; no half-written files
(rerun's web viewer: tests/app/test_rerun_web.py)."""

from __future__ import annotations

import pytest

from workbench.record import export_episode, read_back, recording_id


def test_export_reads_back(session, tmp_path):
    out = export_episode(session, "tiny_sp", "stack_extract:ep1", tmp_path / "r.rrd", patch=(2, 3))
    back = read_back(out["path"])
    assert back["frames"] == [0, 1, 2, 3] and back["blueprints"] == 1
    want = {"world/camera", "world/camera/rgb", "world/camera/depth", "world/points", "world/gripper",
            "world/actions/predicted", "world/actions/demo", "world/attention", "images/wrist",
            "attention/block0/head0", "attention/block1/head1", "saliency/overlay", "plots/saliency/perception"}
    assert want <= set(back["entities"])
    assert set(out["entities"]) == set(back["entities"])


def test_export_without_policy_and_failures_leave_nothing(session, tmp_path):
    out = export_episode(session, None, "stack_extract:ep0", tmp_path / "plain.rrd", frames=[0, 2])
    back = read_back(out["path"])
    assert back["frames"] == [0, 2] and "world/camera/rgb" in back["entities"]
    assert not any(e.startswith("attention/") for e in back["entities"])
    target = tmp_path / "bad.rrd"
    with pytest.raises(Exception):
        export_episode(session, "tiny_sp", "stack_extract:ep0", target, frames=[0, 99])
    assert not target.exists() and not list(tmp_path.glob("bad.rrd.part*"))
    assert recording_id("p/x", "a:b", (1, 2)) == "p_x__a_b__p1-2"
