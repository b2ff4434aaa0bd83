"""Native episode store: round trips, crash safety (real SIGKILL), follow-while-writing, damage
reporting and bad-input errors. Every test writes a handful of small frames."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from stereopatch.core import geometry as G
from stereopatch.data.store import (
    CorruptChunkError, EpisodeError, EpisodeMeta, EpisodeSet, EpisodeWriter, FrameError,
    ManifestError, PathEscapeError, benchmark, episode_summary, list_episodes, open_episode)
from stereopatch.core.types import CameraModel

H, W = 24, 32


def _camera(W=W, H=H):
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.0, 0.0, 1.0]
    return CameraModel(K=G.intrinsics_from_fovy(45.0, W, H), T_world_from_cam=T, width=W, height=H)


def _frame(t: int, rng=None) -> dict:
    rng = rng or np.random.default_rng(t)
    depth = rng.uniform(0.5, 1.5, (H, W)).astype(np.float32)
    depth[0, :3] = np.nan  # invalid pixels are allowed in depth
    depth[1, 0] = 0.0
    return {
        "rgb": rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
        "depth": depth,
        "wrist": rng.integers(0, 256, (12, 16, 3), dtype=np.uint8),
        "state": rng.standard_normal(4).astype(np.float32),
        "action": rng.standard_normal(3).astype(np.float32),
        "predicted_actions": rng.standard_normal((5, 3)).astype(np.float32),
        "timestamp": np.float64(t / 10.0),
        "latency_ms": np.float32(rng.uniform(1, 5)),
    }


def _meta(**kw):
    return EpisodeMeta(fps=10.0, task="stack_extract", cameras={"rgb": _camera()},
                       state_names=["x", "y", "z", "grip"], action_names=["dx", "dy", "dz"], **kw)


def _assert_frame_equal(got: dict, want: dict):
    assert set(got) == set(want)
    for k in want:
        np.testing.assert_array_equal(got[k], np.asarray(want[k]), err_msg=k)


def test_round_trip_is_bit_exact(tmp_path):
    frames = [_frame(t) for t in range(7)]
    path = tmp_path / "ep0"
    with EpisodeWriter(path, _meta(source={"sim": "test", "seed": 3}), flush_every=3) as w:
        for f in frames:
            w.append(f)
        w.event(4, "safety_clip", {"axis": 2, "value": np.float32(0.5)})
        w.close({"success": True, "milestones": ["grasp", "lift"], "failure_class": None})
    ep = open_episode(path)
    assert len(ep) == 7 and ep.complete
    assert ep.outcome["success"] is True and ep.outcome["milestones"] == ["grasp", "lift"]
    for t, f in enumerate(frames):
        _assert_frame_equal(ep.frame(t), f)
    np.testing.assert_array_equal(ep.array("state"), np.stack([f["state"] for f in frames]))
    np.testing.assert_array_equal(ep.array("action", 2, 5), np.stack([f["action"] for f in frames[2:5]]))
    m = ep.manifest
    assert m["schema_version"] == 1 and m["fps"] == 10.0 and m["task"] == "stack_extract"
    assert m["units"]["depth"] == "m" and m["action_names"] == ["dx", "dy", "dz"]
    assert m["cameras"]["rgb"]["width"] == W and m["calibrated"] is True
    np.testing.assert_allclose(ep.camera.K, _camera().K)
    assert ep.events() == [{"step": 4, "kind": "safety_clip", "time": ep.events()[0]["time"],
                            "data": {"axis": 2, "value": 0.5}}]
    obs = ep.observation(-1).validate()
    np.testing.assert_array_equal(obs.rgb, frames[-1]["rgb"])
    assert obs.camera is not None and obs.timestamp == pytest.approx(0.6)
    np.testing.assert_array_equal(obs.extras["action"], frames[-1]["action"])
    assert obs.extras["missing"] == []


def test_uncalibrated_episode_and_missing_modalities(tmp_path):
    path = tmp_path / "ep"
    with EpisodeWriter(path, EpisodeMeta(fps=20), flush_every=2) as w:
        for t in range(3):
            w.append({"rgb": np.full((H, W, 3), t, np.uint8), "action": np.zeros(2)})
    ep = open_episode(path)
    obs = ep.observation(1).validate()
    assert obs.camera is None and obs.depth.shape == (H, W) and obs.state.shape == (0,)
    assert sorted(obs.extras["missing"]) == ["depth", "state", "wrist"]
    assert obs.timestamp == pytest.approx(0.05)
    assert ep.manifest["calibrated"] is False and ep.complete


def test_sigkill_mid_episode_keeps_flushed_frames(tmp_path):
    """A real child process appends frames forever; we SIGKILL it mid-episode and reopen."""
    path = tmp_path / "crash"
    child = textwrap.dedent(f"""
        import sys, numpy as np
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_store import _frame, _meta
        from stereopatch.data.store import EpisodeWriter
        w = EpisodeWriter({str(path)!r}, _meta(), flush_every=4)
        t = 0
        while True:
            w.append(_frame(t))
            if t == 9:
                print("ready", flush=True)
            t += 1
    """)
    proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE, text=True,
                            cwd=Path(__file__).parents[2])
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(0.15)  # let it run on into an arbitrary point of a flush
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    ep = open_episode(path)
    assert not ep.complete
    n = len(ep)
    assert n >= 8 and n % 4 == 0  # only whole flushes are ever visible
    for t in (0, n // 2, n - 1):
        _assert_frame_equal(ep.frame(t), _frame(t))
    assert ep.array("state").shape == (n, 4)
    assert episode_summary(path)["complete"] is False


def test_reader_follows_while_writing(tmp_path):
    path = tmp_path / "live"
    w = EpisodeWriter(path, _meta(), flush_every=2)
    ep = open_episode(path)
    assert len(ep) == 0 and not ep.complete
    for t in range(3):
        w.append(_frame(t))
    assert ep.refresh() == 2 and len(ep) == 2  # frame 2 is not flushed yet
    _assert_frame_equal(ep.frame(1), _frame(1))
    with pytest.raises(IndexError, match="out of range"):
        ep.frame(2)
    w.append(_frame(3))
    assert ep.refresh() == 2
    _assert_frame_equal(ep.frame(-1), _frame(3))
    w.append(_frame(4))
    w.close({"success": False, "failure_class": "multi"})
    ep.refresh()
    assert len(ep) == 5 and ep.complete and ep.outcome["failure_class"] == "multi"
    np.testing.assert_array_equal(ep.array("action")[4], _frame(4)["action"])


def test_exception_inside_context_marks_incomplete_and_keeps_data(tmp_path):
    path = tmp_path / "boom"
    with pytest.raises(RuntimeError):
        with EpisodeWriter(path, _meta(), flush_every=100) as w:
            for t in range(3):
                w.append(_frame(t))
            raise RuntimeError("robot fell over")
    ep = open_episode(path)
    assert len(ep) == 3 and not ep.complete
    assert "robot fell over" in ep.manifest["interrupted"]


def test_corrupted_chunk_names_episode_and_frames(tmp_path):
    from stereopatch.data.episode_format import _IMAGE_CHUNK_FRAMES as F

    path = tmp_path / "damaged"
    n = 2 * F + 4
    with EpisodeWriter(path, _meta(), flush_every=3) as w:
        for t in range(n):
            w.append(_frame(t))
    chunk = path / "data" / "rgb" / "c.1.0.0.0"  # image chunk 1 holds frames F .. 2F-1
    raw = bytearray(chunk.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    chunk.write_bytes(bytes(raw))
    ep = open_episode(path)
    with pytest.raises(CorruptChunkError) as ei:
        ep.frame(F + 1)
    msg = str(ei.value)
    assert str(path) in msg and "'rgb'" in msg and f"frames {F}-{2 * F - 1}" in msg
    assert ei.value.frames == (F, 2 * F - 1)
    for t in (0, F - 1, 2 * F, n - 1):  # the rest stays readable
        _assert_frame_equal(ep.frame(t), _frame(t))
    np.testing.assert_array_equal(ep.frame(F + 1, keys=["state"])["state"], _frame(F + 1)["state"])
    # small arrays share chunks: damage reports the whole range the chunk covers
    (path / "data" / "state" / "c.0.0").write_bytes(b"garbage")
    with pytest.raises(CorruptChunkError, match=rf"'state' \(frames 0-{n - 1}\)"):
        ep.array("state")
    # a missing chunk file is damage too, never silent zeros
    (path / "data" / "depth" / "c.2.0.0").unlink()
    with pytest.raises(CorruptChunkError, match=rf"chunk 2 of 'depth' \(frames {2 * F}-{n - 1}\) is missing"):
        ep.frame(n - 1)


def test_corrupt_manifest_is_a_clear_error(tmp_path):
    path = tmp_path / "bad"
    with EpisodeWriter(path, _meta()) as w:
        w.append(_frame(0))
    (path / "manifest.json").write_text('{"schema": "stereopatch.episode", "frames": ')
    with pytest.raises(ManifestError, match="manifest.json is corrupt"):
        open_episode(path)
    (path / "manifest.json").write_text(json.dumps({"schema": "other"}))
    with pytest.raises(ManifestError, match="not a stereopatch.episode manifest"):
        open_episode(path)
    with pytest.raises(ManifestError, match="no manifest.json"):
        open_episode(tmp_path)
    (summary,) = EpisodeSet(tmp_path).summaries()
    assert summary["name"] == "bad" and "not a stereopatch.episode manifest" in summary["error"]


def test_bad_frames_are_refused_with_clear_errors(tmp_path):
    w = EpisodeWriter(tmp_path / "e", _meta(), flush_every=2)
    f = _frame(0)
    with pytest.raises(FrameError, match=r"frame\['state'\]: non-finite"):
        w.append({**f, "state": np.array([0, np.nan, 0, 0], np.float32)})
    with pytest.raises(FrameError, match=r"frame\['action'\]: non-finite"):
        w.append({**f, "action": np.array([np.inf, 0, 0])})
    with pytest.raises(FrameError, match="not numeric"):
        w.append({**f, "note": np.array(["hello"])})
    with pytest.raises(FrameError, match="not numeric"):
        w.append({**f, "obj": np.array([object()])})
    with pytest.raises(FrameError, match="uint8"):
        w.append({**f, "rgb": f["rgb"].astype(np.float32)})
    with pytest.raises(FrameError, match="registered to rgb"):
        w.append({**f, "depth": np.zeros((H + 1, W), np.float32)})
    with pytest.raises(FrameError, match="not allowed"):
        w.append({**f, "../escape": np.zeros(1)})
    with pytest.raises(FrameError, match="float metres"):
        w.append({**f, "depth": np.zeros((H, W), np.uint16)})
    assert len(w) == 0
    w.append(f)
    with pytest.raises(FrameError, match=r"frame 1\['rgb'\]: shape \(20, 32, 3\) differs"):
        w.append({**f, "rgb": np.zeros((20, W, 3), np.uint8)})
    with pytest.raises(FrameError, match="keys differ"):
        w.append({k: v for k, v in f.items() if k != "wrist"})
    w.append(_frame(1))
    w.close()
    with pytest.raises(EpisodeError, match="append after close"):
        w.append(f)
    with pytest.raises(EpisodeError, match="not empty"):
        EpisodeWriter(tmp_path / "e", _meta())
    with pytest.raises(FrameError, match="camera is"):
        with EpisodeWriter(tmp_path / "cam", _meta()) as w2:
            w2.append({**f, "rgb": np.zeros((H, W + 8, 3), np.uint8), "depth": np.zeros((H, W + 8), np.float32)})
    with pytest.raises(EpisodeError, match="fps"):
        EpisodeWriter(tmp_path / "fps", EpisodeMeta(fps=0))


def test_paths_outside_the_root_are_refused(tmp_path):
    root = tmp_path / "root"
    root.mkdir()
    with pytest.raises(PathEscapeError, match="outside the data root"):
        EpisodeWriter("../evil", _meta(), root=root)
    with EpisodeWriter("inside/ep", _meta(), root=root) as w:
        w.append(_frame(0))
    assert len(open_episode("inside/ep", root=root)) == 1
    with pytest.raises(PathEscapeError):
        open_episode(tmp_path / "elsewhere", root=root)
    (root / "link").symlink_to(tmp_path)
    with pytest.raises(PathEscapeError):
        open_episode("link/x", root=root)


def test_list_episodes_and_set(tmp_path):
    for name, n in (("b", 2), ("a", 3)):
        with EpisodeWriter(tmp_path / "runs" / name, _meta(), flush_every=2) as w:
            for t in range(n):
                w.append(_frame(t))
    EpisodeWriter(tmp_path / "runs" / "c", _meta())  # still "recording": no frames, incomplete
    paths = list_episodes(tmp_path)
    assert [p.name for p in paths] == ["a", "b", "c"]
    s = EpisodeSet(tmp_path)
    assert len(s) == 3 and s.total_frames() == 5
    assert len(EpisodeSet(tmp_path, complete_only=True)) == 2
    rows = s.summaries()
    assert rows[0]["frames"] == 3 and rows[0]["calibrated"] and rows[2]["complete"] is False
    assert rows[0]["keys"]["rgb"] == [H, W, 3]


def test_benchmark_reports_throughput(tmp_path):
    r = benchmark(tmp_path, frames=6, size=(32, 64))
    assert r["write_mb_s"] > 0 and r["read_mb_s"] > 0 and r["frames"] == 6
    assert not any(tmp_path.iterdir())  # cleans up after itself


def test_episodes_info_command(tmp_path, capsys):
    from stereopatch.data.cli import episodes_info

    with EpisodeWriter(tmp_path / "ep_a", _meta(), flush_every=2) as w:
        for t in range(3):
            w.append(_frame(t))
        w.close({"success": False, "failure_class": "multi"})
    EpisodeWriter(tmp_path / "ep_b", EpisodeMeta(fps=5))  # recording, uncalibrated
    assert episodes_info(tmp_path) == 0
    out = capsys.readouterr().out
    assert "ep_a" in out and "complete" in out and "multi" in out and f"{W}x{H}" in out
    assert "ep_b" in out and "incomplete" in out and "uncalibrated" in out
    assert episodes_info(tmp_path, json=True) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["frames"] for r in rows] == [3, 0] and rows[0]["outcome"]["failure_class"] == "multi"
    (tmp_path / "ep_b" / "manifest.json").write_text("{")
    assert episodes_info(tmp_path) == 1
    assert "ERROR" in capsys.readouterr().out
    assert episodes_info(tmp_path / "nowhere") == 2
