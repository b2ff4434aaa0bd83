"""Native episodes -> a LeRobot v3.0 dataset (the layout LeRobot's own writer produces).

Layout written (``codebase_version`` v3.0; file sizes as LeRobot's defaults)::

    meta/info.json                        fps, features, totals, path templates, chunk settings
    meta/stats.json                       per-feature stats over the dataset (lerobot_stats.py)
    meta/tasks.parquet                    task strings as the pandas index ``task``, ``task_index``
    meta/episodes/chunk-000/file-000.parquet
                                          one row per episode: episode_index, tasks, length,
                                          data/{chunk,file}_index, dataset_{from,to}_index,
                                          videos/<key>/{chunk_index, file_index, from_timestamp,
                                          to_timestamp}, meta/episodes/{chunk,file}_index,
                                          stats/<feature>/<stat>, and ours: outcome/success,
                                          outcome/failure_class, outcome/json, calibration/cameras,
                                          source/episode (the episode's path relative to the
                                          folder holding its --src: an id, never absolute)
    data/chunk-000/file-NNN.parquet       one row per frame (one row group per episode): state,
                                          action, other numeric keys, timestamp, frame_index,
                                          episode_index, index, task_index
    videos/<key>/chunk-000/file-NNN.mp4   one stream per camera, episodes one after the other

Features: native ``rgb``, ``rgb_right``, ``wrist`` -> ``observation.images.<key>`` (video,
``(H, W, 3)``), ``depth`` -> ``observation.images.depth`` (``native`` profile: video ``(H, W, 1)``
with ``info.is_depth_map = true``; ``lerobot-0.4``: video ``(H, W, 3)``, see below), ``state`` -> ``observation.state`` and ``action`` -> ``action``
(float32, names from the manifest), other numeric keys of at most two dimensions under their
own name (scalars as shape ``(1,)``). Keys holding larger arrays are left out (listed in the
summary).

Video, as LeRobot's encoder defaults: RGB ``libsvtav1`` (``av1``), ``yuv420p``, GOP 2, CRF 30,
preset 12 (or ``h264``/``hevc``). No stream holds B-frames (x264 ``bf=0``, x265 ``bframes=0``):
LeRobot's decoders seek to the key frame before a query and decode forward, and a B-frame stream
(x265 adds them even at GOP 2) then misses frames (FrameTimestampError).

Depth profiles (``depth_profile``):

- ``native``: 12-bit log-quantised codes (``quantize_depth``: depth_min 0.01 m, depth_max 10 m,
  shift 3.5 m by default) in ``gray12le`` HEVC with ``x265-params lossless=1:bframes=0``, the
  settings recorded under the feature's ``info`` (``video.depth_min``, ``video.depth_max``,
  ``video.shift``, ``video.use_log``, ``depth_unit`` "m"), as LeRobot's ``DepthEncoderConfig``
  writes them; that class, and reading such a feature, exist from LeRobot 0.6.0 on (0.4.x and
  0.5.x have no depth support). Stats in metres, shape ``(1, 1, 1)``.
- ``lerobot-0.4``: the same quantiser at 8 bits as a grey RGB video (R = G = B = the code,
  ``yuv444p10le`` HEVC, lossless with ``hevc-lossless``: PyAV decodes the codes exactly), shape ``(H, W, 3)``, ``is_depth_map`` false,
  stats of the decoded image in [0, 1] with shape ``(3, 1, 1)``: what LeRobot 0.4.x and 0.5.x
  validate and train on. The settings go under ``info["stereopatch.depth_image"]``, from which
  our importer reads depth back (lossy: about 22 mm per code at 0.7 m with the default range).
- ``none`` (or ``depth_codec="none"``): no depth feature.

``hevc-lossy`` drops ``lossless=1`` (CRF 30) from either depth video.

The dataset is written into a hidden ``.<name>.partial-<pid>`` folder beside ``out`` (its
``meta/info.json`` last) and renamed to ``out`` only when everything is written, so an
interrupted export never leaves a folder that looks like a complete dataset.

Every exported vector (state, action, other numeric keys) must be finite: a NaN or inf (which the
episode store never writes, so the files were changed after recording) is refused with an
ExportError naming the episode, the key, the frame and the index, and nothing is left at ``out``.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from stereopatch.core.validation import DataError
from ..episode import Episode, EpisodeSet, is_episode
from ..importers.lerobot import (DEFAULT_DEPTH_MAX, DEFAULT_DEPTH_MIN, DEFAULT_DEPTH_SHIFT, DEFAULT_DEPTH_USE_LOG,
                                 DEPTH_IMAGE_INFO, quantize_depth)
from . import lerobot_stats as S

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILE_MB = 100
VIDEO_FILE_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
READ_BLOCK = 32  # frames read from an episode at once (a multiple of the store's image chunks)
BOOKKEEPING = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64", "index": "int64",
               "task_index": "int64"}
CAMERAS = {"rgb": "observation.images.rgb", "rgb_right": "observation.images.rgb_right",
           "wrist": "observation.images.wrist", "depth": "observation.images.depth"}

# RGB encoders: name -> (PyAV encoder, options, extra options), LeRobot's defaults for av1. No
# stream may hold B-frames: x264 and x265 add them even at GOP 2 (x265 four), and a frame decoded
# after a later one in presentation order defeats the seek-then-decode random access of LeRobot's
# decoders (FrameTimestampError on odd frames). SVT-AV1 streams have none.
RGB_CODECS = {
    "av1": ("libsvtav1", {"g": 2, "crf": 30, "preset": 12}, {}),
    "h264": ("libx264", {"g": 2, "crf": 23, "preset": "medium"}, {"bf": 0}),
    "hevc": ("libx265", {"g": 2, "crf": 28, "preset": "medium"}, {"x265-params": "bframes=0"}),
}
# depth encoders: HEVC (x265) with lossless=1 (the 12-bit codes exactly) or CRF 30, never B-frames
DEPTH_CODECS = {
    "hevc-lossless": ("libx265", {"g": 2, "crf": 30}, {"x265-params": "lossless=1:bframes=0"}),
    "hevc-lossy": ("libx265", {"g": 2, "crf": 30}, {"x265-params": "bframes=0"}),
    "none": None,
}
# how depth is written:
#   native       one channel, 12-bit log-quantised codes in gray12le (is_depth_map): read losslessly
#                by our importer and by LeRobot >= 0.6.0, the first release with depth support
#   lerobot-0.4  an RGB video of 8-bit codes of the same quantiser (R = G = B, yuv444p10le), stats of
#                shape (3, 1, 1): what LeRobot 0.4.x / 0.5.x read and train on as an image; lossy
#   none         no depth feature
DEPTH_PROFILES = ("native", "lerobot-0.4", "none")
DEPTH_IMAGE_BITS = 8  # DEPTH_IMAGE_INFO: the feature info key of a lerobot-0.4 depth video
# its pixel format: 4:4:4 10-bit, into which RGB's 256 grey levels map one to one (8-bit yuv420p's
# limited range has 220 luma levels: half the codes came back one lower)
DEPTH_IMAGE_PIX_FMT = "yuv444p10le"
_X265_QUIET = "log-level=error"


class ExportError(DataError):
    """The episodes cannot be exported as asked; the message says why (a DataError: file, field,
    problem)."""


def _check_finite(ep: Episode, key: str, values: np.ndarray, t0: int) -> None:
    """Refuse non-finite values in frames ``t0 ...`` of ``key``: LeRobot's parquet columns and
    stats.json hold finite numbers only."""
    v = np.asarray(values)
    if v.dtype.kind != "f":
        return
    bad = ~np.isfinite(v)
    if bad.any():
        at = np.argwhere(bad)[0]
        idx = "".join(f"[{int(i)}]" for i in at[1:])
        raise ExportError(f"frame {t0 + int(at[0])} holds {v[tuple(at)]}; only finite values can be exported "
                          f"(the episode store never writes others, so its files were changed)",
                          file=ep.path, field=f"{key}{idx}")


def check_encoder(encoder: str, pix_fmt: str) -> None:
    """Raise ExportError unless PyAV's FFmpeg has ``encoder`` and it accepts ``pix_fmt``."""
    import av

    try:
        codec = av.codec.Codec(encoder, "w")
    except Exception:
        raise ExportError(f"this PyAV build ({av.__version__}) has no {encoder} encoder") from None
    fmts = [f.name for f in (codec.video_formats or [])]
    if fmts and pix_fmt not in fmts:
        raise ExportError(f"{encoder} in this PyAV build cannot encode {pix_fmt} (it takes {fmts})")


