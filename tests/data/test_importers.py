"""Importers: small fixture datasets written with the real libraries (pyarrow, PyAV, h5py, OpenCV),
imported as native episodes and compared with the values they were made from."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")
av = pytest.importorskip("av")
h5py = pytest.importorskip("h5py")
pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

from stereopatch.core import geometry as G  # noqa: E402
from stereopatch.data.cli import import_episodes  # noqa: E402
from stereopatch.data.importers import ImportFormatError, import_dataset  # noqa: E402
from stereopatch.data.importers.lerobot import DEPTH_QMAX, dequantize_depth  # noqa: E402
from stereopatch.data.store import PathEscapeError, open_episode  # noqa: E402
from stereopatch.data.pointcloud import UncalibratedError, observation_points  # noqa: E402

H, W = 32, 48
FPS = 10
DEPTH_Q = {"depth_min": 0.05, "depth_max": 4.0, "shift": 1.5, "use_log": True}


def _rgb(e: int, i: int, phase: int = 0) -> np.ndarray:
    # smooth content: video codecs reproduce it to within a few levels
    yy, xx = np.mgrid[0:H, 0:W]
    r = 60 + 2 * xx + 10 * i + 20 * e + phase
    g = 40 + 3 * yy + 5 * i
    b = 120 + xx + yy - 8 * e
    return np.clip(np.stack([r, g, b], -1), 0, 255).astype(np.uint8)


def _depth(e: int, i: int) -> np.ndarray:
    yy, xx = np.mgrid[0:H, 0:W]
    d = (0.4 + 0.03 * yy + 0.01 * xx + 0.1 * i + 0.2 * e).astype(np.float32)
    d[0, 0] = 0.0  # an invalid pixel: LeRobot's quantiser clips it to code 0
    return d


def _quantize(depth: np.ndarray, depth_min, depth_max, shift, use_log) -> np.ndarray:
    """LeRobot's forward quantiser, written out from its documented formula."""
    lo, hi = math.log(depth_min + shift), math.log(depth_max + shift)
    with np.errstate(divide="ignore", invalid="ignore"):
        norm = (np.log(depth.astype(np.float32) + shift) - lo) / (hi - lo)
    return np.rint(norm * DEPTH_QMAX).clip(0, DEPTH_QMAX).astype(np.uint16)


def _vec(e: int, i: int, n: int, salt: int) -> np.ndarray:
    return np.random.default_rng(1000 * salt + 10 * e + i).standard_normal(n).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# LeRobot v3 fixture


LENGTHS = {0: 5, 1: 4, 2: 3}
FILE_OF = {0: 0, 1: 0, 2: 1}  # episodes 0 and 1 share data/video file 0; episode 2 is in file 1
TASKS = ["pick the cube", "stack blocks"]


def _write_video(path: Path, frames: list[np.ndarray], depth: bool) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as out:
        s = out.add_stream("ffv1" if depth else "libx264", rate=FPS)
        s.width, s.height = W, H
        s.pix_fmt = "gray12le" if depth else "yuv420p"
        if not depth:
            s.options = {"crf": "4", "g": "3"}
        for k, img in enumerate(frames):
            fr = av.VideoFrame.from_ndarray(img, format="gray12le" if depth else "rgb24")
            fr.pts = k
            for pkt in s.encode(fr):
                out.mux(pkt)
        for pkt in s.encode():
            out.mux(pkt)


