"""Episode folder format shared by the writer (store.py) and the reader (episode.py): constants,
errors, metadata, outcome and frame validation, manifest parsing. See store.py for the layout."""

from __future__ import annotations

import json
import math
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from stereopatch.core.jsonsafe import jsonable
from stereopatch.core.types import CameraModel
from stereopatch.core.validation import DataError, check_bool, check_int, check_inside, check_list, check_mapping, check_number, check_str

SCHEMA = "stereopatch.episode"
SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
EVENTS = "events.jsonl"
DATA = "data"

IMAGE_KEYS = ("rgb", "rgb_right", "wrist")
VECTOR_KEYS = ("state", "action")
DEFAULT_UNITS = {"depth": "m", "time": "s", "rgb": "uint8 sRGB", "state": "robot units",
                 "action": "robot units"}

_KEY_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,127}$")
_CHUNK_TARGET_BYTES = 64 * 1024  # small per-frame arrays share chunks up to about this size
_CHUNK_MAX_FRAMES = 1024


# ----------------------------------------------------------------------------------------------
# errors


class EpisodeError(DataError):
    """Base class of every store error; the message names the episode folder."""


class ManifestError(EpisodeError):
    """manifest.json is missing, unreadable or not a StereoPatch episode manifest."""


class CorruptChunkError(EpisodeError):
    """A stored chunk is missing or damaged; the message names the key and the frame range."""

    def __init__(self, message: str, key: str, frames: tuple[int, int]):
        super().__init__(message)
        self.key = key
        self.frames = frames  # (first, last) frame index, inclusive


class FrameError(EpisodeError):
    """A frame handed to EpisodeWriter.append is malformed (shape, dtype, NaN, unknown key)."""


class PathEscapeError(EpisodeError):
    """A path resolves outside the folder it must stay in (the data root, or for every file an
    episode reads, the episode folder): ``..``, an absolute path or a symlink leading out."""

    kind = "not_allowed"


def inside_episode(folder: Path, rel: str) -> Path:
    """``folder / rel`` with symlinks resolved; PathEscapeError unless it stays inside ``folder``
    (checked for every file an episode reads, so a symlinked array or chunk cannot lead out)."""
    return check_inside(folder / rel, folder, f"episode {folder}: {rel}", PathEscapeError)


# ----------------------------------------------------------------------------------------------
# paths and small helpers


def resolve_in_root(path: str | os.PathLike, root: str | os.PathLike | None = None) -> Path:
    """Resolve ``path`` (relative paths are taken relative to ``root``); with a ``root``, refuse
    anything (``..``, absolute paths, symlinks) that lands outside it."""
    p = Path(path)
    if root is None:
        return p.resolve()
    r = Path(root).resolve()
    full = (p if p.is_absolute() else r / p).resolve()
    if full != r and not full.is_relative_to(r):
        raise PathEscapeError(f"path {str(path)!r} resolves to {full}, outside the data root {r}")
    return full


def _fsync_path(path: Path, directory: bool = False) -> None:
    flags = os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if directory else 0)
    try:
        fd = os.open(path, flags)
    except OSError:
        return
    try:
        # data files: fdatasync flushes contents and the size, which is all a reader needs
        (os.fsync if directory else getattr(os, "fdatasync", os.fsync))(fd)
    except OSError:  # some filesystems refuse fsync on directories
        pass
    finally:
        os.close(fd)


def _atomic_write_json(path: Path, obj: Any, fsync: bool) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    data = json.dumps(obj, indent=1, allow_nan=False).encode()
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        if fsync:
            os.fsync(f.fileno())
    os.replace(tmp, path)
    if fsync:
        _fsync_path(path.parent, directory=True)


def _json_fields(obj: Any, what: str) -> Any:
    """``obj`` as plain JSON values (``jsonsafe.jsonable``, numeric arrays only); EpisodeError naming
    what JSON cannot hold."""
    try:
        return jsonable(obj, what=what, numeric_arrays=True)
    except TypeError as e:
        raise EpisodeError(str(e)) from None