# ----------------------------------------------------------------------------------------------
# the plan: which keys become which features


@dataclass
class _Plan:
    fps: int
    cameras: dict[str, tuple[int, int]]  # native key -> (H, W)
    vectors: dict[str, tuple[str, tuple[int, ...]]]  # native key -> (dtype, shape)
    skipped: dict[str, str] = field(default_factory=dict)
    state_names: list[str] = field(default_factory=list)
    action_names: list[str] = field(default_factory=list)
    depth_profile: str = "native"


def _feature_name(key: str) -> str:
    return CAMERAS.get(key) or {"state": "observation.state", "action": "action"}.get(key, key)


def _lerobot_dtype(dt: np.dtype) -> str:
    dt = np.dtype(dt)
    if dt.kind == "b":
        return "bool"
    if dt.kind == "f":
        return "float64" if dt.itemsize == 8 else "float32"
    if dt.kind in "iu":
        return "int64" if dt.itemsize == 8 or dt.kind == "u" else "int32"
    raise ExportError(f"dtype {dt} has no LeRobot feature type")


def _plan(episodes: list[Episode], fps: float | None, depth_profile: str, no_depth: str | None) -> _Plan:
    rates = sorted({float(ep.fps) for ep in episodes})
    if fps is None:
        if len(rates) > 1:
            raise ExportError(f"the episodes record different frame rates {rates}: give --fps")
        fps = rates[0]
    if not (fps > 0 and abs(fps - round(fps)) < 1e-6):
        raise ExportError(f"LeRobot datasets have an integer fps; got {fps} (give --fps)")
    specs = [ep.manifest["arrays"] for ep in episodes]
    common = set(specs[0]).intersection(*specs[1:])
    plan = _Plan(fps=int(round(fps)), cameras={}, vectors={}, depth_profile=depth_profile)
    for k in sorted(set().union(*specs)):
        if k not in common:
            plan.skipped[k] = "not in every episode"
            continue
        shapes = {tuple(s[k]["shape"]) for s in specs}
        dtypes = {s[k]["dtype"] for s in specs}
        if len(shapes) > 1 or len(dtypes) > 1:
            plan.skipped[k] = f"shapes/dtypes differ between episodes ({sorted(shapes)}, {sorted(dtypes)})"
            continue
        shape, dt = shapes.pop(), np.dtype(dtypes.pop())
        if k in ("rgb", "rgb_right", "wrist"):
            plan.cameras[k] = shape[:2]
        elif k == "depth":
            if no_depth is None:
                plan.cameras[k] = shape[:2]
            else:
                plan.skipped[k] = no_depth
        elif k == "timestamp":
            continue  # LeRobot's timestamp column is frame_index / fps
        elif k in BOOKKEEPING or k == "task":
            plan.skipped[k] = "name reserved by LeRobot"
        elif len(shape) <= 2 and dt.kind in "biuf":
            plan.vectors[k] = (_lerobot_dtype(dt), shape if shape else (1,))
        else:
            plan.skipped[k] = f"{len(shape)}-D arrays are not exported"
    for k in ("state", "action"):
        if k not in plan.vectors:
            raise ExportError(f"every episode needs {k!r} to export as LeRobot (missing or inconsistent)")
    names = {k: [list(ep.manifest.get(f"{k}_names") or []) for ep in episodes] for k in ("state", "action")}
    for k in ("state", "action"):
        dim = plan.vectors[k][1][0]
        first = names[k][0]
        ok = len(first) == dim and all(n == first for n in names[k])
        setattr(plan, f"{k}_names", first if ok else [f"{k}_{i}" for i in range(dim)])
    return plan


