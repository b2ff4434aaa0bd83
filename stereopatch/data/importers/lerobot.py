"""LeRobot v3 datasets from a local folder -> native episodes.

Layout read (LeRobot ``codebase_version`` v3.x)::

    meta/info.json                         fps, features, data_path / video_path templates
    meta/tasks.parquet                     task strings (the pandas index) and task_index
    meta/episodes/chunk-*/file-*.parquet   one row per episode: length, tasks, data/chunk_index,
                                           data/file_index, videos/<key>/{chunk_index, file_index,
                                           from_timestamp, to_timestamp}
    data/chunk-*/file-*.parquet            one row per frame: non-video features, timestamp,
                                           frame_index, episode_index, index, task_index
    videos/<key>/chunk-*/file-*.mp4        several episodes per file, one after the other

Datasets written by our exporter (stereopatch.data.exporters.lerobot) also carry, per episode
row, ``outcome/json`` (the native outcome) and ``calibration/cameras`` (the native cameras),
which come back as the episode's outcome and calibration; ``observation.images.rgb_right``
becomes the right stereo image.

Depth features (``info.is_depth_map`` or the legacy ``info["video.is_depth_map"]``) hold 12-bit
codes (decoded with PyAV as ``gray12le``) of LeRobot's quantiser; ``dequantize_depth`` inverts
it exactly as LeRobot does (parameters ``video.depth_min``, ``video.depth_max``, ``video.shift``,
``video.use_log`` from the feature's info, LeRobot's defaults 0.01 m, 10 m, 3.5 m, log otherwise).
A depth video of our exporter's ``lerobot-0.4`` profile (an RGB video for LeRobot, not a depth map;
feature info ``stereopatch.depth_image``: bits, quantiser settings) is read back as depth too, from
its 8-bit codes (R = G = B): lossy, so the episode's manifest says so under ``source.depth_note``.

Hostile datasets are refused with an ImportFormatError naming the file, the field and the problem:
``info.json`` must be an object whose ``fps`` is a positive number and whose ``features`` is an
object of feature objects; every image/video feature's ``shape`` (and each video stream's header)
is bounded by ``MAX_IMAGE_SIDE`` / ``MAX_FRAME_BYTES`` (``importers.common``) before a frame is
decoded; an image cell ``{bytes: null, path: P}`` is read only when P is relative and resolves
inside the dataset folder (symlinks followed); unreadable parquet files and mp4 files are errors,
not crashes.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from stereopatch.core.types import CameraModel
from stereopatch.core.validation import DataError, check_number
from ..episode_format import EpisodeMeta, PathEscapeError, resolve_in_root
from .common import EpisodeSource, ImportFormatError, check_frame_shape, check_length, decode_image_bytes, safe_key

# LeRobot's depth quantiser (lerobot.configs.video / lerobot.datasets.depth_utils)
DEPTH_QUANT_BITS = 12
DEPTH_QMAX = (1 << DEPTH_QUANT_BITS) - 1  # 4095
DEFAULT_DEPTH_MIN = 0.01
DEFAULT_DEPTH_MAX = 10.0
DEFAULT_DEPTH_SHIFT = 3.5
DEFAULT_DEPTH_USE_LOG = True

BOOKKEEPING = ("timestamp", "frame_index", "episode_index", "index", "task_index")
# our exporter's lerobot-0.4 depth profile: a feature info record {bits, depth_min, depth_max, shift,
# use_log, ...} on an RGB video whose R = G = B channels hold ``bits``-bit codes of the quantiser
DEPTH_IMAGE_INFO = "stereopatch.depth_image"


def _as_bool(v: Any) -> bool:
    if isinstance(v, str):
        return v.strip().lower() in ("1", "true", "yes", "on")
    return bool(v)


def _obj(v: Any) -> dict[str, Any]:
    return v if isinstance(v, dict) else {}


def depth_image_bits(feature: dict[str, Any]) -> int | None:
    """The code width of a lerobot-0.4 profile depth video (our exporter's), None for other features."""
    rec = _obj(feature.get("info")).get(DEPTH_IMAGE_INFO)
    if rec is None:
        return None
    bits = _obj(rec).get("bits")
    if not isinstance(bits, int) or isinstance(bits, bool) or not 1 <= bits <= 8:
        raise ImportFormatError(f"expected an object with integer bits 1..8, got {rec!r}",
                                field=f"info.{DEPTH_IMAGE_INFO}")
    return bits


def depth_params(feature: dict[str, Any]) -> dict[str, Any]:
    """Quantiser parameters (metres) of a depth feature, with LeRobot's defaults (a lerobot-0.4
    profile depth video: those of its DEPTH_IMAGE_INFO record, and ``qmax`` its largest code)."""
    info = _obj(feature.get("info"))
    bits = depth_image_bits(feature)
    if bits is not None:
        info = {f"video.{k}": v for k, v in _obj(info.get(DEPTH_IMAGE_INFO)).items()}
    p: dict[str, Any] = {}
    for k, name, default in (("depth_min", "video.depth_min", DEFAULT_DEPTH_MIN),
                             ("depth_max", "video.depth_max", DEFAULT_DEPTH_MAX),
                             ("shift", "video.shift", DEFAULT_DEPTH_SHIFT)):
        try:
            p[k] = check_number(info.get(name, default), f"info.{name}")
        except DataError as e:
            raise ImportFormatError(e.problem, field=e.field) from None
    p["use_log"] = _as_bool(info.get("video.use_log", DEFAULT_DEPTH_USE_LOG))
    if not (math.isfinite(p["depth_min"]) and math.isfinite(p["depth_max"]) and p["depth_max"] > p["depth_min"]):
        raise ImportFormatError(f"depth quantisation range [{p['depth_min']}, {p['depth_max']}] is invalid")
    if p["use_log"] and p["depth_min"] + p["shift"] <= 0:
        raise ImportFormatError(f"depth_min + shift must be positive for log quantisation, got {p}")
    if bits is not None:
        p["qmax"] = (1 << bits) - 1
    return p


def quantize_depth(depth: np.ndarray, depth_min: float = DEFAULT_DEPTH_MIN, depth_max: float = DEFAULT_DEPTH_MAX,
                   shift: float = DEFAULT_DEPTH_SHIFT, use_log: bool = DEFAULT_DEPTH_USE_LOG,
                   qmax: int = DEPTH_QMAX) -> np.ndarray:
    """Depth in metres -> 12-bit codes ``uint16`` (0..4095; 0..qmax with ``qmax``), LeRobot's forward quantiser:

    log:    q = rint((log(d + s) - log(d_min + s)) / (log(d_max + s) - log(d_min + s)) * 4095)
    linear: q = rint((d - d_min) / (d_max - d_min) * 4095)

    clipped to [0, 4095]; invalid depth (0, negative, NaN) lands on code 0 (= d_min), as in LeRobot."""
    d = np.asarray(depth, dtype=np.float32)
    if use_log:
        lo = math.log(float(np.float32(depth_min) + np.float32(shift)))
        hi = math.log(float(np.float32(depth_max) + np.float32(shift)))
        with np.errstate(divide="ignore", invalid="ignore"):
            norm = (np.log(d + np.float32(shift)) - lo) / (hi - lo)
    else:
        norm = (d - np.float32(depth_min)) / np.float32(depth_max - depth_min)
    norm = np.nan_to_num(norm, nan=0.0, posinf=1.0, neginf=0.0)
    return np.rint(norm * qmax).clip(0, qmax).astype(np.uint16)


def depth_step(depth: float, depth_min: float = DEFAULT_DEPTH_MIN, depth_max: float = DEFAULT_DEPTH_MAX,
               shift: float = DEFAULT_DEPTH_SHIFT, use_log: bool = DEFAULT_DEPTH_USE_LOG,
               qmax: int = DEPTH_QMAX) -> float:
    """One quantiser step (metres) at ``depth``: the largest round-trip error is half of it."""
    if use_log:
        return (depth + shift) * (math.log(depth_max + shift) - math.log(depth_min + shift)) / qmax
    return (depth_max - depth_min) / qmax


def dequantize_depth(codes: np.ndarray, depth_min: float = DEFAULT_DEPTH_MIN,
                     depth_max: float = DEFAULT_DEPTH_MAX, shift: float = DEFAULT_DEPTH_SHIFT,
                     use_log: bool = DEFAULT_DEPTH_USE_LOG, qmax: int = DEPTH_QMAX) -> np.ndarray:
    """12-bit codes (0..4095; 0..qmax with ``qmax``) -> depth in metres, float32, the inverse LeRobot applies:

    log:    d = exp(q * (log(d_max + s) - log(d_min + s)) / 4095 + log(d_min + s)) - s
    linear: d = q * (d_max - d_min) / 4095 + d_min

    then clipped to [d_min, d_max] (so code 0 reads as d_min, not as invalid)."""
    q = np.asarray(codes)
    if use_log:
        log_min = math.log(depth_min + shift)
        log_max = math.log(depth_max + shift)
        scale, offset = (log_max - log_min) / qmax, log_min
    else:
        scale, offset = (depth_max - depth_min) / qmax, depth_min
    buf = np.empty(q.shape, np.float32)
    np.multiply(q, scale, out=buf, casting="unsafe")
    np.add(buf, offset, out=buf)
    if use_log:
        np.exp(buf, out=buf)
        np.subtract(buf, shift, out=buf)
    np.clip(buf, depth_min, depth_max, out=buf)
    return buf


def depth_image_note(params: dict[str, Any]) -> str:
    """What an episode imported from a lerobot-0.4 profile depth video is told about its depth."""
    step = depth_step(0.7, **{k: params[k] for k in ("depth_min", "depth_max", "shift", "use_log", "qmax")})
    return (f"depth read from the lerobot-0.4 export profile: {params['qmax'] + 1} codes in an RGB video, so "
            f"about {step * 1e3:.0f} mm per code at 0.7 m and lossy; export with --depth-profile native for the "
            "exact 12-bit codes")


def is_depth_feature(ft: dict[str, Any]) -> bool:
    info = _obj(ft.get("info"))
    vinfo = _obj(ft.get("video_info"))
    return bool(_as_bool(info.get("is_depth_map", False)) or _as_bool(info.get("video.is_depth_map", False))
                or _as_bool(vinfo.get("video.is_depth_map", False)) or info.get(DEPTH_IMAGE_INFO) is not None)


def _names(ft: dict[str, Any] | None) -> list[str]:
    names = (ft or {}).get("names")
    if isinstance(names, dict):
        out: list[str] = []
        for v in names.values():
            out += [str(x) for x in v] if isinstance(v, list) else []
        return out
    if isinstance(names, list) and all(isinstance(x, str) for x in names):
        return list(names)
    return []


# ----------------------------------------------------------------------------------------------
# parquet helpers (pyarrow only; pandas is not a dependency)


def _parquet(p: Path, fn, *args, **kw):
    """``fn(p, ...)`` (a pyarrow.parquet reader) with a damaged or unreadable file as ImportFormatError."""
    import pyarrow as pa

    try:
        return fn(p, *args, **kw)
    except FileNotFoundError:
        raise ImportFormatError("the parquet file does not exist", file=p, kind="missing") from None
    except (pa.ArrowException, OSError, ValueError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        first = first.replace(f" '{p}'", "").replace(f" {p}", "")
        raise ImportFormatError(f"not a readable parquet file ({first})", file=p) from None


def _read_rows(paths: Sequence[Path], skip_prefix: str | None = None) -> list[dict[str, Any]]:
    import pyarrow.parquet as pq

    rows: list[dict[str, Any]] = []
    for p in paths:
        schema = _parquet(p, pq.read_schema)
        cols = [n for n in schema.names if not (skip_prefix and n.startswith(skip_prefix))]
        rows += _parquet(p, pq.read_table, columns=cols).to_pylist()
    return rows


def _read_tasks(root: Path) -> dict[int, str]:
    import pyarrow.parquet as pq

    p = root / "meta" / "tasks.parquet"
    if not p.exists():
        legacy = root / "meta" / "tasks.jsonl"
        if legacy.exists():
            out = {}
            try:
                for line in legacy.read_text(encoding="utf-8").splitlines():
                    if line.strip():
                        d = json.loads(line)
                        out[int(d["task_index"])] = str(d["task"])
            except (ValueError, KeyError, TypeError) as e:
                raise ImportFormatError(f"each line must be a JSON object with task_index and task ({e})",
                                        file=legacy) from None
            return out
        return {}
    t = _parquet(p, pq.read_table)
    names = t.column_names
    task_col = None
    if "task" in names:
        task_col = "task"
    else:  # written by pandas: the task strings are the (possibly unnamed) index
        meta = t.schema.pandas_metadata or {}
        for c in meta.get("index_columns", []):
            if isinstance(c, str) and c in names:
                task_col = c
        if task_col is None and "__index_level_0__" in names:
            task_col = "__index_level_0__"
    if task_col is None or "task_index" not in names:
        raise ImportFormatError(f"{p}: expected a task column (or index) and task_index, got {names}")
    try:
        return {int(i): str(s) for i, s in zip(t.column("task_index").to_pylist(), t.column(task_col).to_pylist())}
    except (TypeError, ValueError):
        raise ImportFormatError("task_index holds a value that is not an integer", file=p, field="task_index") from None


def _column_array(table, name: str, n: int, feature: dict[str, Any] | None) -> np.ndarray:
    import pyarrow as pa

    col = table.column(name).combine_chunks()
    typ = col.type
    if pa.types.is_list(typ) or pa.types.is_large_list(typ) or pa.types.is_fixed_size_list(typ):
        flat = col
        while pa.types.is_list(flat.type) or pa.types.is_large_list(flat.type) or pa.types.is_fixed_size_list(flat.type):
            flat = flat.flatten()
        values = flat.to_numpy(zero_copy_only=False)
        shape = tuple(int(s) for s in _obj(feature).get("shape", [])) or (values.size // max(n, 1),)
        try:
            return values.reshape((n,) + shape)
        except ValueError:
            if values.size % max(n, 1) or values.size == 0:
                raise ImportFormatError(f"{values.size} values do not split into {n} frames", field=name) from None
            return values.reshape(n, -1)
    arr = col.to_numpy(zero_copy_only=False)
    return arr


# ----------------------------------------------------------------------------------------------
# video decoding


def _video_frames(path: Path, query_ts: np.ndarray, tol: float, depth: bool, what: str) -> Iterator[np.ndarray]:
    """Yield, for each query timestamp (ascending, seconds), the decoded frame nearest to it.

    The stream's size is read from its header and bounded (MAX_IMAGE_SIDE, MAX_FRAME_BYTES)
    before a frame is decoded; a damaged or truncated file is an ImportFormatError."""
    import av

    try:
        yield from _decode_video(path, query_ts, tol, depth, what)
    except av.FFmpegError as e:
        raise ImportFormatError(f"{what}: cannot decode the video ({type(e).__name__}: "
                                f"{getattr(e, 'strerror', None) or e})", file=path) from None


def _decode_video(path: Path, query_ts: np.ndarray, tol: float, depth: bool, what: str) -> Iterator[np.ndarray]:
    import av

    if not path.exists():
        raise ImportFormatError(f"{what}: video file {path} does not exist", kind="missing")
    fmt = "gray12le" if depth else "rgb24"
    with av.open(str(path)) as container:
        if not container.streams.video:
            raise ImportFormatError(f"{what}: the file holds no video stream", file=path)
        stream = container.streams.video[0]
        check_frame_shape((stream.height or 0, stream.width or 0, 1 if depth else 3), 2 if depth else 1,
                          f"{what} (video stream header)", file=path)
        stream.thread_type = "AUTO"
        container.seek(max(0, int((float(query_ts[0]) - tol) * av.time_base)), backward=True)
        qi, nq = 0, len(query_ts)
        prev = None  # (t, frame)
        for frame in container.decode(stream):
            if frame.pts is None:
                continue
            tf = float(frame.pts * stream.time_base)
            while qi < nq and tf >= query_ts[qi]:
                q = query_ts[qi]
                best = (tf, frame) if prev is None or abs(tf - q) <= abs(prev[0] - q) else prev
                if abs(best[0] - q) > tol:
                    raise ImportFormatError(f"{what}: no frame within {tol:.4f} s of t={q:.4f} s in {path} "
                                            f"(nearest at {best[0]:.4f} s)")
                yield best[1].to_ndarray(format=fmt)
                qi += 1
            if qi >= nq:
                return
            prev = (tf, frame)
        while qi < nq:  # past the last frame: the last one may still be within tolerance
            q = query_ts[qi]
            if prev is None or abs(prev[0] - q) > tol:
                raise ImportFormatError(f"{what}: video {path} ends before t={q:.4f} s")
            yield prev[1].to_ndarray(format=fmt)
            qi += 1


# ----------------------------------------------------------------------------------------------
# the importer


class LeRobotDataset:
    """A local LeRobot v3 dataset: ``episodes(...)`` yields EpisodeSource records."""

    def __init__(self, root: str | Path, *, rgb_key: str | None = None, wrist_key: str | None = None,
                 depth_key: str | None = None, zero_code_invalid: bool = False,
                 tolerance_s: float | None = None):
        self.root = Path(root)
        info_path = self.root / "meta" / "info.json"
        try:
            self.info = json.loads(info_path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ImportFormatError(f"{self.root} is not a LeRobot dataset: no meta/info.json", kind="missing") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ImportFormatError(f"{info_path} is not valid JSON ({e})") from None
        if not isinstance(self.info, dict):
            raise ImportFormatError(f"expected a JSON object, got {type(self.info).__name__}", file=info_path)
        version = str(self.info.get("codebase_version", ""))
        if not version.startswith("v3"):
            raise ImportFormatError(f"{info_path}: codebase_version {version!r} is not LeRobot v3 (convert "
                                    "older datasets with LeRobot's v2.1 -> v3.0 converter first)")
        for k in ("fps", "features", "data_path"):
            if k not in self.info:
                raise ImportFormatError(f"{info_path} lacks {k!r}") from None
        try:
            self.fps = check_number(self.info["fps"], "fps", positive=True)
            self.tol = (check_number(tolerance_s, "tolerance_s", positive=True) if tolerance_s is not None
                        else 0.4 / self.fps)
        except DataError as e:
            raise ImportFormatError(e.problem, file=info_path if e.field == "fps" else None, field=e.field) from None
        feats = self.info["features"]
        if not isinstance(feats, dict):
            raise ImportFormatError(f"expected an object of features, got {type(feats).__name__}", file=info_path,
                                    field="features")
        for k, f in feats.items():
            if not isinstance(f, dict):
                raise ImportFormatError(f"expected a feature object, got {type(f).__name__}", file=info_path,
                                        field=f"features.{k}")
        self.features: dict[str, dict[str, Any]] = dict(feats)
        for k in ("data_path", "video_path"):
            if k in self.info and not (isinstance(self.info[k], str) or (k == "video_path" and self.info[k] is None)):
                raise ImportFormatError(f"expected a path template string, got {type(self.info[k]).__name__}",
                                        file=info_path, field=k)
        self.data_path = self.info["data_path"]
        self.video_path = self.info.get("video_path")
        self.zero_code_invalid = zero_code_invalid
        cams = [k for k, f in self.features.items() if f.get("dtype") in ("video", "image")]
        for k in cams:  # bound every image before a frame is read: the shape info.json declares
            shape = self.features[k].get("shape")
            if not isinstance(shape, list) or not 2 <= len(shape) <= 3 or \
                    not all(isinstance(x, int) and not isinstance(x, bool) for x in shape):
                raise ImportFormatError(f"expected [height, width, channels], got {shape!r}", file=info_path,
                                        field=f"features.{k}.shape")
            hw = shape[1:3] if len(shape) == 3 and shape[0] in (1, 3, 4) and shape[-1] not in (1, 3, 4) else shape[:2]
            check_frame_shape(list(hw) + [int(np.prod(shape)) // max(1, int(np.prod(hw)))], 4,
                              f"features.{k}.shape", file=info_path)
        self.depth_keys = [k for k in cams if is_depth_feature(self.features[k])]
        for k in self.depth_keys:
            try:
                depth_params(self.features[k])
            except ImportFormatError as e:
                raise e.locate(file=info_path, prefix=f"features.{k}") from None
        # our exporter's lerobot-0.4 profile: depth as 8-bit codes in an RGB video (lossy)
        self.depth_image_keys = {k for k in self.depth_keys if depth_image_bits(self.features[k]) is not None}
        colour = [k for k in cams if k not in self.depth_keys]
        for name, key in (("rgb_key", rgb_key), ("wrist_key", wrist_key), ("depth_key", depth_key)):
            if key is not None and key not in cams:
                raise ImportFormatError(f"{name} {key!r} is not an image/video feature of this dataset ({cams})")

        def wristy(k: str) -> bool:
            return any(w in k.lower() for w in ("wrist", "hand", "gripper"))

        self.rgb_key = rgb_key or next((k for k in colour if not wristy(k)), colour[0] if colour else None)
        self.wrist_key = wrist_key or next((k for k in colour if wristy(k) and k != self.rgb_key), None)
        self.depth_key = depth_key or (self.depth_keys[0] if self.depth_keys else None)
        self.key_map: dict[str, str] = {}  # LeRobot feature -> native key
        for k in cams:
            if k == self.rgb_key:
                self.key_map[k] = "rgb"
            elif k == self.wrist_key:
                self.key_map[k] = "wrist"
            elif k == self.depth_key:
                self.key_map[k] = "depth"
            elif k == "observation.images.rgb_right" and k not in self.depth_keys:
                self.key_map[k] = "rgb_right"  # as our exporter names the right stereo image
            else:
                suffix = k.split(".", 2)[-1] if k.startswith("observation.") else k
                self.key_map[k] = safe_key(("depth." if k in self.depth_keys else "image.") + suffix)
        for k, f in self.features.items():
            if k in cams or k in BOOKKEEPING or f.get("dtype") in ("string", "str"):
                continue
            self.key_map[k] = {"observation.state": "state", "action": "action"}.get(k, safe_key(k))
        used: set[str] = set()
        for k, v in self.key_map.items():  # two features must never land on one native key
            base, i = v, 1
            while v in used:
                v, i = f"{base}_{i}", i + 1
            used.add(v)
            self.key_map[k] = v
        self.tasks = _read_tasks(self.root)
        ep_files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not ep_files:
            raise ImportFormatError(f"{self.root}: no meta/episodes/chunk-*/file-*.parquet")
        rows = _read_rows(ep_files, skip_prefix="stats/")
        for r in rows:
            if not isinstance(r.get("episode_index"), int):
                raise ImportFormatError(f"an episode row has episode_index {r.get('episode_index')!r}, not an integer",
                                        file=self.root / "meta" / "episodes", field="episode_index")
        self.episode_rows = sorted(rows, key=lambda r: int(r["episode_index"]))
        self._table_cache: tuple[Path, Any] | None = None

    def __len__(self) -> int:
        return len(self.episode_rows)

    def _data_table(self, path: Path):
        import pyarrow.parquet as pq

        if self._table_cache is None or self._table_cache[0] != path:
            if not path.exists():
                raise ImportFormatError(f"data file {path} does not exist", kind="missing")
            self._table_cache = (path, _parquet(path, pq.read_table))
        return self._table_cache[1]

    def episodes(self, indices: Sequence[int] | None = None) -> Iterator[EpisodeSource]:
        rows = self.episode_rows
        if indices is not None:
            wanted = {int(i) for i in indices}
            rows = [r for r in rows if int(r["episode_index"]) in wanted]
            missing = wanted - {int(r["episode_index"]) for r in rows}
            if missing:
                raise ImportFormatError(f"episodes {sorted(missing)} are not in {self.root}")
        for row in rows:
            yield self._episode(row)

    def _episode(self, row: dict[str, Any]) -> EpisodeSource:
        import pyarrow.compute as pc

        e = int(row["episode_index"])
        path = self.root / self._template("data_path", self.data_path, row, "data", e)
        path = resolve_in_root(path, self.root)  # info.json templates must not lead outside the dataset
        table = self._data_table(path)
        if "episode_index" not in table.column_names:
            raise ImportFormatError("the data file has no episode_index column", file=path)
        table = table.filter(pc.equal(table.column("episode_index"), e))
        if "frame_index" in table.column_names:
            table = table.sort_by("frame_index")
        n = table.num_rows
        if n == 0:
            raise ImportFormatError(f"episode {e}: no rows in {path} (an episode of 0 frames)")
        check_length(n, f"episode {e}", file=path)
        if "length" in row and row["length"] != n:
            raise ImportFormatError(f"episode {e}: meta says {row['length']} frames, {path} holds {n}")
        ts = (table.column("timestamp").to_numpy(zero_copy_only=False).astype(np.float64)
              if "timestamp" in table.column_names else np.arange(n) / self.fps)
        if not np.isfinite(ts).all():
            raise ImportFormatError(f"episode {e}: timestamps must be finite numbers", file=path, field="timestamp")
        tasks = row.get("tasks")
        if isinstance(tasks, list) and tasks:
            task = " | ".join(str(t) for t in tasks)
        elif "task_index" in table.column_names and self.tasks:
            task = self.tasks.get(table.column("task_index")[0].as_py(), "")
        else:
            task = ""
        columns: dict[str, tuple[str, Any]] = {}  # native key -> (feature, per-frame values)
        for feat, key in self.key_map.items():
            ft = self.features[feat]
            if ft.get("dtype") == "video" or feat not in table.column_names:
                continue
            if ft.get("dtype") == "image":
                columns[key] = (feat, table.column(feat).to_pylist())
            else:
                columns[key] = (feat, _column_array(table, feat, n, ft))
        videos = [f for f, ft in self.features.items() if ft.get("dtype") == "video" and f in self.key_map]
        outcome: dict[str, Any] = {}
        for succ in ("next.success", "success"):
            if succ in self.key_map and self.key_map[succ] in columns:
                outcome = {"success": bool(np.asarray(columns[self.key_map[succ]][1]).astype(bool).any())}
        if isinstance(row.get("outcome/json"), str):  # written by our exporter: the native outcome
            try:
                outcome = dict(json.loads(row["outcome/json"]))
            except (ValueError, TypeError):
                raise ImportFormatError(f"episode {e}: outcome/json is not a JSON object") from None
        cameras: dict[str, Any] = {}
        if isinstance(row.get("calibration/cameras"), str):
            try:
                cameras = {k: (CameraModel.from_dict(v) if v is not None else None)
                           for k, v in json.loads(row["calibration/cameras"]).items()}
            except (ValueError, TypeError, AttributeError, KeyError) as ex:
                raise ImportFormatError(f"episode {e}: calibration/cameras is not a camera record ({ex})") from None
        meta = EpisodeMeta(
            fps=self.fps, task=task,
            state_names=_names(self.features.get("observation.state")),
            action_names=_names(self.features.get("action")),
            source={"format": "lerobot", "src": str(self.root), "episode_index": e,
                    "codebase_version": self.info.get("codebase_version"),
                    "robot_type": self.info.get("robot_type"),
                    "keys": {v: k for k, v in self.key_map.items()},
                    "depth_quantization": {self.key_map[k]: depth_params(self.features[k])
                                           for k in self.depth_keys if k in self.key_map}})
        if self.depth_key is not None and self.zero_code_invalid:
            meta.source["depth_code0"] = "invalid"
        if self.depth_key in self.depth_image_keys:
            meta.source["depth_note"] = depth_image_note(depth_params(self.features[self.depth_key]))
        if cameras.get("rgb") is not None:
            meta.cameras = cameras
            meta.source["calibration"] = "lerobot calibration/cameras"

        def frames() -> Iterator[dict[str, np.ndarray]]:
            streams = {}
            for feat in videos:
                key = self.key_map[feat]
                if self.video_path is None:
                    raise ImportFormatError(f"{feat} is a video feature but info.json has no video_path")
                vpath = self.root / self._template("video_path", self.video_path, row, f"videos/{feat}", e,
                                                   video_key=feat)
                vpath = resolve_in_root(vpath, self.root)
                try:
                    t0 = check_number(row.get(f"videos/{feat}/from_timestamp", 0.0), f"videos/{feat}/from_timestamp")
                except DataError as ex:
                    raise ImportFormatError(f"episode {e}: {ex.problem}", field=ex.field) from None
                depth12 = feat in self.depth_keys and feat not in self.depth_image_keys
                streams[key] = (feat, _video_frames(vpath, t0 + ts, self.tol, depth12,
                                                    f"episode {e} {feat}"))
            for t in range(n):
                frame: dict[str, np.ndarray] = {"timestamp": np.float64(ts[t])}
                for key, (feat, it) in streams.items():
                    try:
                        img = next(it)
                    except StopIteration:
                        raise ImportFormatError(f"episode {e} {feat}: video ends at frame {t} of {n}") from None
                    frame[key] = self._convert_image(feat, img, decoded_video=True)
                for key, (feat, col) in columns.items():
                    if self.features[feat].get("dtype") == "image":
                        frame[key] = self._convert_image(feat, col[t], decoded_video=False)
                    else:
                        frame[key] = col[t]
                yield frame

        return EpisodeSource(name=f"episode_{e:06d}", meta=meta, length=n, frames=frames, outcome=outcome)

    def _template(self, name: str, template: str, row: dict[str, Any], prefix: str, e: int, **extra: Any) -> str:
        """A path from an info.json template (``data_path`` / ``video_path``) and an episode row."""
        idx = {}
        for k in ("chunk_index", "file_index"):
            v = row.get(f"{prefix}/{k}", 0)
            if v is None:
                v = 0
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ImportFormatError(f"episode {e}: expected a non-negative integer, got {v!r}",
                                        file=self.root / "meta" / "episodes", field=f"{prefix}/{k}")
            idx[k] = v
        try:
            return template.format(**idx, episode_chunk=idx["chunk_index"], episode_index=e, **extra)
        except (KeyError, IndexError, ValueError, AttributeError) as ex:
            raise ImportFormatError(f"the template {template!r} cannot be filled ({type(ex).__name__}: {ex})",
                                    file=self.root / "meta" / "info.json", field=name) from None

    def _image_file(self, feat: str, rel: Any) -> bytes:
        """The bytes of an image cell's ``path``: relative to the dataset folder and inside it."""
        if not isinstance(rel, str):
            raise ImportFormatError(f"image path must be a string, got {type(rel).__name__}", field=feat)
        if rel.startswith(("/", "\\")) or Path(rel).is_absolute() or (len(rel) > 1 and rel[1] == ":"):
            raise PathEscapeError(f"{feat}: image path {rel!r} is absolute; image paths must be relative to "
                                  f"the dataset folder {self.root.resolve()}")
        try:
            full = resolve_in_root(rel, self.root)  # '..' or a symlink leading out
        except PathEscapeError as e:
            raise PathEscapeError(f"{feat}: image {e}") from None
        try:
            return full.read_bytes()
        except FileNotFoundError:
            raise ImportFormatError(f"image file {rel!r} does not exist in the dataset", field=feat,
                                    kind="missing") from None
        except IsADirectoryError:
            raise ImportFormatError(f"image path {rel!r} is a folder", field=feat) from None

    def _convert_image(self, feat: str, img: Any, decoded_video: bool) -> np.ndarray:
        import cv2

        is_depth = feat in self.depth_keys
        if not decoded_video:  # parquet image struct {"bytes", "path"} (PNG / JPEG / TIFF)
            if isinstance(img, dict):
                raw = img.get("bytes")
                if raw is None and img.get("path"):
                    raw = self._image_file(feat, img["path"])
            else:
                raw = img
            if raw is None:
                raise ImportFormatError(f"{feat}: image entry without bytes or path")
            arr = decode_image_bytes(raw, feat)
            if is_depth:
                if arr.ndim == 3:
                    arr = arr[..., 0]
                if arr.dtype.kind == "f":
                    return arr.astype(np.float32)
                unit = str(_obj(self.features[feat].get("info")).get("depth_unit") or "mm").lower()
                return (arr.astype(np.float32) / (1000.0 if unit == "mm" else 1.0)).astype(np.float32)
            if arr.ndim == 2:
                return np.repeat(arr[..., None], 3, axis=-1).astype(np.uint8)
            code = cv2.COLOR_BGRA2RGB if arr.shape[2] == 4 else cv2.COLOR_BGR2RGB
            return cv2.cvtColor(arr, code).astype(np.uint8)
        if is_depth:
            if feat in self.depth_image_keys:  # R = G = B = the code (their mean: robust to a codec's rounding)
                img = np.rint(img.astype(np.float32).mean(axis=-1)).astype(np.uint16)
            d = dequantize_depth(img, **depth_params(self.features[feat]))
            if self.zero_code_invalid:
                d[img == 0] = 0.0
            return d
        return img


def lerobot_sources(src: str | Path, episodes: Sequence[int] | None = None, **options: Any) -> Iterator[EpisodeSource]:
    """EpisodeSource records of a local LeRobot v3 dataset (options: rgb_key, wrist_key,
    depth_key, zero_code_invalid, tolerance_s)."""
    return LeRobotDataset(src, **options).episodes(episodes)
