"""LeRobot v3.0 export: simulator demonstrations and a recorded rollout written as LeRobot writes a
dataset, checked file by file (pyarrow, PyAV) and round-tripped through our own importer."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

av = pytest.importorskip("av")
pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

from stereopatch.data.cli import export_episodes  # noqa: E402
from stereopatch.data.exporters import ExportError, export_lerobot  # noqa: E402
from stereopatch.data.importers import import_dataset  # noqa: E402
from stereopatch.data.importers.lerobot import depth_step, quantize_depth  # noqa: E402
from stereopatch.data.store import EpisodeMeta, EpisodeWriter, open_episode  # noqa: E402
from stereopatch.envs.collect import collect_episodes  # noqa: E402

RGB_KEYS = ("rgb", "rgb_right", "wrist")


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos")
    collect_episodes("stack_extract", 2, root / "eps", seed=3, progress=False, fsync=False)
    return root / "eps"


class _Idle:
    """A controller that keeps the gripper where it is, open: the task fails at its step limit."""

    chunk_shape = None
    name = "idle"
    last = None

    def reset(self, seed=None):
        pass

    def act(self, obs):
        return np.array([*obs.state[:3], 0.0], np.float32)


@pytest.fixture(scope="module")
def rollout(tmp_path_factory):
    """One failed rollout recorded by the workbench's runner and recorder."""
    from workbench.rollout.drivers import make_sim_env
    from workbench.rollout.recorder import RolloutRecorder
    from workbench.rollout.runner import RunConfig, Runner

    root = tmp_path_factory.mktemp("rollout") / "rec"
    env = make_sim_env("stack_extract", max_steps=12)
    try:
        rec = RolloutRecorder(root, fsync=False)
        r = Runner(env, _Idle(), RunConfig(episodes=1, seed=5, realtime=False), recorder=rec)
        r.start()
        assert r.wait(120)
        rec.close()
    finally:
        env.close()
    assert r.error is None
    return root


@pytest.fixture(scope="module")
def exported(demos, tmp_path_factory):
    out = tmp_path_factory.mktemp("lr") / "dataset"
    summary = export_lerobot([demos], out)
    return demos, out, summary


def _read(path):
    return pq.read_table(path)


def test_layout_and_info_json_as_lerobot_writes_them(exported):
    demos, out, summary = exported
    info = json.loads((out / "meta" / "info.json").read_text())
    eps = [open_episode(p) for p in sorted(demos.iterdir())]
    n = sum(len(e) for e in eps)
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20 and isinstance(info["fps"], int)
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (2, n, 1)
    assert info["splits"] == {"train": "0:2"} and info["chunks_size"] == 1000
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    f = info["features"]
    H, W = eps[0].manifest["arrays"]["rgb"]["shape"][:2]
    assert f["observation.state"] == {"dtype": "float32", "shape": [4], "names": ["x", "y", "z", "opening"]}
    assert f["action"]["names"] == ["x", "y", "z", "gripper"]
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert f[k]["shape"] == [1] and f[k]["names"] is None
    d = f["observation.images.depth"]
    assert d["dtype"] == "video" and d["shape"] == [H, W, 1] and d["names"] == ["height", "width", "channels"]
    di = d["info"]
    assert di["is_depth_map"] is True and di["video.codec"] == "hevc" and di["video.pix_fmt"] == "gray12le"
    assert (di["video.depth_min"], di["video.depth_max"], di["video.shift"], di["video.use_log"]) == (0.01, 10.0, 3.5, True)
    assert di["video.extra_options"] == {"x265-params": "lossless=1:bframes=0"} and di["depth_unit"] == "m"
    assert di["video.channels"] == 1 and di["video.fps"] == 20 and di["has_audio"] is False
    ri = f["observation.images.rgb"]["info"]
    assert (ri["video.codec"], ri["video.pix_fmt"], ri["video.channels"], ri["is_depth_map"]) == ("av1", "yuv420p", 3, False)
    assert (ri["video.g"], ri["video.crf"], ri["video.preset"]) == (2, 30, 12)
    for k in ("rgb", "rgb_right", "wrist", "depth"):
        assert (out / "videos" / f"observation.images.{k}" / "chunk-000" / "file-000.mp4").is_file()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]  # no temporary folder left