def _features(plan: _Plan) -> dict[str, dict[str, Any]]:
    feats: dict[str, dict[str, Any]] = {}
    for k, (h, w) in plan.cameras.items():
        channels = 1 if k == "depth" and plan.depth_profile == "native" else 3
        feats[_feature_name(k)] = {"dtype": "video", "shape": [h, w, channels],
                                   "names": ["height", "width", "channels"], "info": None}
    for k, (dt, shape) in plan.vectors.items():
        names: Any = None
        if k in ("state", "action"):
            names = plan.state_names if k == "state" else plan.action_names
        feats[_feature_name(k)] = {"dtype": dt, "shape": list(shape), "names": names}
    for k, dt in BOOKKEEPING.items():
        feats[k] = {"dtype": dt, "shape": [1], "names": None}
    return feats


# ----------------------------------------------------------------------------------------------
# video streams: one open file per camera, episodes appended one after the other


class _VideoStream:
    def __init__(self, root: Path, feature: str, fps: int, hw: tuple[int, int], encoder: str,
                 options: dict[str, Any], pix_fmt: str):
        self.root, self.feature, self.fps, self.hw = root, feature, fps, hw
        self.encoder, self.options, self.pix_fmt = encoder, options, pix_fmt
        self.file_index, self.frames, self.bytes = -1, 0, 0
        self.container = self.stream = None

    def _open(self) -> None:
        import av

        self.close()
        self.file_index += 1
        self.frames, self.bytes = 0, 0
        path = self.root / VIDEO_PATH.format(video_key=self.feature, chunk_index=0, file_index=self.file_index)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.container = av.open(str(path), "w")
        opts = {k: str(v) for k, v in self.options.items()}
        if self.encoder == "libsvtav1":
            os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its banner and notes otherwise
        if self.encoder == "libx265":
            opts["x265-params"] = ":".join(p for p in (opts.get("x265-params", ""), _X265_QUIET) if p)
        self.stream = self.container.add_stream(self.encoder, rate=self.fps, options=opts)
        self.stream.height, self.stream.width = self.hw
        self.stream.pix_fmt = self.pix_fmt

    def start_episode(self) -> tuple[int, float]:
        """(file_index, from_timestamp) of the episode about to be written."""
        if self.container is None or self.bytes >= VIDEO_FILE_MB * 1e6:
            self._open()
        return self.file_index, self.frames / self.fps

    def write(self, frame: Any) -> None:
        frame.pts = self.frames
        for pkt in self.stream.encode(frame):
            self.bytes += pkt.size
            self.container.mux(pkt)
        self.frames += 1

    def close(self) -> None:
        if self.container is not None:
            for pkt in self.stream.encode():
                self.container.mux(pkt)
            self.container.close()
            self.container = self.stream = None