def make_lerobot(root: Path) -> Path:
    vid = {"video.fps": FPS, "video.codec": "h264", "video.pix_fmt": "yuv420p", "video.is_depth_map": False}
    features = {
        "observation.images.top": {"dtype": "video", "shape": [H, W, 3], "names": ["height", "width", "channels"], "info": vid},
        "observation.images.wrist": {"dtype": "video", "shape": [H, W, 3], "names": ["height", "width", "channels"], "info": vid},
        "observation.depth.top": {"dtype": "video", "shape": [H, W, 1], "names": ["height", "width", "channels"],
                                  "info": {"video.codec": "ffv1", "video.pix_fmt": "gray12le", "is_depth_map": True,
                                           **{f"video.{k}": v for k, v in DEPTH_Q.items()}}},
        "observation.images.side": {"dtype": "image", "shape": [H, W, 3], "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": [4], "names": {"motors": ["a", "b", "c", "d"]}},
        "action": {"dtype": "float32", "shape": [3], "names": ["x", "y", "z"]},
        "next.reward": {"dtype": "float32", "shape": [1], "names": None},
        **{k: {"dtype": t, "shape": [1], "names": None} for k, t in (
            ("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
            ("index", "int64"), ("task_index", "int64"))},
    }
    info = {"codebase_version": "v3.0", "robot_type": "test_arm", "fps": FPS, "total_episodes": 3,
            "total_frames": sum(LENGTHS.values()), "chunks_size": 1000, "features": features,
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"}
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info))
    # tasks.parquet as pandas writes it: task strings in an unnamed index column
    tasks = pa.table({"task_index": pa.array([0, 1], pa.int64()), "__index_level_0__": TASKS})
    tasks = tasks.replace_schema_metadata({b"pandas": json.dumps({"index_columns": ["__index_level_0__"]}).encode()})
    pq.write_table(tasks, root / "meta" / "tasks.parquet")

    ep_rows, index = [], 0
    by_file: dict[int, list[int]] = {}
    for e, f in FILE_OF.items():
        by_file.setdefault(f, []).append(e)
    for f, eps in by_file.items():
        cols = {k: [] for k in ("observation.state", "action", "next.reward", "timestamp", "frame_index",
                                "episode_index", "index", "task_index", "observation.images.side")}
        videos = {"observation.images.top": [], "observation.images.wrist": [], "observation.depth.top": []}
        for e in eps:
            t0 = len(videos["observation.images.top"]) / FPS
            for i in range(LENGTHS[e]):
                cols["observation.state"].append(_vec(e, i, 4, 1).tolist())
                cols["action"].append(_vec(e, i, 3, 2).tolist())
                cols["next.reward"].append(float(i == LENGTHS[e] - 1))
                cols["timestamp"].append(i / FPS)
                cols["frame_index"].append(i)
                cols["episode_index"].append(e)
                cols["index"].append(index)
                cols["task_index"].append(e % 2)
                ok, png = cv2.imencode(".png", cv2.cvtColor(_rgb(e, i, 7), cv2.COLOR_RGB2BGR))
                cols["observation.images.side"].append({"bytes": png.tobytes(), "path": None})
                videos["observation.images.top"].append(_rgb(e, i))
                videos["observation.images.wrist"].append(_rgb(e, i, 40))
                videos["observation.depth.top"].append(_quantize(_depth(e, i), **DEPTH_Q))
                index += 1
            row = {"episode_index": e, "tasks": [TASKS[e % 2]], "length": LENGTHS[e],
                   "data/chunk_index": 0, "data/file_index": f,
                   "dataset_from_index": index - LENGTHS[e], "dataset_to_index": index,
                   "stats/action/mean": [0.0, 0.0, 0.0]}
            for k in videos:
                row |= {f"videos/{k}/chunk_index": 0, f"videos/{k}/file_index": f,
                        f"videos/{k}/from_timestamp": t0, f"videos/{k}/to_timestamp": t0 + LENGTHS[e] / FPS}
            ep_rows.append(row)
        table = pa.table({
            "observation.state": pa.array(cols["observation.state"], pa.list_(pa.float32())),
            "action": pa.array(cols["action"], pa.list_(pa.float32())),
            "next.reward": pa.array(cols["next.reward"], pa.float32()),
            "timestamp": pa.array(cols["timestamp"], pa.float32()),
            **{k: pa.array(cols[k], pa.int64()) for k in ("frame_index", "episode_index", "index", "task_index")},
            "observation.images.side": pa.array(cols["observation.images.side"],
                                                pa.struct([("bytes", pa.binary()), ("path", pa.string())])),
        })
        p = root / "data" / "chunk-000" / f"file-{f:03d}.parquet"
        p.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, p)
        for k, frames in videos.items():
            _write_video(root / "videos" / k / "chunk-000" / f"file-{f:03d}.mp4", frames, depth="depth" in k)
    p = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    p.parent.mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(ep_rows), p)
    return root