def _now() -> float:
    return round(time.time(), 3)


# ----------------------------------------------------------------------------------------------
# metadata


@dataclass
class EpisodeMeta:
    """What an episode is, written to the manifest when the episode is created.

    fps           frame rate in Hz (> 0)
    task          task name or language instruction
    cameras       calibration per image key (``"rgb"``, ``"rgb_right"``, ``"wrist"``); a missing
                  key or ``None`` means uncalibrated (no point cloud, everything else works)
    state_names   one name per state dimension (optional)
    action_names  one name per action dimension (optional)
    units         unit per key, merged over DEFAULT_UNITS (depth is always metres)
    source        provenance: recorder, simulator seed, importer and source path, ...
    extra         free JSON for the caller
    """

    fps: float
    task: str = ""
    cameras: dict[str, CameraModel | None] = field(default_factory=dict)
    state_names: list[str] = field(default_factory=list)
    action_names: list[str] = field(default_factory=list)
    units: dict[str, str] = field(default_factory=dict)
    source: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)

    def validate(self) -> "EpisodeMeta":
        try:
            fps = float(self.fps)
        except (TypeError, ValueError):
            raise EpisodeError(f"EpisodeMeta.fps must be a number, got {self.fps!r}") from None
        if not (math.isfinite(fps) and fps > 0):
            raise EpisodeError(f"EpisodeMeta.fps must be positive and finite, got {self.fps!r}")
        for k, cam in self.cameras.items():
            if cam is not None and not isinstance(cam, CameraModel):
                raise EpisodeError(f"EpisodeMeta.cameras[{k!r}] must be a CameraModel or None, "
                                   f"got {type(cam).__name__}")
        return self

    def to_manifest(self) -> dict[str, Any]:
        self.validate()
        return {
            "fps": float(self.fps),
            "task": str(self.task),
            "cameras": {k: (c.to_dict() if c is not None else None) for k, c in self.cameras.items()},
            "calibrated": self.cameras.get("rgb") is not None,
            "units": {**DEFAULT_UNITS, **{str(k): str(v) for k, v in self.units.items()}},
            "state_names": [str(n) for n in self.state_names],
            "action_names": [str(n) for n in self.action_names],
            "source": _json_fields(self.source, "EpisodeMeta.source"),
            "extra": _json_fields(self.extra, "EpisodeMeta.extra"),
        }

    @classmethod
    def from_manifest(cls, m: Mapping[str, Any]) -> "EpisodeMeta":
        cams = {k: (CameraModel.from_dict(v) if v is not None else None)
                for k, v in (m.get("cameras") or {}).items()}
        return cls(fps=m["fps"], task=m.get("task", ""), cameras=cams,
                   state_names=list(m.get("state_names", [])),
                   action_names=list(m.get("action_names", [])), units=dict(m.get("units", {})),
                   source=dict(m.get("source", {})), extra=dict(m.get("extra", {})))


def normalize_outcome(outcome: Mapping[str, Any] | None) -> dict[str, Any]:
    """The manifest's outcome record: ``success`` (bool or None), ``milestones`` (list of names or
    dict name -> value), ``failure_class`` (str or None), plus any extra JSON keys."""
    out: dict[str, Any] = {"success": None, "milestones": [], "failure_class": None}
    if outcome is None:
        return out
    if not isinstance(outcome, Mapping):
        raise EpisodeError(f"outcome must be a dict, got {type(outcome).__name__}")
    out.update(_json_fields(dict(outcome), "outcome"))
    if out["success"] is not None and not isinstance(out["success"], bool):
        raise EpisodeError(f"outcome.success must be true, false or null, got {out['success']!r}")
    if not isinstance(out["milestones"], (list, dict)):
        raise EpisodeError(f"outcome.milestones must be a list or dict, got {out['milestones']!r}")
    if out["failure_class"] is not None and not isinstance(out["failure_class"], str):
        raise EpisodeError(f"outcome.failure_class must be a string or null, got {out['failure_class']!r}")
    return out