def _video_info(path: Path, encoder_fields: dict[str, Any]) -> dict[str, Any]:
    """The feature ``info`` LeRobot's get_video_info records: stream-derived, then encoder fields."""
    import av

    with av.open(str(path)) as c:
        st = c.streams.video[0]
        info = {"video.height": st.height, "video.width": st.width, "video.codec": st.codec.canonical_name,
                "video.pix_fmt": st.pix_fmt, "video.fps": int(st.base_rate),
                "video.channels": len(av.VideoFormat(st.pix_fmt).components), "has_audio": False}
    for k, v in encoder_fields.items():
        info.setdefault(f"video.{k}", v)
    return info


def depth_image(depth: np.ndarray, q: dict[str, Any]) -> np.ndarray:
    """Depth (H, W) in metres -> the lerobot-0.4 profile's frame: (H, W, 3) uint8, R = G = B = the
    depth's code of the log quantiser ``q`` at DEPTH_IMAGE_BITS bits (invalid depth: code 0)."""
    codes = quantize_depth(depth, **q, qmax=(1 << DEPTH_IMAGE_BITS) - 1).astype(np.uint8)
    return np.ascontiguousarray(np.repeat(codes[..., None], 3, axis=-1))


# ----------------------------------------------------------------------------------------------
# parquet helpers


def _arrow_column(values: np.ndarray, dtype: str):
    import pyarrow as pa

    typ = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "int32": pa.int32(),
           "bool": pa.bool_()}[dtype]
    arr = np.ascontiguousarray(values.astype(np.dtype(dtype)))
    if arr.ndim == 1:
        return pa.array(arr, typ)
    col = pa.array(arr.reshape(-1), typ)
    for size in reversed(arr.shape[1:]):  # HF datasets' Sequence(length=...): fixed-size lists
        col = pa.FixedSizeListArray.from_arrays(col, size)
    return col