@pytest.fixture(scope="module")
def lerobot_src(tmp_path_factory) -> Path:
    return make_lerobot(tmp_path_factory.mktemp("lerobot") / "ds")


def test_lerobot_depth_dequantisation_matches_lerobot_formula():
    q = np.array([0, 1, 2048, 4095], np.uint16)
    d = dequantize_depth(q, **DEPTH_Q)
    lo, hi = math.log(0.05 + 1.5), math.log(4.0 + 1.5)
    want = np.exp(q * (hi - lo) / 4095 + lo) - 1.5
    np.testing.assert_allclose(d, want, rtol=1e-6, atol=1e-6)  # float32 arithmetic, as LeRobot
    assert d[0] == pytest.approx(0.05, abs=1e-6) and d[-1] == pytest.approx(4.0, abs=1e-6)
    lin = dequantize_depth(q, 0.0, 4.095, 0.0, False)
    np.testing.assert_allclose(lin, q / 1000.0, rtol=1e-6)
    # LeRobot's defaults: 0.01 m .. 10 m, shift 3.5, log
    assert dequantize_depth(np.array([0, 4095])).tolist() == pytest.approx([0.01, 10.0], abs=1e-5)


def test_lerobot_round_trip(tmp_path, lerobot_src):
    src = lerobot_src
    out = tmp_path / "native"
    paths = import_dataset("lerobot", src, out)
    assert [p.name for p in paths] == ["episode_000000", "episode_000001", "episode_000002"]
    step = (math.log(4.0 + 1.5) - math.log(0.05 + 1.5)) / DEPTH_QMAX
    for e, p in enumerate(paths):
        ep = open_episode(p)
        assert len(ep) == LENGTHS[e] and ep.complete and ep.fps == FPS
        assert ep.task == TASKS[e % 2]
        assert ep.manifest["state_names"] == ["a", "b", "c", "d"] and ep.manifest["action_names"] == ["x", "y", "z"]
        assert ep.manifest["calibrated"] is False and ep.manifest["source"]["calibration"] == "missing"
        assert ep.manifest["source"]["keys"]["rgb"] == "observation.images.top"
        for i in range(LENGTHS[e]):
            f = ep.frame(i)
            err = np.abs(f["rgb"].astype(int) - _rgb(e, i))
            assert err.mean() < 2.0 and err.max() <= 16, (e, i, err.mean(), err.max())
            assert np.abs(f["wrist"].astype(int) - _rgb(e, i, 40)).mean() < 2.0
            np.testing.assert_array_equal(f["image.side"], _rgb(e, i, 7))  # PNG in parquet: exact
            # depth: exactly LeRobot's inverse of the stored codes, within half a code of the truth
            codes = _quantize(_depth(e, i), **DEPTH_Q)
            np.testing.assert_allclose(f["depth"], dequantize_depth(codes, **DEPTH_Q), rtol=1e-6)
            truth = _depth(e, i)
            ok = truth > 0
            assert np.all(np.abs(f["depth"][ok] - truth[ok]) <= (truth[ok] + 1.5) * step * 0.51 + 1e-6)
            assert f["depth"][0, 0] == pytest.approx(0.05, abs=1e-6)  # code 0 reads as depth_min (LeRobot)
            np.testing.assert_array_equal(f["state"], _vec(e, i, 4, 1))
            np.testing.assert_array_equal(f["action"], _vec(e, i, 3, 2))
            assert f["timestamp"] == pytest.approx(i / FPS)
            assert f["next.reward"] == (i == LENGTHS[e] - 1)
        obs = ep.observation(0).validate()
        assert obs.camera is None
        with pytest.raises(UncalibratedError):
            observation_points(obs)


