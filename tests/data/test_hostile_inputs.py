"""Hostile files: every importer and the exporter refuse them with one clear line, never a traceback.

The corpus (the ``tests/data/hostile/`` set: one folder per case) is generated at test time under
pytest's tmp folder (``<tmp>/hostile/<case>``), never checked in: small valid datasets written with
the real libraries (pyarrow, PyAV, h5py, OpenCV, the episode store) and then damaged one way each.
The table maps each case to the words its error must contain and the file it must name; every case
runs through the Python API, a few through the real ``stereopatch`` command (a subprocess: exit
status 2, one line on stderr, no traceback).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import tracemalloc
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")
av = pytest.importorskip("av")
h5py = pytest.importorskip("h5py")
pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
zarr = pytest.importorskip("zarr")

from stereopatch.data.exporters import export_lerobot  # noqa: E402
from stereopatch.data.importers import import_dataset  # noqa: E402
from stereopatch.data.importers.common import MAX_FRAME_BYTES, MAX_IMAGE_SIDE  # noqa: E402
from stereopatch.data.store import EpisodeMeta, EpisodeWriter, open_episode  # noqa: E402
from stereopatch.core.validation import DataError  # noqa: E402

H, W, N, FPS = 16, 24, 3, 10
ROOT = Path(__file__).resolve().parents[2]


def _rgb(i: int, phase: int = 0) -> np.ndarray:
    yy, xx = np.mgrid[0:H, 0:W]
    return np.clip(np.stack([40 + 5 * xx + 9 * i + phase, 30 + 7 * yy, 120 + xx + yy], -1), 0, 255).astype(np.uint8)


def _png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    assert ok
    return buf.tobytes()


def _write_video(path: Path, frames: list[np.ndarray]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    with av.open(str(path), "w") as out:
        s = out.add_stream("libx264", rate=FPS)
        s.width, s.height, s.pix_fmt = w, h, "yuv420p"
        s.options = {"crf": "4", "g": "2"}
        for k, img in enumerate(frames):
            fr = av.VideoFrame.from_ndarray(img, format="rgb24")
            fr.pts = k
            for pkt in s.encode(fr):
                out.mux(pkt)
        for pkt in s.encode():
            out.mux(pkt)


# ----------------------------------------------------------------------------------------------
# valid sources the cases damage


def make_lerobot(root: Path, *, n: int = N, side_cells: list[dict] | None = None,
                 video: list[np.ndarray] | None = None) -> Path:
    """A one-episode LeRobot v3 dataset: a video feature, a parquet image feature, state, action."""
    vid = {"video.fps": FPS, "video.codec": "h264", "video.pix_fmt": "yuv420p", "video.is_depth_map": False}
    features = {
        "observation.images.top": {"dtype": "video", "shape": [H, W, 3], "names": ["height", "width", "channels"],
                                   "info": vid},
        "observation.images.side": {"dtype": "image", "shape": [H, W, 3], "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": [2], "names": ["a", "b"]},
        "action": {"dtype": "float32", "shape": [2], "names": ["x", "y"]},
        **{k: {"dtype": t, "shape": [1], "names": None} for k, t in (
            ("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
            ("index", "int64"), ("task_index", "int64"))},
    }
    info = {"codebase_version": "v3.0", "robot_type": "arm", "fps": FPS, "total_episodes": 1, "total_frames": n,
            "features": features, "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"}
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info))
    pq.write_table(pa.table({"task_index": pa.array([0], pa.int64()), "task": ["pick"]}), root / "meta" / "tasks.parquet")
    row = {"episode_index": 0, "tasks": ["pick"], "length": n, "data/chunk_index": 0, "data/file_index": 0,
           "videos/observation.images.top/chunk_index": 0, "videos/observation.images.top/file_index": 0,
           "videos/observation.images.top/from_timestamp": 0.0,
           "videos/observation.images.top/to_timestamp": n / FPS}
    pq.write_table(pa.Table.from_pylist([row]), root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    cells = side_cells if side_cells is not None else [{"bytes": _png(_rgb(i, 60)), "path": None} for i in range(n)]
    table = pa.table({
        "observation.state": pa.array([[0.1 * i, 1.0] for i in range(n)], pa.list_(pa.float32())),
        "action": pa.array([[1.0, -0.5 * i] for i in range(n)], pa.list_(pa.float32())),
        "timestamp": pa.array([i / FPS for i in range(n)], pa.float32()),
        **{k: pa.array(list(range(n)) if k in ("frame_index", "index") else [0] * n, pa.int64())
           for k in ("frame_index", "episode_index", "index", "task_index")},
        "observation.images.side": pa.array(cells, pa.struct([("bytes", pa.binary()), ("path", pa.string())])),
    })
    (root / "data" / "chunk-000").mkdir(parents=True)
    pq.write_table(table, root / "data" / "chunk-000" / "file-000.parquet")
    _write_video(root / "videos" / "observation.images.top" / "chunk-000" / "file-000.mp4",
                 video if video is not None else [_rgb(i) for i in range(max(n, 1))])
    return root


def make_robomimic(path: Path, *, n: int = N, image_shape: tuple[int, ...] | None = None,
                   env_args: str | None = None, reward_rows: int | None = None) -> Path:
    """A one-demo robomimic file. ``image_shape`` (T, H, W, 3) is created without writing a pixel
    (chunked, never written: HDF5 allocates nothing on disk for it)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = env_args if env_args is not None else json.dumps(
            {"env_name": "Lift", "type": 1, "env_kwargs": {"control_freq": 20}})
        g = data.create_group("demo_0")
        o = g.create_group("obs")
        if image_shape is None:
            o.create_dataset("agentview_image", data=np.stack([_rgb(i) for i in range(n)]) if n else
                             np.zeros((0, H, W, 3), np.uint8))
        else:
            chunks = None if 0 in image_shape else tuple(min(s, c) for s, c in zip(image_shape, (1, 512, 512, 3)))
            o.create_dataset("agentview_image", shape=image_shape, dtype=np.uint8, chunks=chunks)
        o.create_dataset("robot0_eef_pos", data=np.arange(3 * n, dtype=np.float64).reshape(n, 3))
        g.create_dataset("actions", data=np.ones((n, 7), np.float32))
        r = reward_rows if reward_rows is not None else n
        g.create_dataset("rewards", data=(np.arange(r) == r - 1).astype(np.float64))
    return path