def _write_tasks(root: Path, tasks: list[str]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    # as pandas writes DataFrame({"task_index": ...}, index=Index(tasks, name="task")).to_parquet()
    t = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
    pandas_meta = {"index_columns": ["task"], "column_indexes": [{"name": None, "field_name": None,
                                                                  "pandas_type": "unicode", "numpy_type": "object",
                                                                  "metadata": {"encoding": "UTF-8"}}],
                   "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                                "numpy_type": "int64", "metadata": None},
                               {"name": "task", "field_name": "task", "pandas_type": "unicode",
                                "numpy_type": "object", "metadata": None}],
                   "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.3"}
    t = t.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
    pq.write_table(t, root / "meta" / "tasks.parquet")


# ----------------------------------------------------------------------------------------------
# the export


def source_id(source: str | os.PathLike, episode: str | os.PathLike) -> str:
    """The episode's ``source/episode`` id: its path relative to the folder that holds ``source``
    (``demos/ep_0003`` for ``--src demos``; an episode given itself: its folder name), POSIX
    separators, never absolute, so a dataset names no folder of the machine that wrote it."""
    src, ep = Path(source).resolve(), Path(episode).resolve()
    try:
        rel = ep.relative_to(src)
    except ValueError:  # not under it (a symlinked episode set): the episode's own name
        return ep.name
    return "/".join(p for p in (src.name, *rel.parts) if p)


def _collect(sources: Sequence[str | os.PathLike],
             include_incomplete: bool) -> tuple[list[Episode], list[str], list[str]]:
    eps, ids, skipped = [], [], []
    for s in sources:
        p = Path(s)
        if not p.exists():
            raise ExportError(f"{p} does not exist")
        paths = [p] if is_episode(p) else EpisodeSet(p).paths
        if not paths:
            raise ExportError(f"{p} holds no episodes")
        for q in paths:
            ep = Episode(q)
            if len(ep) == 0 or (not ep.complete and not include_incomplete):
                skipped.append(f"{q} ({'empty' if len(ep) == 0 else 'incomplete'})")
                continue
            eps.append(ep)
            ids.append(source_id(p, q))
    if not eps:
        raise ExportError("no complete episodes to export" + (f" (skipped: {', '.join(skipped)})" if skipped else ""))
    return eps, ids, skipped