def test_lerobot_selected_episode_calibration_and_zero_code(tmp_path, lerobot_src):
    src = lerobot_src
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 1.0]
    calib = {"rgb": {"K": G.intrinsics_from_fovy(45.0, W, H).tolist(), "T_world_from_cam": T.tolist(),
                     "width": W, "height": H}}
    (tmp_path / "calib.json").write_text(json.dumps(calib))
    (p,) = import_dataset("lerobot", src, tmp_path / "out", episodes=[2], calibration=tmp_path / "calib.json",
                          zero_code_invalid=True)
    ep = open_episode(p)
    assert ep.name == "episode_000002" and len(ep) == 3 and ep.manifest["calibrated"] is True
    obs = ep.observation(1)
    assert obs.depth[0, 0] == 0.0  # code 0 -> invalid on request
    pts, cols = observation_points(obs)
    assert len(pts) == H * W - 1 and cols.dtype == np.uint8


def test_lerobot_default_hevc_12bit_depth_decodes_to_codes(tmp_path):
    """LeRobot's default depth stream (HEVC, yuv420p12le) decodes to its 12-bit codes."""
    from stereopatch.data.importers.lerobot import _video_frames

    codes = [_quantize(_depth(0, i), **DEPTH_Q) for i in range(3)]
    path = tmp_path / "depth.mp4"
    with av.open(str(path), "w") as out:
        s = out.add_stream("libx265", rate=FPS)
        s.width, s.height, s.pix_fmt = W, H, "yuv420p12le"
        s.options = {"x265-params": "lossless=1:log-level=error"}
        for k, q in enumerate(codes):
            fr = av.VideoFrame.from_ndarray(q, format="gray12le")
            fr.pts = k
            for pkt in s.encode(fr):
                out.mux(pkt)
        for pkt in s.encode():
            out.mux(pkt)
    got = list(_video_frames(path, np.arange(3) / FPS, 0.04, True, "test"))
    assert len(got) == 3
    for g, q in zip(got, codes):
        assert g.dtype == np.uint16 and np.abs(g.astype(int) - q).max() <= 1