def make_native(root: Path, *, nan_at: tuple[str, int, int] | None = None) -> Path:
    """One native episode (rgb, state, action); ``nan_at=(key, frame, index)`` then writes a NaN
    straight into the stored array (the writer itself refuses one)."""
    ep = root / "e0"
    with EpisodeWriter(ep, EpisodeMeta(fps=FPS, task="pick")) as w:
        for i in range(N):
            w.append({"rgb": _rgb(i), "state": np.array([0.1 * i, 1.0, 2.0], np.float32),
                      "action": np.array([1.0, -0.5 * i], np.float32)})
        w.close({"success": True})
    if nan_at is not None:
        key, t, j = nan_at
        a = zarr.open_array(str(ep / "data" / key), mode="r+")
        a[t, j] = np.nan
    return root


# ----------------------------------------------------------------------------------------------
# the cases


def _edit_info(fn: Callable[[dict], object]) -> Callable[[Path], Path]:
    def build(d: Path) -> Path:
        make_lerobot(d)
        p = d / "meta" / "info.json"
        p.write_text(json.dumps(fn(json.loads(p.read_text()))))
        return d
    return build


def _set(key: str, value) -> Callable[[dict], dict]:
    return lambda info: {**info, key: value}


def _feature_shape(shape) -> Callable[[dict], dict]:
    def fn(info):
        info["features"]["observation.images.side"]["shape"] = shape
        return info
    return fn


def _depth_info(finfo: dict) -> Callable[[dict], dict]:
    def fn(info):
        info["features"]["observation.images.top"]["info"] = finfo
        return info
    return fn