def export_lerobot(sources: Sequence[str | os.PathLike], out: str | os.PathLike, *, fps: float | None = None,
                   depth_codec: str = "hevc-lossless", rgb_codec: str = "av1", overwrite: bool = False,
                   include_incomplete: bool = False, robot_type: str | None = None,
                   depth_min: float = DEFAULT_DEPTH_MIN, depth_max: float = DEFAULT_DEPTH_MAX,
                   depth_shift: float = DEFAULT_DEPTH_SHIFT, depth_profile: str = "native",
                   progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Write the native episodes under ``sources`` as one LeRobot v3.0 dataset at ``out``.

    ``depth_profile`` (DEPTH_PROFILES): ``native`` (12-bit one-channel depth, lossless with
    ``hevc-lossless``), ``lerobot-0.4`` (8-bit codes as an RGB video, which LeRobot 0.4.x and 0.5.x
    read as an image; lossy) or ``none``.

    Returns a summary: episodes, frames, features, skipped keys/episodes, seconds, out.
    ``progress(frames_done, frames_total)`` is called after every frame."""
    import time

    t0 = time.perf_counter()
    out = Path(out)
    if out.exists() and not overwrite:
        raise ExportError(f"{out} exists: pass --overwrite to replace it")
    if rgb_codec not in RGB_CODECS:
        raise ExportError(f"unknown rgb codec {rgb_codec!r} (known: {', '.join(RGB_CODECS)})")
    if depth_codec not in DEPTH_CODECS:
        raise ExportError(f"unknown depth codec {depth_codec!r} (known: {', '.join(DEPTH_CODECS)})")
    if depth_profile not in DEPTH_PROFILES:
        raise ExportError(f"unknown depth profile {depth_profile!r} (known: {', '.join(DEPTH_PROFILES)})")
    eps, ids, skipped_eps = _collect(sources, include_incomplete)
    no_depth = ("--depth-profile none" if depth_profile == "none" else
                "--depth-codec none" if depth_codec == "none" else None)
    plan = _plan(eps, fps, depth_profile, no_depth)
    if any(k != "depth" for k in plan.cameras):
        check_encoder(RGB_CODECS[rgb_codec][0], "yuv420p")
    if "depth" in plan.cameras:
        check_encoder(DEPTH_CODECS[depth_codec][0], "gray12le" if depth_profile == "native" else DEPTH_IMAGE_PIX_FMT)
    qparams = {"depth_min": float(depth_min), "depth_max": float(depth_max), "shift": float(depth_shift),
               "use_log": DEFAULT_DEPTH_USE_LOG}
    if not (qparams["depth_max"] > qparams["depth_min"] and qparams["depth_min"] + qparams["shift"] > 0):
        raise ExportError(f"invalid depth quantiser settings {qparams}")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        summary = _write(tmp, eps, ids, plan, rgb_codec, depth_codec, qparams, robot_type, progress)
        if out.exists():  # --overwrite: swap only once the new dataset is whole
            old = out.parent / f".{out.name}.old-{os.getpid()}"
            out.rename(old)
            tmp.rename(out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    summary.update(out=str(out), skipped_episodes=skipped_eps, seconds=time.perf_counter() - t0)
    return summary


def _write(root: Path, eps: list[Episode], ids: list[str], plan: _Plan, rgb_codec: str, depth_codec: str,
           q: dict[str, Any], robot_type: str | None, progress: Callable[[int, int], None] | None) -> dict[str, Any]:
    """The dataset written under ``root``: per episode its frames into the videos and a data table,
    its row of meta/episodes (with its statistics); then the video features, tasks, stats and
    info.json (last: it marks the dataset whole)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    features = _features(plan)
    tasks: list[str] = []
    for ep in eps:
        if ep.task not in tasks:
            tasks.append(ep.task)
    streams, enc_fields = _open_streams(root, plan, rgb_codec, depth_codec, q)
    count = {"done": 0, "total": sum(len(ep) for ep in eps)}
    index = 0
    rows: list[dict[str, Any]] = []
    ep_stats: list[dict[str, dict[str, np.ndarray]]] = []
    data_file, data_bytes, writer = 0, 0, None
    try:
        for e, ep in enumerate(eps):
            n = len(ep)
            if writer is not None and data_bytes >= DATA_FILE_MB * 1e6:
                writer.close()
                writer, data_file, data_bytes = None, data_file + 1, 0
            row: dict[str, Any] = {"episode_index": e, "tasks": [ep.task], "length": n,
                                   "data/chunk_index": 0, "data/file_index": data_file,
                                   "dataset_from_index": index, "dataset_to_index": index + n}
            starts = {k: s.start_episode() for k, s in streams.items()}
            for k, (fi, t_from) in starts.items():
                f = _feature_name(k)
                row |= {f"videos/{f}/chunk_index": 0, f"videos/{f}/file_index": fi,
                        f"videos/{f}/from_timestamp": t_from, f"videos/{f}/to_timestamp": t_from + n / plan.fps}
            cols, cam_samples = _encode_episode(ep, plan, streams, q, progress, count)
            # shape (1,) features are plain columns (HF datasets' Value), as LeRobot writes them
            arrays = {k: np.stack(v).reshape((n,) if plan.vectors[k][1] == (1,) else (n,) + plan.vectors[k][1])
                      for k, v in cols.items()}
            book = {"timestamp": np.arange(n, dtype=np.float32) / np.float32(plan.fps),
                    "frame_index": np.arange(n, dtype=np.int64), "episode_index": np.full(n, e, np.int64),
                    "index": np.arange(index, index + n, dtype=np.int64),
                    "task_index": np.full(n, tasks.index(ep.task), np.int64)}
            table = pa.table({**{_feature_name(k): _arrow_column(v, plan.vectors[k][0]) for k, v in arrays.items()},
                              **{k: _arrow_column(v, BOOKKEEPING[k]) for k, v in book.items()}})
            if writer is None:
                p = root / DATA_PATH.format(chunk_index=0, file_index=data_file)
                p.parent.mkdir(parents=True, exist_ok=True)
                writer = pq.ParquetWriter(p, table.schema, compression="snappy")
            writer.write_table(table)
            data_bytes += table.nbytes
            st = _episode_stats(plan, arrays, book, cam_samples)
            ep_stats.append(st)
            rows.append(_episode_row(row, ep, st, ids[e]))
            index += n
    finally:
        if writer is not None:
            writer.close()
        for s in streams.values():
            s.close()
    _video_features(root, plan, features, enc_fields, q)
    pq.write_table(pa.Table.from_pylist(rows), root / EPISODES_PATH.format(chunk_index=0, file_index=0))
    _write_tasks(root, tasks)
    stats = {f: S.aggregate([s[f] for s in ep_stats]) for f in ep_stats[0]}
    (root / "meta" / "stats.json").write_text(json.dumps(S.to_json(stats), indent=4, allow_nan=False))
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": robot_type, "total_episodes": len(eps),
            "total_frames": index, "total_tasks": len(tasks), "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": DATA_FILE_MB, "video_files_size_in_mb": VIDEO_FILE_MB, "fps": plan.fps,
            "splits": {"train": f"0:{len(eps)}"}, "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if plan.cameras else None, "features": features}
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4, allow_nan=False))  # last: marks it whole
    return {"episodes": len(eps), "frames": index, "fps": plan.fps, "features": list(features),
            "skipped_keys": plan.skipped, "tasks": tasks,
            "depth_profile": plan.depth_profile if "depth" in plan.cameras else None}