def test_parquet_files_tasks_and_episode_rows(exported):
    demos, out, _ = exported
    eps = [open_episode(p) for p in sorted(demos.iterdir())]
    tasks = _read(out / "meta" / "tasks.parquet")
    assert tasks.column("task").to_pylist() == ["stack_extract"] and tasks.column("task_index").to_pylist() == [0]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]  # pandas' index, as LeRobot
    data = _read(out / "data" / "chunk-000" / "file-000.parquet")
    assert data.schema.field("observation.state").type == pa.list_(pa.float32(), 4)
    assert data.schema.field("timestamp").type == pa.float32()
    rows = _read(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    start = 0
    for e, (ep, row) in enumerate(zip(eps, rows)):
        n = len(ep)
        assert (row["episode_index"], row["length"], row["tasks"]) == (e, n, ["stack_extract"])
        assert (row["dataset_from_index"], row["dataset_to_index"]) == (start, start + n)
        for k in ("rgb", "depth"):
            v = f"videos/observation.images.{k}"
            assert row[f"{v}/from_timestamp"] == pytest.approx(start / 20)
            assert row[f"{v}/to_timestamp"] == pytest.approx((start + n) / 20)
        mine = data.filter(pa.compute.equal(data.column("episode_index"), e))
        np.testing.assert_array_equal(np.stack(mine.column("observation.state").to_numpy(zero_copy_only=False)),
                                      ep.array("state"))
        np.testing.assert_array_equal(mine.column("index").to_numpy(), np.arange(start, start + n))
        np.testing.assert_allclose(mine.column("timestamp").to_numpy(), np.arange(n) / 20, atol=1e-6)
        assert row["outcome/success"] is ep.outcome["success"] and json.loads(row["outcome/json"]) == ep.outcome
        assert row["stats/observation.state/count"] == [n]
        np.testing.assert_allclose(row["stats/action/mean"], ep.array("action").mean(0), rtol=1e-6)
        start += n


def test_depth_video_holds_lerobots_codes_losslessly(exported):
    demos, out, _ = exported
    depth = np.concatenate([open_episode(p).array("depth") for p in sorted(demos.iterdir())])
    with av.open(str(out / "videos" / "observation.images.depth" / "chunk-000" / "file-000.mp4")) as c:
        st = c.streams.video[0]
        assert st.codec.canonical_name == "hevc" and st.pix_fmt == "gray12le"
        codes = np.stack([fr.to_ndarray(format="gray12le") for fr in c.decode(st)])
    np.testing.assert_array_equal(codes, quantize_depth(depth))
    # LeRobot's forward quantiser, written out from its formula (depth_utils.quantize_depth)
    d = np.array([0.01, 0.5, 0.7, 1.2, 9.99], np.float32)
    lo, hi = math.log(np.float32(0.01) + np.float32(3.5)), math.log(np.float32(10.0) + np.float32(3.5))
    want = np.rint((np.log(d + np.float32(3.5)) - lo) / (hi - lo) * 4095).clip(0, 4095)
    np.testing.assert_array_equal(quantize_depth(d), want)
    assert depth_step(0.7) * 1e3 == pytest.approx(1.38, abs=0.01)  # ~1.4 mm per code at 0.7 m


def test_stats_json_matches_the_frames(exported):
    demos, out, _ = exported
    stats = json.loads((out / "meta" / "stats.json").read_text())
    state = np.concatenate([open_episode(p).array("state") for p in sorted(demos.iterdir())]).astype(np.float64)
    s = stats["observation.state"]
    np.testing.assert_allclose(s["mean"], state.mean(0), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(s["std"], state.std(0), rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(s["min"], state.min(0))
    np.testing.assert_allclose(s["max"], state.max(0))
    assert s["count"] == [len(state)] and set(s) >= {"q01", "q10", "q50", "q90", "q99"}
    rgb = stats["observation.images.rgb"]
    assert np.asarray(rgb["mean"]).shape == (3, 1, 1) and 0 <= np.min(rgb["min"]) <= np.max(rgb["max"]) <= 1
    dep = stats["observation.images.depth"]
    assert np.asarray(dep["mean"]).shape == (1, 1, 1) and 0.5 < np.asarray(dep["max"]).item() < 1.5  # metres


def test_round_trip_through_our_importer(exported, tmp_path):
    demos, out, _ = exported
    back = import_dataset("lerobot", out, tmp_path / "back")
    for p, q in zip(sorted(demos.iterdir()), back):
        a, b = open_episode(p), open_episode(q)
        assert len(a) == len(b) and b.task == a.task and b.outcome == a.outcome
        assert b.manifest["state_names"] == a.manifest["state_names"]
        for k in ("state", "action"):
            np.testing.assert_array_equal(b.array(k), a.array(k))  # exact
        da, db = a.array("depth"), b.array("depth")
        bound = depth_step(da) / 2 + 1e-6  # half a quantiser step at each pixel's depth
        assert (np.abs(db - da) <= bound).all(), np.abs(db - da).max()
        for k in RGB_KEYS:  # AV1 at CRF 30, yuv420p: codec error only
            x, y = a.array(k).astype(np.float64), b.array(k).astype(np.float64)
            psnr = 10 * np.log10(255 ** 2 / np.mean((x - y) ** 2))
            assert psnr > 28, (k, psnr)
            assert np.mean(np.abs(x - y)) < np.mean(np.abs(x[1:] - y[:-1])) or len(x) < 2  # frames not shifted
        np.testing.assert_allclose(b.camera.K, a.camera.K)
        np.testing.assert_allclose(b.camera.T_world_from_cam, a.camera.T_world_from_cam)
        assert b.manifest["source"]["calibration"] == "lerobot calibration/cameras"


def test_recorded_rollout_exports_outcome_and_failure_class(rollout, tmp_path):
    (path,) = sorted(p for p in rollout.iterdir() if p.is_dir())
    ep = open_episode(path)
    assert ep.outcome["success"] is False and ep.outcome["failure_class"]
    out = tmp_path / "lr"
    summary = export_lerobot([rollout], out, rgb_codec="h264")
    feats = json.loads((out / "meta" / "info.json").read_text())["features"]
    assert feats["policy_action"]["dtype"] == "float32" and feats["intervened"] == {"dtype": "bool", "shape": [1], "names": None}
    row = _read(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()[0]
    assert row["outcome/success"] is False and row["outcome/failure_class"] == ep.outcome["failure_class"]
    assert json.loads(row["outcome/json"]) == ep.outcome
    (q,) = import_dataset("lerobot", out, tmp_path / "back")
    b = open_episode(q)
    assert b.outcome == ep.outcome
    for k in ("state", "action", "policy_action"):
        np.testing.assert_array_equal(b.array(k), ep.array(k))
    np.testing.assert_array_equal(b.array("intervened"), ep.array("intervened"))
    assert "t_wall" in summary["features"]


def test_existing_output_is_refused_and_overwrite_replaces_it(demos, tmp_path, capsys):
    out = tmp_path / "ds"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    with pytest.raises(ExportError, match="exists: pass --overwrite"):
        export_lerobot([demos], out)
    assert export_episodes([demos], out, progress=False) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert export_episodes([demos], out, overwrite=True, progress=False, depth_codec="none") == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["episodes"] == 2 and summary["skipped_keys"] == {"depth": "--depth-codec none"}
    assert not (out / "keep.txt").exists() and (out / "meta" / "info.json").is_file()
    assert "observation.images.depth" not in json.loads((out / "meta" / "info.json").read_text())["features"]


def test_interrupted_export_leaves_no_dataset_that_looks_complete(demos, tmp_path):
    def stop(done, total):
        if done == total // 2:
            raise KeyboardInterrupt

    out = tmp_path / "ds"
    with pytest.raises(KeyboardInterrupt):
        export_lerobot([demos], out, progress=stop)
    assert list(tmp_path.iterdir()) == []  # neither the dataset nor its temporary folder
    export_lerobot([demos], out, depth_codec="none")
    before = (out / "meta" / "info.json").read_text()
    with pytest.raises(KeyboardInterrupt):
        export_lerobot([demos], out, overwrite=True, progress=stop)
    assert (out / "meta" / "info.json").read_text() == before  # the old dataset is untouched
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]


def test_frame_rate_and_source_errors(demos, tmp_path):
    meta = EpisodeMeta(fps=12.5, task="t")
    with EpisodeWriter(tmp_path / "eps" / "odd", meta) as w:
        for i in range(3):
            w.append({"state": np.zeros(2, np.float32) + i, "action": np.ones(2, np.float32)})
        w.close({"success": None})
    with pytest.raises(ExportError, match="integer fps"):
        export_lerobot([tmp_path / "eps"], tmp_path / "o")
    s = export_lerobot([tmp_path / "eps"], tmp_path / "o", fps=12)
    assert s["fps"] == 12 and json.loads((tmp_path / "o" / "meta" / "info.json").read_text())["video_path"] is None
    with pytest.raises(ExportError, match="different frame rates"):
        export_lerobot([tmp_path / "eps", demos], tmp_path / "o2")
    with pytest.raises(ExportError, match="does not exist"):
        export_lerobot([tmp_path / "nope"], tmp_path / "o3")
    with pytest.raises(ExportError, match="unknown depth codec"):
        export_lerobot([demos], tmp_path / "o4", depth_codec="png")
    (p,) = import_dataset("lerobot", tmp_path / "o", tmp_path / "back")
    np.testing.assert_array_equal(open_episode(p).array("state"), open_episode(tmp_path / "eps" / "odd").array("state"))