# ----------------------------------------------------------------------------------------------
# frame validation


def _check_key(key: Any) -> str:
    if not isinstance(key, str) or not _KEY_RE.match(key) or key in (MANIFEST, "zarr.json"):
        raise FrameError(f"frame key {key!r} is not allowed (letters, digits, '_', '.', '-'; "
                         "starting with a letter or digit)")
    return key


def _coerce(key: str, value: Any) -> np.ndarray:
    """Validate one frame entry on its own and return the array to store."""
    try:
        arr = np.asarray(value)
    except Exception as e:  # ragged lists and the like
        raise FrameError(f"frame[{key!r}]: not convertible to an array ({e})") from None
    if arr.dtype.kind not in "biuf":
        raise FrameError(f"frame[{key!r}]: dtype {arr.dtype} is not numeric; object, string and "
                         "other non-numeric dtypes cannot be stored")
    if key in IMAGE_KEYS:
        if arr.ndim != 3 or arr.shape[-1] != 3:
            raise FrameError(f"frame[{key!r}]: expected (H, W, 3), got shape {arr.shape}")
        if arr.dtype != np.uint8:
            raise FrameError(f"frame[{key!r}]: expected uint8, got {arr.dtype}")
    elif key == "depth":
        if arr.ndim != 2:
            raise FrameError(f"frame['depth']: expected (H, W), got shape {arr.shape}")
        if arr.dtype.kind != "f":
            raise FrameError(f"frame['depth']: expected float metres, got {arr.dtype} "
                             "(convert millimetres with depth_mm / 1000.0)")
        arr = arr.astype(np.float32, copy=False)
    elif key in VECTOR_KEYS:
        if arr.ndim != 1:
            raise FrameError(f"frame[{key!r}]: expected a 1-D vector, got shape {arr.shape}")
        arr = arr.astype(np.float32, copy=False)
        if not np.isfinite(arr).all():
            bad = np.flatnonzero(~np.isfinite(arr)).tolist()
            raise FrameError(f"frame[{key!r}]: non-finite values (NaN/inf) at indices {bad}")
    elif key == "timestamp":
        if arr.ndim != 0:
            raise FrameError(f"frame['timestamp']: expected a scalar, got shape {arr.shape}")
        arr = arr.astype(np.float64, copy=False)
    return arr


_IMAGE_CHUNK_FRAMES = 8