def _open_streams(root: Path, plan: _Plan, rgb_codec: str, depth_codec: str,
                  q: dict[str, Any]) -> tuple[dict[str, "_VideoStream"], dict[str, dict[str, Any]]]:
    """One video stream per camera key, and the encoder fields its feature's info records."""
    streams: dict[str, _VideoStream] = {}
    enc_fields: dict[str, dict[str, Any]] = {}
    native_depth = plan.depth_profile == "native"
    for k, hw in plan.cameras.items():
        if k == "depth":
            enc, opts, extra = DEPTH_CODECS[depth_codec]
            pix = "gray12le" if native_depth else DEPTH_IMAGE_PIX_FMT
            streams[k] = _VideoStream(root, _feature_name(k), plan.fps, hw, enc, {**opts, **extra}, pix)
            enc_fields[k] = {"pix_fmt": pix, **opts, "preset": None, "fast_decode": 0, "video_backend": "pyav",
                             "extra_options": extra}
            if native_depth:  # LeRobot's DepthEncoderConfig fields (>= 0.6.0)
                enc_fields[k] |= {"depth_min": q["depth_min"], "depth_max": q["depth_max"], "shift": q["shift"],
                                  "use_log": q["use_log"]}
        else:
            enc, opts, extra = RGB_CODECS[rgb_codec]
            streams[k] = _VideoStream(root, _feature_name(k), plan.fps, hw, enc, {**opts, **extra}, "yuv420p")
            enc_fields[k] = {"pix_fmt": "yuv420p", "g": opts["g"], "crf": opts["crf"], "preset": opts.get("preset"),
                             "fast_decode": 0, "video_backend": "pyav", "extra_options": extra}
    return streams, enc_fields