def test_lerobot_paths_stay_inside_the_dataset(tmp_path, lerobot_src):
    import shutil

    src = tmp_path / "copy"
    shutil.copytree(lerobot_src, src)
    info = json.loads((src / "meta" / "info.json").read_text())
    info["data_path"] = "../../{chunk_index}/secret-{file_index}.parquet"
    (src / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(PathEscapeError, match="outside the data root"):
        import_dataset("lerobot", src, tmp_path / "o", episodes=[0])


def test_import_command(tmp_path, capsys, lerobot_src):
    src = lerobot_src
    rc = import_episodes("lerobot", src, tmp_path / "cmd", episodes=[0, 1])
    assert rc == 0
    assert "imported 2 episodes" in capsys.readouterr().out
    assert import_episodes("lerobot", src, tmp_path / "cmd", episodes=[0]) == 2  # exists, no --overwrite
    assert "already exists" in capsys.readouterr().err
    assert import_episodes("lerobot", src, tmp_path / "cmd", episodes=[0], overwrite=True) == 0
    assert import_episodes("lerobot", src, tmp_path / "cmd2", episodes=[7]) == 2
    assert "episodes [7] are not in" in capsys.readouterr().err


def test_lerobot_bad_sources(tmp_path):
    with pytest.raises(ImportFormatError, match="no meta/info.json"):
        import_dataset("lerobot", tmp_path, tmp_path / "o")
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v2.1", "fps": 10}))
    with pytest.raises(ImportFormatError, match="not LeRobot v3"):
        import_dataset("lerobot", tmp_path, tmp_path / "o")
    with pytest.raises(ImportFormatError, match="unknown dataset format"):
        import_dataset("rlds", tmp_path, tmp_path / "o")
    (tmp_path / "c.json").write_text("{not json")
    with pytest.raises(ImportFormatError, match="not valid JSON"):
        import_dataset("act", tmp_path, tmp_path / "o", calibration=tmp_path / "c.json")


# ----------------------------------------------------------------------------------------------
# ACT


def make_act(root: Path) -> Path:
    root.mkdir(parents=True)
    for e, T in enumerate((6, 4, 5)):
        with h5py.File(root / f"episode_{e}.hdf5", "w") as f:
            f.attrs["sim"] = True
            compress = e == 2
            f.attrs["compress"] = compress
            obs = f.create_group("observations")
            imgs = obs.create_group("images")
            for cam, ph in (("top", 0), ("left_wrist", 40), ("angle", 90)):
                frames = np.stack([_rgb(e, i, ph) for i in range(T)])
                if compress:  # ALOHA: encoded rows, zero padded to a common length
                    enc = [cv2.imencode(".png", im)[1].ravel() for im in frames]
                    L = max(len(x) for x in enc) + 7
                    rows = np.zeros((T, L), np.uint8)
                    for i, x in enumerate(enc):
                        rows[i, :len(x)] = x
                    imgs.create_dataset(cam, data=rows)
                else:
                    imgs.create_dataset(cam, data=frames, chunks=(1, H, W, 3))
            obs.create_dataset("qpos", data=np.stack([_vec(e, i, 14, 3) for i in range(T)]).astype(np.float64))
            obs.create_dataset("qvel", data=np.stack([_vec(e, i, 14, 4) for i in range(T)]))
            f.create_dataset("action", data=np.stack([_vec(e, i, 14, 5) for i in range(T)]))
    return root


def test_act_round_trip(tmp_path):
    src = make_act(tmp_path / "act")
    paths = import_dataset("act", src, tmp_path / "native", task="insertion")
    assert [p.name for p in paths] == ["episode_0", "episode_1", "episode_2"]
    for e, p in enumerate(paths):
        ep = open_episode(p)
        assert ep.complete and ep.fps == 50.0 and ep.task == "insertion" and ep.camera is None
        assert ep.manifest["source"]["keys"]["rgb"] == "observations/images/top"
        for i in range(len(ep)):
            f = ep.frame(i)
            np.testing.assert_array_equal(f["rgb"], _rgb(e, i))
            np.testing.assert_array_equal(f["wrist"], _rgb(e, i, 40))
            np.testing.assert_array_equal(f["image.angle"], _rgb(e, i, 90))
            np.testing.assert_array_equal(f["state"], _vec(e, i, 14, 3))
            np.testing.assert_array_equal(f["action"], _vec(e, i, 14, 5))
            np.testing.assert_array_equal(f["qvel"], _vec(e, i, 14, 4))
        assert ep.observation(0).validate().state.shape == (14,)
    (p,) = import_dataset("act", src, tmp_path / "one", episodes=[1], fps=25.0,
                          rgb_camera="angle")
    ep = open_episode(p)
    assert ep.name == "episode_1" and ep.fps == 25.0
    np.testing.assert_array_equal(ep.frame(0)["rgb"], _rgb(1, 0, 90))
    np.testing.assert_array_equal(ep.frame(0)["image.top"], _rgb(1, 0))


def test_act_bad_sources(tmp_path):
    with pytest.raises(ImportFormatError, match="no episode_"):
        import_dataset("act", tmp_path, tmp_path / "o")
    with h5py.File(tmp_path / "episode_0.hdf5", "w") as f:
        f.create_dataset("action", data=np.zeros((3, 2)))
    with pytest.raises(ImportFormatError, match="not an ACT episode file"):
        import_dataset("act", tmp_path, tmp_path / "o")


# ----------------------------------------------------------------------------------------------
# robomimic


def make_robomimic(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1,
                                             "env_kwargs": {"control_freq": 20, "camera_names": ["agentview"]}})
        for e, (demo, T) in enumerate((("demo_0", 5), ("demo_1", 4), ("demo_10", 3))):
            g = data.create_group(demo)
            g.attrs["num_samples"] = T
            o = g.create_group("obs")
            o.create_dataset("agentview_image", data=np.stack([_rgb(e, i) for i in range(T)]))
            o.create_dataset("robot0_eye_in_hand_image", data=np.stack([_rgb(e, i, 40) for i in range(T)]))
            o.create_dataset("agentview_depth", data=np.stack([_depth(e, i)[..., None] for i in range(T)]))
            o.create_dataset("robot0_eef_pos", data=np.stack([_vec(e, i, 3, 6) for i in range(T)]).astype(np.float64))
            o.create_dataset("robot0_eef_quat", data=np.stack([_vec(e, i, 4, 7) for i in range(T)]))
            o.create_dataset("robot0_gripper_qpos", data=np.stack([_vec(e, i, 2, 8) for i in range(T)]))
            o.create_dataset("object", data=np.stack([_vec(e, i, 5, 9) for i in range(T)]))
            g.create_dataset("actions", data=np.stack([_vec(e, i, 7, 10) for i in range(T)]))
            rewards = np.zeros(T)
            if e != 1:
                rewards[-1] = 1.0
            g.create_dataset("rewards", data=rewards)
            g.create_dataset("dones", data=(rewards > 0).astype(np.int64))
            g.create_dataset("states", data=np.stack([_vec(e, i, 9, 11) for i in range(T)]).astype(np.float64))
    return path