def _chunk_frames(key: str, frame_shape: tuple[int, ...], dtype: np.dtype) -> int:
    nbytes = int(np.prod(frame_shape, dtype=np.int64)) * dtype.itemsize
    if key in IMAGE_KEYS or key == "depth":
        # a few frames per chunk: consecutive frames share most of their pixels, so zstd compresses
        # an 8-frame chunk ~5x better than single frames, and decoding 8 frames costs ~1 ms
        return _IMAGE_CHUNK_FRAMES
    if nbytes >= _CHUNK_TARGET_BYTES // 2:
        return 1
    return int(max(1, min(_CHUNK_MAX_FRAMES, _CHUNK_TARGET_BYTES // max(nbytes, 1))))


# ----------------------------------------------------------------------------------------------
# ----------------------------------------------------------------------------------------------
# manifest


def read_manifest(path: str | os.PathLike) -> dict[str, Any]:
    """Parse and check an episode folder's manifest.json (``check_manifest``); raise ManifestError
    with the reason (PathEscapeError when manifest.json is a symlink leading out of the folder)."""
    folder = Path(path)
    p = folder / MANIFEST
    try:
        if p.is_symlink():
            inside_episode(folder.resolve(), MANIFEST)
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ManifestError(f"episode {folder}: no {MANIFEST} (not an episode folder)", kind="missing") from None
    except OSError as e:
        raise ManifestError(f"episode {folder}: cannot read {MANIFEST}: {e}") from None
    try:
        m = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as e:
        raise ManifestError(f"episode {folder}: {MANIFEST} is corrupt ({e})") from None
    if not isinstance(m, dict) or m.get("schema") != SCHEMA:
        raise ManifestError(f"episode {folder}: {MANIFEST} is not a {SCHEMA} manifest")
    return check_manifest(m, folder)


_OPTIONAL_FIELDS: dict[str, Any] = {  # manifest key -> check of its value
    "task": lambda v, w: check_str(v, w),
    "complete": lambda v, w: check_bool(v, w),
    "calibrated": lambda v, w: check_bool(v, w),
    "interrupted": lambda v, w: check_str(v, w),
    "cameras": lambda v, w: [check_mapping(c, f"{w}.{k}") for k, c in check_mapping(v, w).items() if c is not None],
    "units": lambda v, w: [check_str(u, f"{w}.{k}") for k, u in check_mapping(v, w).items()],
    "state_names": lambda v, w: [check_str(n, f"{w}[{i}]") for i, n in enumerate(check_list(v, w))],
    "action_names": lambda v, w: [check_str(n, f"{w}[{i}]") for i, n in enumerate(check_list(v, w))],
    "source": lambda v, w: check_mapping(v, w),
    "extra": lambda v, w: check_mapping(v, w),
    "outcome": lambda v, w: v is None or check_mapping(v, w),
    "created": lambda v, w: check_number(v, w),
    "updated": lambda v, w: check_number(v, w),
}


def check_manifest(m: dict[str, Any], folder: Path) -> dict[str, Any]:
    """Validate a parsed manifest: schema version, ``frames`` (int >= 0), ``fps`` (> 0), each array
    spec (a valid key; numeric ``dtype``; ``shape`` of ints >= 0; ``chunk_frames`` int >= 1) and the
    types of the optional fields. ManifestError names the episode folder and the field."""
    try:
        check_int(m.get("schema_version"), "schema_version", min=1)
        if m["schema_version"] > SCHEMA_VERSION:
            raise ManifestError(f"episode {folder}: schema version {m['schema_version']} is newer than this reader "
                                f"({SCHEMA_VERSION})")
        for k in ("frames", "fps", "arrays"):
            if k not in m:
                raise DataError("missing", field=k)
        frames = check_int(m["frames"], "frames", min=0)
        check_number(m["fps"], "fps", positive=True)
        arrays = check_mapping(m["arrays"], "arrays")
        if frames > 0 and not arrays:
            raise DataError(f"no arrays, but the manifest promises {frames} frames", field="arrays")
        for k, spec in arrays.items():
            try:
                _check_key(k)
            except FrameError:
                raise DataError(f"{k!r} is not a valid array key", field="arrays") from None
            _check_spec(spec, f"arrays.{k}")
        for k, check in _OPTIONAL_FIELDS.items():
            if k in m:
                check(m[k], k)
    except ManifestError:
        raise
    except DataError as e:
        raise ManifestError(f"episode {folder}: {MANIFEST} is malformed: {e}") from None
    return m


def _check_spec(spec: Any, where: str) -> None:
    spec = check_mapping(spec, where)
    for k in ("dtype", "shape", "chunk_frames"):
        if k not in spec:
            raise DataError("missing", field=f"{where}.{k}")
    try:
        dt = np.dtype(check_str(spec["dtype"], f"{where}.dtype"))
    except TypeError:
        raise DataError(f"{spec['dtype']!r} is not a numpy dtype", field=f"{where}.dtype") from None
    if dt.kind not in "biuf":
        raise DataError(f"{spec['dtype']!r} is not a numeric dtype (bool, int, uint or float)", field=f"{where}.dtype")
    for i, n in enumerate(check_list(spec["shape"], f"{where}.shape")):
        check_int(n, f"{where}.shape[{i}]", min=0)
    check_int(spec["chunk_frames"], f"{where}.chunk_frames", min=1)