def _encode_episode(ep: Episode, plan: _Plan, streams: dict[str, "_VideoStream"], q: dict[str, Any],
                    progress: Callable[[int, int], None] | None,
                    count: dict[str, int]) -> tuple[dict[str, list[np.ndarray]], dict[str, list[np.ndarray]]]:
    """Every frame of ``ep`` into the video streams; returns the vector columns and the camera
    frames sampled for the statistics. ``count["done"]`` advances per frame (``progress``)."""
    import av

    native_depth = plan.depth_profile == "native"
    n = len(ep)
    sample = set(S.sample_frame_indices(n).tolist())
    cam_samples: dict[str, list[np.ndarray]] = {k: [] for k in plan.cameras}
    cols: dict[str, list[np.ndarray]] = {k: [] for k in plan.vectors}
    keys = list(plan.cameras) + list(plan.vectors)
    block: dict[str, np.ndarray] = {}
    for t in range(n):
        if t % READ_BLOCK == 0:  # whole stored chunks at a time, not one frame per read
            block = {k: ep.array(k, t, min(n, t + READ_BLOCK)) for k in keys}
            for k in plan.vectors:
                _check_finite(ep, k, block[k], t)
        fr = {k: v[t % READ_BLOCK] for k, v in block.items()}
        for k, s in streams.items():
            img = fr[k]
            if k == "depth" and native_depth:
                frame = av.VideoFrame.from_ndarray(quantize_depth(img, **q), format="gray12le")
            elif k == "depth":  # lerobot-0.4: the 8-bit codes as a grey RGB image
                img = depth_image(img, q)
                frame = av.VideoFrame.from_ndarray(img, format="rgb24")
            else:
                frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            s.write(frame)
            if t in sample:
                cam_samples[k].append(np.where(np.isfinite(img), img, 0) if k == "depth" else img)
        for k in plan.vectors:
            cols[k].append(np.asarray(fr[k]))
        count["done"] += 1
        if progress is not None:
            progress(count["done"], count["total"])
    return cols, cam_samples


def _episode_stats(plan: _Plan, arrays: dict[str, np.ndarray], book: dict[str, np.ndarray],
                   cam_samples: dict[str, list[np.ndarray]]) -> dict[str, dict[str, np.ndarray]]:
    """One episode's statistics per feature."""
    native_depth = plan.depth_profile == "native"
    st = {_feature_name(k): S.vector_stats(v) for k, v in arrays.items()}
    st |= {k: S.vector_stats(v) for k, v in book.items()}
    # native depth in metres (its unit); everything decoded as RGB in [0, 1], as LeRobot reads it
    st |= {_feature_name(k): S.image_stats(np.stack(v), 1.0 if k == "depth" and native_depth else 255.0)
           for k, v in cam_samples.items()}
    return st


def _episode_row(row: dict[str, Any], ep: Episode, st: dict[str, dict[str, np.ndarray]],
                 source: str) -> dict[str, Any]:
    """The episode's row of meta/episodes: ``row`` with its statistics, outcome, calibration and source."""
    for f, fst in st.items():
        row |= {f"stats/{f}/{s}": np.asarray(v).tolist() for s, v in fst.items()}
    outcome = ep.outcome
    row |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
            "outcome/success": outcome.get("success"), "outcome/failure_class": outcome.get("failure_class"),
            "outcome/json": json.dumps(outcome, allow_nan=False),
            "calibration/cameras": json.dumps({k: (c.to_dict() if c is not None else None)
                                               for k, c in ep.cameras.items()}),
            "source/episode": source}
    return row


def _video_features(root: Path, plan: _Plan, features: dict[str, Any], enc_fields: dict[str, dict[str, Any]],
                    q: dict[str, Any]) -> None:
    """Each camera feature's ``info``: the written video's stream info and how its depth reads back."""
    native_depth = plan.depth_profile == "native"
    for k in plan.cameras:
        f = _feature_name(k)
        info = _video_info(root / VIDEO_PATH.format(video_key=f, chunk_index=0, file_index=0), enc_fields[k])
        info["is_depth_map"] = k == "depth" and native_depth
        if k == "depth" and native_depth:
            info["depth_unit"] = "m"
        elif k == "depth":  # an image for LeRobot; how to read metres back from it, for our importer
            info[DEPTH_IMAGE_INFO] = {"profile": "lerobot-0.4", "bits": DEPTH_IMAGE_BITS, "channels": "R = G = B",
                                      "depth_min": q["depth_min"], "depth_max": q["depth_max"],
                                      "shift": q["shift"], "use_log": q["use_log"], "depth_unit": "m"}
        features[f]["info"] = info


__all__ = ["CODEBASE_VERSION", "DEPTH_CODECS", "DEPTH_IMAGE_BITS", "DEPTH_IMAGE_INFO", "DEPTH_IMAGE_PIX_FMT", "DEPTH_PROFILES",
           "RGB_CODECS",
           "ExportError", "check_encoder", "depth_image", "export_lerobot", "source_id"]