def test_robomimic_round_trip(tmp_path):
    src = make_robomimic(tmp_path / "robomimic" / "image.hdf5")
    paths = import_dataset("robomimic", src.parent, tmp_path / "native")
    assert [p.name for p in paths] == ["demo_0", "demo_1", "demo_10"]
    for e, p in enumerate(paths):
        ep = open_episode(p)
        assert ep.complete and ep.fps == 20.0 and ep.task == "Lift"
        assert ep.outcome["success"] is (e != 1)
        assert ep.manifest["state_names"][:3] == ["robot0_eef_pos[0]", "robot0_eef_pos[1]", "robot0_eef_pos[2]"]
        assert "depth" not in ep.keys  # robomimic depth is not assumed metric
        for i in range(len(ep)):
            f = ep.frame(i)
            np.testing.assert_array_equal(f["rgb"], _rgb(e, i))
            np.testing.assert_array_equal(f["wrist"], _rgb(e, i, 40))
            want_state = np.concatenate([_vec(e, i, 3, 6), _vec(e, i, 4, 7), _vec(e, i, 2, 8)])
            np.testing.assert_array_equal(f["state"], want_state)
            np.testing.assert_array_equal(f["obs.object"], _vec(e, i, 5, 9))
            np.testing.assert_array_equal(f["obs.agentview_depth"][..., 0], _depth(e, i))
            np.testing.assert_array_equal(f["action"], _vec(e, i, 7, 10))
            np.testing.assert_array_equal(f["sim_state"], _vec(e, i, 9, 11).astype(np.float64))
            assert f["reward"] == (1.0 if (e != 1 and i == len(ep) - 1) else 0.0)


def test_robomimic_depth_key_and_flip(tmp_path):
    src = make_robomimic(tmp_path / "image.hdf5")
    (p,) = import_dataset("robomimic", src, tmp_path / "native", episodes=[2], depth_key="agentview_depth",
                          flip_vertical=True, state_keys=["object"])
    ep = open_episode(p)
    f = ep.frame(1)
    np.testing.assert_array_equal(f["rgb"], _rgb(2, 1)[::-1])
    np.testing.assert_array_equal(f["depth"], _depth(2, 1)[::-1])
    np.testing.assert_array_equal(f["state"], _vec(2, 1, 5, 9))
    assert ep.observation(1).validate().depth.shape == (H, W)


def test_robomimic_bad_sources(tmp_path):
    with h5py.File(tmp_path / "x.hdf5", "w") as f:
        f.create_group("mask")
    with pytest.raises(ImportFormatError, match="no /data group"):
        import_dataset("robomimic", tmp_path / "x.hdf5", tmp_path / "o")
    src = make_robomimic(tmp_path / "r" / "image.hdf5")
    with pytest.raises(ImportFormatError, match="state key 'nope'"):
        import_dataset("robomimic", src, tmp_path / "o", state_keys=["nope"])