def _truncate(rel: str) -> Callable[[Path], Path]:
    def build(d: Path) -> Path:
        make_lerobot(d)
        p = d / rel
        b = p.read_bytes()
        p.write_bytes(b[: len(b) // 2])
        return d
    return build


OUTSIDE_IMAGE = _rgb(0, 200)  # the file a traversal would read; its pixels must never be imported


def _outside(d: Path) -> Path:
    """A PNG next to the dataset folder (outside it)."""
    p = d.parent / f"{d.name}-outside.png"
    p.write_bytes(_png(OUTSIDE_IMAGE))
    return p


def _image_path(kind: str) -> Callable[[Path], Path]:
    def build(d: Path) -> Path:
        out = _outside(d)
        # symlink: a relative path inside the folder whose file is a link leading out
        rel = {"absolute": str(out), "dotdot": f"../{out.name}", "symlink": "images/link.png"}[kind]
        make_lerobot(d, side_cells=[{"bytes": None, "path": rel}] * N)
        if kind == "symlink":
            (d / "images").mkdir()
            (d / "images" / "link.png").symlink_to(out)
        return d
    return build


def _png_bomb(d: Path) -> Path:
    """A PNG whose header declares 20000 x 20000 pixels (decoding it would allocate 1.1 GiB)."""
    real = _png(_rgb(0))
    hdr = bytearray(real[:33])
    hdr[16:20] = (20000).to_bytes(4, "big")
    hdr[20:24] = (20000).to_bytes(4, "big")
    return make_lerobot(d, side_cells=[{"bytes": bytes(hdr) + real[33:], "path": None}] * N)


def _wide_video(d: Path) -> Path:
    """info.json declares 16 x 24, the mp4 stream's header says 16 x 4104."""
    wide = np.zeros((H, MAX_IMAGE_SIDE + 8, 3), np.uint8)
    return make_lerobot(d, video=[wide] * N)


def _robomimic(**kw) -> Callable[[Path], Path]:
    return lambda d: make_robomimic(d / "x.hdf5", **kw).parent


def _robomimic_not_hdf5(d: Path) -> Path:
    p = make_robomimic(d / "x.hdf5")
    b = p.read_bytes()
    p.write_bytes(b[:200])
    return d


def _native(**kw) -> Callable[[Path], Path]:
    return lambda d: make_native(d, **kw)


@dataclass(frozen=True)
class Case:
    fmt: str                     # lerobot / robomimic / export
    build: Callable[[Path], Path]
    expect: str                  # words the error must contain
    names: str                   # the file (or field) the error must name
    kind: str = "invalid"        # DataError.kind
    cli: bool = False            # also run through the real command


CASES: dict[str, Case] = {
    # LeRobot: info.json
    "lerobot_fps_zero": Case("lerobot", _edit_info(_set("fps", 0)), "fps: must be > 0", "info.json", cli=True),
    "lerobot_fps_string": Case("lerobot", _edit_info(_set("fps", "fast")), "fps: expected a number, got 'fast'",
                               "info.json"),
    "lerobot_info_list": Case("lerobot", _edit_info(lambda i: [i]), "expected a JSON object, got list", "info.json"),
    "lerobot_features_list": Case("lerobot", _edit_info(lambda i: {**i, "features": list(i["features"])}),
                                  "features: expected an object of features, got list", "info.json", cli=True),
    "lerobot_feature_not_object": Case("lerobot", _edit_info(lambda i: {**i, "features": {"action": 3}}),
                                       "features.action: expected a feature object", "info.json"),
    "lerobot_data_path_number": Case("lerobot", _edit_info(_set("data_path", 7)),
                                     "data_path: expected a path template string", "info.json"),
    "lerobot_template_unknown_field": Case("lerobot", _edit_info(_set("data_path", "data/{nope}.parquet")),
                                           "data_path: the template 'data/{nope}.parquet' cannot be filled",
                                           "info.json"),
    "lerobot_depth_param_string": Case("lerobot", _edit_info(_depth_info({"is_depth_map": True, "video.depth_min": "x"})),
                                       "features.observation.images.top.info.video.depth_min: expected a number",
                                       "info.json"),
    # LeRobot: sizes, bounded from info.json and the headers before anything is decoded
    "lerobot_feature_20000px": Case("lerobot", _edit_info(_feature_shape([20000, 20000, 3])),
                                    f"exceeds the limit of {MAX_IMAGE_SIDE} pixels per side", "info.json"),
    "lerobot_feature_0x0": Case("lerobot", _edit_info(_feature_shape([0, 0, 3])), "image of 0 x 0 pixels is empty",
                                "info.json"),
    "lerobot_feature_shape_string": Case("lerobot", _edit_info(_feature_shape("big")),
                                         "expected [height, width, channels], got 'big'", "info.json"),
    "lerobot_png_header_20000px": Case("lerobot", _png_bomb, "image of 20000 x 20000 pixels exceeds the limit",
                                       "observation.images.side"),
    "lerobot_video_header_too_wide": Case("lerobot", _wide_video, f"image of {H} x {MAX_IMAGE_SIDE + 8} pixels exceeds",
                                          "file-000.mp4"),
    # LeRobot: damaged files
    "lerobot_truncated_parquet": Case("lerobot", _truncate("data/chunk-000/file-000.parquet"),
                                      "not a readable parquet file", "file-000.parquet", cli=True),
    "lerobot_truncated_episodes_parquet": Case("lerobot", _truncate("meta/episodes/chunk-000/file-000.parquet"),
                                               "not a readable parquet file", "meta/episodes/chunk-000/file-000.parquet"),
    "lerobot_truncated_mp4": Case("lerobot", _truncate("videos/observation.images.top/chunk-000/file-000.mp4"),
                                  "cannot decode the video", "file-000.mp4", cli=True),
    "lerobot_zero_frames": Case("lerobot", lambda d: make_lerobot(d, n=0), "0 frames", "file-000.parquet"),
    # LeRobot: image cells {bytes: null, path: P} must stay inside the dataset
    "lerobot_image_path_absolute": Case("lerobot", _image_path("absolute"), "is absolute", "observation.images.side",
                                        kind="not_allowed", cli=True),
    "lerobot_image_path_dotdot": Case("lerobot", _image_path("dotdot"), "outside the data root", "-outside.png",
                                      kind="not_allowed"),
    "lerobot_image_path_symlink_out": Case("lerobot", _image_path("symlink"), "outside the data root", "-outside.png",
                                           kind="not_allowed"),
    # robomimic
    "robomimic_env_args_list": Case("robomimic", _robomimic(env_args="[1, 2]"),
                                    "data.attrs.env_args: expected a JSON object, got list", "x.hdf5", cli=True),
    "robomimic_env_args_not_json": Case("robomimic", _robomimic(env_args="{nope"),
                                        "data.attrs.env_args: not valid JSON", "x.hdf5"),
    "robomimic_env_kwargs_list": Case("robomimic", _robomimic(env_args=json.dumps({"env_kwargs": [20]})),
                                      "env_args.env_kwargs: expected a JSON object, got list", "x.hdf5"),
    "robomimic_control_freq_string": Case("robomimic", _robomimic(env_args=json.dumps({"env_kwargs": {"control_freq": "fast"}})),
                                          "control_freq: expected a number, got 'fast'", "x.hdf5"),
    "robomimic_control_freq_zero": Case("robomimic", _robomimic(env_args=json.dumps({"env_kwargs": {"control_freq": 0}})),
                                        "control_freq: must be > 0", "x.hdf5"),
    "robomimic_frame_20000px": Case("robomimic", _robomimic(n=1, image_shape=(1, 20000, 20000, 3)),
                                    "image of 20000 x 20000 pixels exceeds the limit", "data/demo_0/obs/agentview_image",
                                    cli=True),
    "robomimic_frame_0x0": Case("robomimic", _robomimic(image_shape=(N, 0, 0, 3)), "image of 0 x 0 pixels is empty",
                                "data/demo_0/obs/agentview_image", cli=True),
    "robomimic_zero_frames": Case("robomimic", _robomimic(n=0), "holds 0 frames", "data/demo_0/actions", cli=True),
    "robomimic_reward_rows": Case("robomimic", _robomimic(reward_rows=N - 1), f"has {N - 1} rows, actions {N}",
                                  "data/demo_0/rewards"),
    "robomimic_truncated_file": Case("robomimic", _robomimic_not_hdf5, "not a readable HDF5 file", "x.hdf5"),
    # exporter
    "export_state_nan": Case("export", _native(nan_at=("state", 2, 1)), "state[1]: frame 2 holds nan", "e0",
                             cli=True),
    "export_action_nan": Case("export", _native(nan_at=("action", 0, 0)), "action[0]: frame 0 holds nan", "e0"),
}


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> dict[str, Path]:
    """Generate every hostile case: ``<tmp>/hostile/<case>``."""
    root = tmp_path_factory.mktemp("data") / "hostile"
    root.mkdir()
    return {name: case.build(root / name) for name, case in CASES.items()}


def _run_api(case: Case, src: Path, out: Path) -> None:
    if case.fmt == "export":
        export_lerobot([src], out, rgb_codec="h264")
    else:
        import_dataset(case.fmt, src, out)


@pytest.mark.parametrize("name", list(CASES))
def test_hostile_case_refused_through_the_api(name, corpus, tmp_path):
    case = CASES[name]
    out = tmp_path / "out"
    with pytest.raises(DataError) as ei:
        _run_api(case, corpus[name], out)
    msg = str(ei.value)
    assert case.expect in msg, msg
    assert case.names in msg, msg
    assert "\n" not in msg and ei.value.kind == case.kind, (msg, ei.value.kind)
    if case.fmt == "export":
        assert not out.exists() and not list(tmp_path.glob(".out.partial-*"))  # nothing half-written is left
    else:  # a refused source leaves no episode folder, not even a half-written one
        assert not out.exists() or not any(out.iterdir()), list(out.iterdir())


def _cli(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "stereopatch.cli", *args], capture_output=True, text=True,
                          timeout=120, env=env, cwd=ROOT)


@pytest.mark.parametrize("name", [n for n, c in CASES.items() if c.cli])
def test_hostile_case_refused_by_the_command(name, corpus, tmp_path):
    case = CASES[name]
    if case.fmt == "export":
        r = _cli("export", "--src", str(corpus[name]), "--out", str(tmp_path / "out"), "--rgb-codec", "h264",
                 "--no-progress")
    else:
        r = _cli("import", "--format", case.fmt, "--src", str(corpus[name]), "--out", str(tmp_path / "out"))
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr + r.stdout
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    prog = "stereopatch export" if case.fmt == "export" else "stereopatch import"
    assert lines[0].startswith(f"{prog}: ") and case.expect in lines[0] and case.names in lines[0], lines[0]


# ----------------------------------------------------------------------------------------------
# what still works, and what a traversal would have read


def test_relative_image_path_inside_the_dataset_is_read(tmp_path):
    d = tmp_path / "ds"
    cells = [{"bytes": None, "path": f"images/../images/f{i}.png"} for i in range(N)]  # '..' that stays inside
    make_lerobot(d, side_cells=cells)
    (d / "images").mkdir()
    for i in range(N):
        (d / "images" / f"f{i}.png").write_bytes(_png(_rgb(i, 60)))
    (p,) = import_dataset("lerobot", d, tmp_path / "out")
    ep = open_episode(p)
    assert len(ep) == N and ep.complete
    for i in range(N):
        np.testing.assert_array_equal(ep.frame(i)["image.side"], _rgb(i, 60))


def test_traversal_never_imports_the_outside_file(corpus, tmp_path):
    """Before the fix an absolute or ../ image path imported the outside file byte for byte."""
    for name in ("lerobot_image_path_absolute", "lerobot_image_path_dotdot", "lerobot_image_path_symlink_out"):
        out = tmp_path / name
        with pytest.raises(DataError, match="absolute|outside the data root"):
            import_dataset("lerobot", corpus[name], out)
        for p in out.rglob("*") if out.exists() else ():  # whatever was written holds no outside pixels
            if p.is_dir() and (p / "manifest.json").exists():
                ep = open_episode(p)
                for i in range(len(ep)):
                    assert not np.array_equal(ep.frame(i).get("image.side"), OUTSIDE_IMAGE)


def test_valid_sources_of_the_corpus_still_import(tmp_path):
    (p,) = import_dataset("lerobot", make_lerobot(tmp_path / "lr"), tmp_path / "o1")
    ep = open_episode(p)
    assert len(ep) == N and ep.fps == FPS
    np.testing.assert_array_equal(ep.frame(1)["image.side"], _rgb(1, 60))
    err = [np.abs(ep.frame(2)["rgb"].astype(int) - _rgb(i)).mean() for i in range(N)]  # lossy video
    assert err[2] < 4.0 and err[2] == min(err), err
    (p,) = import_dataset("robomimic", make_robomimic(tmp_path / "rm" / "x.hdf5"), tmp_path / "o2")
    ep = open_episode(p)
    assert len(ep) == N and ep.fps == 20.0 and ep.outcome["success"] is True
    np.testing.assert_array_equal(ep.frame(2)["rgb"], _rgb(2))
    summary = export_lerobot([make_native(tmp_path / "nat")], tmp_path / "o3", rgb_codec="h264")
    assert summary["episodes"] == 1 and summary["frames"] == N


# ----------------------------------------------------------------------------------------------
# the size bound: refused from the metadata, quickly, without allocating the frame


def test_20000px_robomimic_frame_refused_before_any_allocation(tmp_path):
    src = make_robomimic(tmp_path / "big" / "x.hdf5", n=2, image_shape=(2, 20000, 20000, 3))
    assert src.stat().st_size < 1 << 20  # the 2.2 GiB dataset was declared, never written
    frame_bytes = 20000 * 20000 * 3
    assert frame_bytes > MAX_FRAME_BYTES
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        with pytest.raises(DataError, match="20000 x 20000 pixels exceeds the limit of 4096 pixels per side"):
            import_dataset("robomimic", src, tmp_path / "out")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert time.perf_counter() - t0 < 10.0
    assert peak < 32 * 2**20, peak  # far below one frame (1.1 GiB): nothing of its size was allocated
    assert not (tmp_path / "out" / "demo_0").exists()
