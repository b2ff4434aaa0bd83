"""Native episode store: one folder per episode, zarr v3 arrays + a JSON manifest (DESIGN.md 6).

Layout of an episode folder::

    manifest.json   schema, fps, task, cameras (K, T_world_from_cam, size), units, state/action
                    names, outcome, ``complete`` flag, ``frames`` (the count readers trust),
                    per-key array specs. Always replaced atomically (write tmp, fsync, rename).
    data/<key>/     one zarr v3 array per frame key; axis 0 is the frame index. Chunks are zstd
                    compressed with a content checksum, so a damaged chunk is detected on read.
    events.jsonl    append-only log of events (safety stops, e-stops, notes), one JSON object a
                    line, flushed and fsynced as it is written.

Durability: ``EpisodeWriter.append`` buffers frames in memory; every ``flush_every`` frames (or
``max_delay_s`` seconds, or on ``flush()``/``close()``) it writes them to the zarr arrays, fsyncs
the chunk files, and only then rewrites ``manifest.json`` with the new frame count. A process
killed at any moment (SIGKILL included) therefore leaves an episode that opens with every frame up
to its last flush intact and ``complete == False``. zarr's local store writes each chunk through a
temporary file and a rename, so rewriting a partly filled chunk never damages frames already
flushed into it.

Frames are dicts of numpy arrays. Standard keys (all optional, but fixed by the first frame):

    rgb        (H, W, 3) uint8     reference (left) image
    rgb_right  (H, W, 3) uint8     right stereo image
    depth      (H, W) float        metres registered to rgb; 0 / NaN / inf mean invalid
    wrist      (h, w, 3) uint8     wrist-camera image
    state      (S,) float          robot state, stored as float32; must be finite
    action     (A,) float          commanded action, stored as float32; must be finite
    timestamp  ()   float          seconds since the episode start (optional)

Any other key may hold a numeric (bool / int / float) array or scalar of fixed shape, e.g.
``predicted_actions (H_chunk, A)`` or per-stage timings; object and string dtypes are refused.

Typical use::

    meta = EpisodeMeta(fps=30, task="stack_extract", cameras={"rgb": camera})
    with EpisodeWriter(path, meta) as w:
        for ...:
            w.append({"rgb": rgb, "depth": depth, "wrist": wrist, "state": s, "action": a})
        w.close({"success": True, "milestones": ["grasp", "lift"]})

    ep = open_episode(path)
    obs = ep.observation(0)          # Observation with the manifest's camera (None if uncalibrated)
    actions = ep.array("action")     # (T, A) float32
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np

from ..types import CameraModel, Observation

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


class EpisodeError(ValueError):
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
    """A path resolves outside the data root it must stay in."""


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
        os.fsync(fd)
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


def _jsonable(obj: Any, what: str) -> Any:
    """Convert numpy scalars/arrays to plain JSON values; refuse anything else JSON cannot hold."""
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in "biuf":
            raise EpisodeError(f"{what}: arrays must be numeric, got dtype {obj.dtype}")
        return _jsonable(obj.tolist(), what)
    if isinstance(obj, np.generic):
        return _jsonable(obj.item(), what)
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v, what) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v, what) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    raise EpisodeError(f"{what}: {type(obj).__name__} is not JSON-serialisable")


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
            "source": _jsonable(self.source, "EpisodeMeta.source"),
            "extra": _jsonable(self.extra, "EpisodeMeta.extra"),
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
    out.update(_jsonable(dict(outcome), "outcome"))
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


def _chunk_frames(key: str, frame_shape: tuple[int, ...], dtype: np.dtype) -> int:
    nbytes = int(np.prod(frame_shape, dtype=np.int64)) * dtype.itemsize
    if key in IMAGE_KEYS or key == "depth" or nbytes >= _CHUNK_TARGET_BYTES // 2:
        return 1  # images: one frame per chunk gives fast random access while scrubbing
    return int(max(1, min(_CHUNK_MAX_FRAMES, _CHUNK_TARGET_BYTES // max(nbytes, 1))))


# ----------------------------------------------------------------------------------------------
# writer


class EpisodeWriter:
    """Record one episode into the folder ``path`` (created; see the module docstring).

    Args:
        path: the episode folder; must not exist (or be empty) unless ``overwrite``.
        meta: fps, task, cameras, names, units, provenance.
        flush_every: frames are durable at most this many frames after ``append``.
        max_delay_s: also flush on ``append`` when the oldest unflushed frame is older than this.
        root: when given, ``path`` must resolve inside it.
        overwrite: replace an existing episode folder.
        fsync: fsync chunk files, manifest and events (survives power loss, not only a killed
            process); turn off only for scratch data.

    Not thread-safe: one thread appends (the rollout runner's recorder).
    """

    def __init__(self, path: str | os.PathLike, meta: EpisodeMeta, flush_every: int = 10, *,
                 max_delay_s: float | None = None, root: str | os.PathLike | None = None,
                 overwrite: bool = False, fsync: bool = True):
        self.path = resolve_in_root(path, root)
        if int(flush_every) < 1:
            raise EpisodeError(f"flush_every must be >= 1, got {flush_every}")
        self.flush_every = int(flush_every)
        self.max_delay_s = max_delay_s
        self.fsync = bool(fsync)
        self.meta = meta.validate()
        if self.path.exists():
            if not self.path.is_dir():
                raise EpisodeError(f"episode path {self.path} exists and is not a folder")
            if any(self.path.iterdir()):
                if not overwrite:
                    raise EpisodeError(f"episode folder {self.path} already exists and is not empty "
                                       "(pass overwrite=True to replace it)")
                if not (self.path / MANIFEST).exists():
                    raise EpisodeError(f"refusing to overwrite {self.path}: it is not an episode folder")
                shutil.rmtree(self.path)
        self.path.mkdir(parents=True, exist_ok=True)
        (self.path / DATA).mkdir(exist_ok=True)

        self._arrays: dict[str, Any] = {}  # key -> zarr array
        self._spec: dict[str, dict[str, Any]] = {}  # key -> {"shape", "dtype", "chunk_frames"}
        self._buffer: list[dict[str, np.ndarray]] = []
        self._buffer_t0: float | None = None
        self._flushed = 0
        self._appended = 0
        self._closed = False
        self._events = open(self.path / EVENTS, "a", encoding="utf-8")
        self._manifest: dict[str, Any] = {
            "schema": SCHEMA,
            "schema_version": SCHEMA_VERSION,
            **meta.to_manifest(),
            "frames": 0,
            "complete": False,
            "outcome": normalize_outcome(None),
            "arrays": {},
            "created": _now(),
            "updated": _now(),
            "writer": {"pid": os.getpid(), "host": socket.gethostname()},
        }
        self._write_manifest()

    # -- public API ------------------------------------------------------------------------------

    def __len__(self) -> int:
        """Frames appended so far (flushed or not)."""
        return self._appended

    @property
    def flushed(self) -> int:
        """Frames that are durable on disk (what a reader sees)."""
        return self._flushed

    def append(self, frame: Mapping[str, Any]) -> int:
        """Add one frame (a dict of arrays, see the module docstring); returns its index.

        The first frame fixes the keys, shapes and dtypes; later frames must match. Raises
        FrameError naming the key for a malformed frame (nothing of that frame is kept)."""
        if self._closed:
            raise EpisodeError(f"episode {self.path}: append after close")
        if not isinstance(frame, Mapping) or not frame:
            raise FrameError("a frame must be a non-empty dict of arrays")
        arrays = {_check_key(k): _coerce(k, v) for k, v in frame.items()}
        if not self._spec:
            self._first_frame(arrays)
        else:
            arrays = self._match(arrays)
        if not self._buffer:
            self._buffer_t0 = time.monotonic()
        self._buffer.append({k: np.array(v, copy=True) for k, v in arrays.items()})
        self._appended += 1
        if len(self._buffer) >= self.flush_every or (
                self.max_delay_s is not None and time.monotonic() - self._buffer_t0 >= self.max_delay_s):
            self.flush()
        return self._appended - 1

    def flush(self) -> None:
        """Write buffered frames, sync them, then publish the new frame count in the manifest."""
        if not self._buffer:
            return
        n0, k = self._flushed, len(self._buffer)
        n1 = n0 + k
        touched: list[Path] = []
        for key, arr in self._arrays.items():
            block = np.stack([f[key] for f in self._buffer])
            arr.resize((n1,) + tuple(arr.shape[1:]))
            arr[n0:n1] = block
            if self.fsync:
                cf = self._spec[key]["chunk_frames"]
                for c in range(n0 // cf, (n1 - 1) // cf + 1):
                    touched.append(self._chunk_path(key, c))
                touched.append(self.path / DATA / key / "zarr.json")
        if self.fsync:
            for p in touched:
                _fsync_path(p)
            for d in {p.parent for p in touched}:
                _fsync_path(d, directory=True)
        self._buffer.clear()
        self._buffer_t0 = None
        self._flushed = n1
        self._manifest["frames"] = n1
        self._write_manifest()

    def event(self, step: int, kind: str, data: Mapping[str, Any] | None = None) -> None:
        """Record an event (safety stop, e-stop, watchdog, note) at frame ``step``; durable on return."""
        if self._closed:
            raise EpisodeError(f"episode {self.path}: event after close")
        if not isinstance(kind, str) or not kind:
            raise EpisodeError(f"event kind must be a non-empty string, got {kind!r}")
        rec = {"step": int(step), "kind": kind, "time": _now(), "data": _jsonable(dict(data or {}), "event data")}
        self._events.write(json.dumps(rec, allow_nan=False) + "\n")
        self._events.flush()
        if self.fsync:
            os.fsync(self._events.fileno())

    def close(self, outcome: Mapping[str, Any] | None = None) -> None:
        """Flush, record ``outcome`` (success, milestones, failure_class, ...) and mark complete."""
        if self._closed:
            raise EpisodeError(f"episode {self.path}: already closed")
        outcome = normalize_outcome(outcome)
        self.flush()
        self._manifest["outcome"] = outcome
        self._manifest["complete"] = True
        self._finish()

    def abort(self, reason: str) -> None:
        """Flush what was recorded and leave the episode marked incomplete with ``reason``."""
        if self._closed:
            return
        try:
            self.flush()
        finally:
            self._manifest["complete"] = False
            self._manifest["interrupted"] = str(reason)
            self._finish()

    def __enter__(self) -> "EpisodeWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._closed:
            return
        if exc_type is not None:
            self.abort(f"{exc_type.__name__}: {exc}")
        else:
            self.close()

    # -- internals -------------------------------------------------------------------------------

    def _first_frame(self, arrays: dict[str, np.ndarray]) -> None:
        import zarr
        from zarr.codecs import ZstdCodec

        self._check_consistency(arrays)
        group = zarr.open_group(str(self.path / DATA), mode="a")
        for key, a in arrays.items():
            cf = _chunk_frames(key, a.shape, a.dtype)
            self._arrays[key] = group.create_array(
                key, shape=(0,) + a.shape, chunks=(cf,) + a.shape, dtype=a.dtype,
                compressors=ZstdCodec(level=1, checksum=True), fill_value=0,
                # every chunk is written, even all-zero ones, so a missing chunk file is damage
                config={"write_empty_chunks": True})
            self._spec[key] = {"shape": list(a.shape), "dtype": a.dtype.str, "chunk_frames": cf}
        self._manifest["arrays"] = self._spec
        self._write_manifest()

    def _check_consistency(self, arrays: dict[str, np.ndarray]) -> None:
        rgb = arrays.get("rgb")
        if rgb is not None:
            hw = rgb.shape[:2]
            if "depth" in arrays and arrays["depth"].shape != hw:
                raise FrameError(f"frame['depth']: shape {arrays['depth'].shape} is not registered "
                                 f"to rgb {hw}")
            if "rgb_right" in arrays and arrays["rgb_right"].shape != rgb.shape:
                raise FrameError(f"frame['rgb_right']: shape {arrays['rgb_right'].shape} differs from "
                                 f"rgb {rgb.shape}")
        for key, cam in self.meta.cameras.items():
            a = arrays.get(key)
            if cam is not None and a is not None and (cam.height, cam.width) != a.shape[:2]:
                raise FrameError(f"frame[{key!r}]: image is {a.shape[1]}x{a.shape[0]} but its camera "
                                 f"is {cam.width}x{cam.height}")
        for key, names in (("state", self.meta.state_names), ("action", self.meta.action_names)):
            if names and key in arrays and len(names) != arrays[key].shape[0]:
                raise FrameError(f"frame[{key!r}]: {arrays[key].shape[0]} values but {len(names)} "
                                 f"{key}_names")

    def _match(self, arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        missing = sorted(set(self._spec) - set(arrays))
        extra = sorted(set(arrays) - set(self._spec))
        if missing or extra:
            raise FrameError(f"frame {self._appended}: keys differ from the first frame "
                             f"(missing {missing}, unexpected {extra})")
        out = {}
        for key, a in arrays.items():
            spec = self._spec[key]
            if list(a.shape) != spec["shape"]:
                raise FrameError(f"frame {self._appended}[{key!r}]: shape {tuple(a.shape)} differs from "
                                 f"the first frame's {tuple(spec['shape'])}")
            dt = np.dtype(spec["dtype"])
            if a.dtype != dt:
                if not np.can_cast(a.dtype, dt, casting="same_kind"):
                    raise FrameError(f"frame {self._appended}[{key!r}]: dtype {a.dtype} cannot be stored "
                                     f"as the first frame's {dt}")
                a = a.astype(dt)
            out[key] = a
        return out

    def _chunk_path(self, key: str, chunk: int) -> Path:
        coords = (chunk,) + (0,) * len(self._spec[key]["shape"])
        return self.path / DATA / key / self._arrays[key].metadata.encode_chunk_key(coords)

    def _write_manifest(self) -> None:
        self._manifest["updated"] = _now()
        _atomic_write_json(self.path / MANIFEST, self._manifest, self.fsync)

    def _finish(self) -> None:
        self._closed = True
        self._write_manifest()
        self._events.close()


# ----------------------------------------------------------------------------------------------
# reader


def read_manifest(path: str | os.PathLike) -> dict[str, Any]:
    """Parse and check an episode folder's manifest.json; raise ManifestError with the reason."""
    p = Path(path) / MANIFEST
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ManifestError(f"episode {Path(path)}: no {MANIFEST} (not an episode folder)") from None
    except OSError as e:
        raise ManifestError(f"episode {Path(path)}: cannot read {MANIFEST}: {e}") from None
    try:
        m = json.loads(text)
    except json.JSONDecodeError as e:
        raise ManifestError(f"episode {Path(path)}: {MANIFEST} is corrupt ({e})") from None
    if not isinstance(m, dict) or m.get("schema") != SCHEMA:
        raise ManifestError(f"episode {Path(path)}: {MANIFEST} is not a {SCHEMA} manifest")
    if int(m.get("schema_version", 0)) > SCHEMA_VERSION:
        raise ManifestError(f"episode {Path(path)}: schema version {m.get('schema_version')} is newer "
                            f"than this reader ({SCHEMA_VERSION})")
    try:
        frames = int(m["frames"])
        arrays = m["arrays"]
        float(m["fps"])
        if frames < 0 or not isinstance(arrays, dict) or (frames > 0 and not arrays):
            raise ValueError("inconsistent frames/arrays")
        for k, spec in arrays.items():
            _check_key(k)
            np.dtype(spec["dtype"]), list(spec["shape"]), int(spec["chunk_frames"])
    except (KeyError, TypeError, ValueError, FrameError) as e:
        raise ManifestError(f"episode {Path(path)}: {MANIFEST} is malformed ({type(e).__name__}: {e})") from None
    return m


class Episode:
    """Read access to one stored episode (see ``open_episode``). Safe to use while it is being
    written: call ``refresh()`` to see newly flushed frames."""

    def __init__(self, path: str | os.PathLike, root: str | os.PathLike | None = None):
        self.path = resolve_in_root(path, root)
        self.manifest: dict[str, Any] = read_manifest(self.path)
        self._arrays: dict[str, Any] = {}
        self._cameras = self._parse_cameras()

    # -- metadata --------------------------------------------------------------------------------

    def __len__(self) -> int:
        return int(self.manifest["frames"])

    def __repr__(self) -> str:
        return f"Episode({str(self.path)!r}, frames={len(self)}, complete={self.complete})"

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def complete(self) -> bool:
        return bool(self.manifest.get("complete", False))

    @property
    def fps(self) -> float:
        return float(self.manifest["fps"])

    @property
    def task(self) -> str:
        return str(self.manifest.get("task", ""))

    @property
    def outcome(self) -> dict[str, Any]:
        return dict(self.manifest.get("outcome") or {})

    @property
    def keys(self) -> list[str]:
        return list(self.manifest["arrays"])

    @property
    def camera(self) -> CameraModel | None:
        """The reference (rgb) camera, or None when the episode is uncalibrated."""
        return self._cameras.get("rgb")

    @property
    def cameras(self) -> dict[str, CameraModel | None]:
        return dict(self._cameras)

    @property
    def meta(self) -> EpisodeMeta:
        return EpisodeMeta.from_manifest(self.manifest)

    def refresh(self) -> int:
        """Re-read the manifest (to follow an episode being written); returns how many new frames
        became visible."""
        old = len(self)
        self.manifest = read_manifest(self.path)
        self._cameras = self._parse_cameras()
        return len(self) - old

    def events(self) -> list[dict[str, Any]]:
        """Recorded events in order (a torn last line from a crash is skipped)."""
        p = self.path / EVENTS
        if not p.exists():
            return []
        out = []
        for line in p.read_text(encoding="utf-8").splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
        return out

    # -- data ------------------------------------------------------------------------------------

    def frame(self, t: int, keys: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """All arrays (or ``keys``) of frame ``t`` (negative counts from the end)."""
        t = self._index(t)
        return {k: self._read(k, t, t + 1)[0] for k in (keys if keys is not None else self.keys)}

    def observation(self, t: int) -> Observation:
        """Frame ``t`` as an Observation. Missing images/depth/state are filled with zeros (their
        names are listed in ``extras["missing"]``); non-observation keys (action, ...) go to
        ``extras``; ``camera`` is None when the episode is uncalibrated."""
        f = self.frame(t)
        t = self._index(t)
        missing = [k for k in ("rgb", "depth", "wrist", "state") if k not in f]
        rgb = f.pop("rgb", None)
        depth = f.pop("depth", None)
        hw = rgb.shape[:2] if rgb is not None else (depth.shape if depth is not None else (1, 1))
        if rgb is None:
            rgb = np.zeros(hw + (3,), np.uint8)
        if depth is None:
            depth = np.zeros(hw, np.float32)
        wrist = f.pop("wrist", None)
        if wrist is None:
            wrist = np.zeros(hw + (3,), np.uint8)
        state = f.pop("state", None)
        if state is None:
            state = np.zeros((0,), np.float32)
        ts = f.pop("timestamp", None)
        timestamp = float(ts) if ts is not None else t / self.fps
        rgb_right = f.pop("rgb_right", None)
        camera = self.camera
        if camera is not None and (camera.height, camera.width) != rgb.shape[:2]:
            camera = None
        extras: dict[str, Any] = dict(f)  # action, predicted_actions, timings, ...
        extras["missing"] = missing
        extras["frame_index"] = t
        return Observation(rgb=rgb, depth=depth, wrist=wrist, state=state, camera=camera,
                           rgb_right=rgb_right, timestamp=timestamp, extras=extras)

    def array(self, key: str, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Frames ``[start, stop)`` of one key as a single array ``(T, ...)``; meant for small
        per-frame arrays (state, action, timestamps), works for any key."""
        n = len(self)
        stop = n if stop is None else min(int(stop), n)
        start = max(0, int(start))
        if key not in self.manifest["arrays"]:
            raise KeyError(f"episode {self.path}: no key {key!r} (keys: {self.keys})")
        if stop <= start:
            spec = self.manifest["arrays"][key]
            return np.zeros((0,) + tuple(spec["shape"]), np.dtype(spec["dtype"]))
        return self._read(key, start, stop)

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        for t in range(len(self)):
            yield self.frame(t)

    # -- internals -------------------------------------------------------------------------------

    def _parse_cameras(self) -> dict[str, CameraModel | None]:
        out = {}
        for k, v in (self.manifest.get("cameras") or {}).items():
            try:
                out[k] = CameraModel.from_dict(v) if v is not None else None
            except (ValueError, TypeError) as e:
                raise ManifestError(f"episode {self.path}: camera {k!r} in {MANIFEST} is invalid ({e})") from None
        return out

    def _index(self, t: int) -> int:
        n = len(self)
        ti = int(t)
        if ti < 0:
            ti += n
        if not 0 <= ti < n:
            raise IndexError(f"episode {self.path}: frame {t} out of range (0..{n - 1})"
                             if n else f"episode {self.path}: no frames yet")
        return ti

    def _array(self, key: str, need: int):
        import zarr

        if key not in self.manifest["arrays"]:
            raise KeyError(f"episode {self.path}: no key {key!r} (keys: {self.keys})")
        arr = self._arrays.get(key)
        if arr is None or arr.shape[0] < need:  # metadata cached at open: reopen to see growth
            try:
                arr = zarr.open_array(str(self.path / DATA / key), mode="r")
            except Exception as e:
                raise CorruptChunkError(
                    f"episode {self.path}: array {key!r} cannot be opened ({type(e).__name__}: {e}); "
                    f"frames 0-{len(self) - 1} of {key!r} are unreadable", key, (0, len(self) - 1)) from None
            if arr.shape[0] < need:
                raise CorruptChunkError(
                    f"episode {self.path}: array {key!r} holds {arr.shape[0]} frames but the manifest "
                    f"promises {need}; frames {arr.shape[0]}-{need - 1} of {key!r} are missing",
                    key, (arr.shape[0], need - 1))
            self._arrays[key] = arr
        return arr

    def _chunk_error(self, key: str, c: int, cf: int, why: str) -> CorruptChunkError:
        a, b = c * cf, min((c + 1) * cf, len(self)) - 1
        return CorruptChunkError(f"episode {self.path}: chunk {c} of {key!r} (frames {a}-{b}) is {why}",
                                 key, (a, b))

    def _read(self, key: str, start: int, stop: int) -> np.ndarray:
        arr = self._array(key, stop)
        cf = int(self.manifest["arrays"][key]["chunk_frames"])
        chunks = range(start // cf, (stop - 1) // cf + 1)
        ndim = arr.ndim
        for c in chunks:  # zarr returns the fill value for a missing chunk: treat it as damage
            rel = arr.metadata.encode_chunk_key((c,) + (0,) * (ndim - 1))
            if not (self.path / DATA / key / rel).is_file():
                raise self._chunk_error(key, c, cf, "missing")
        try:
            return np.asarray(arr[start:stop])
        except Exception as e:
            if len(chunks) > 1:  # find the damaged chunk so the error names its frames
                for c in chunks:
                    try:
                        arr[max(start, c * cf):min(stop, (c + 1) * cf)]
                    except Exception as e2:
                        raise self._chunk_error(key, c, cf, f"corrupt ({type(e2).__name__}: {e2})") from None
            raise self._chunk_error(key, chunks[0], cf, f"corrupt ({type(e).__name__}: {e})") from None


def open_episode(path: str | os.PathLike, root: str | os.PathLike | None = None) -> Episode:
    """Open a stored episode for reading (``root``: refuse paths outside it)."""
    return Episode(path, root=root)


# ----------------------------------------------------------------------------------------------
# collections of episodes


def is_episode(path: str | os.PathLike) -> bool:
    """True when ``path`` is a folder holding a manifest.json (readable or not)."""
    return (Path(path) / MANIFEST).is_file()


def list_episodes(root: str | os.PathLike) -> list[Path]:
    """Every episode folder under ``root`` (``root`` itself if it is one), sorted by path.
    Symlinked folders are not followed, so the listing never leaves ``root``."""
    r = Path(root)
    if not r.is_dir():
        raise EpisodeError(f"episode root {r} is not a folder")
    if is_episode(r):
        return [r]
    found = []
    for dirpath, dirnames, filenames in os.walk(r):
        if MANIFEST in filenames:
            found.append(Path(dirpath))
            dirnames[:] = []  # do not descend into an episode's data folder
        else:
            dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
    return sorted(found)


def episode_summary(path_or_episode: str | os.PathLike | Episode) -> dict[str, Any]:
    """One line of ``stereopatch episodes info``: name, frames, fps, task, keys and shapes,
    cameras (calibrated or not), outcome, complete flag; ``error`` when it cannot be read."""
    try:
        ep = path_or_episode if isinstance(path_or_episode, Episode) else Episode(path_or_episode)
    except EpisodeError as e:
        p = Path(path_or_episode)
        return {"name": p.name, "path": str(p), "error": str(e)}
    m = ep.manifest
    out = {
        "name": ep.name, "path": str(ep.path), "frames": len(ep), "fps": ep.fps, "task": ep.task,
        "complete": ep.complete, "calibrated": ep.camera is not None,
        "cameras": {k: (None if c is None else {"width": c.width, "height": c.height})
                    for k, c in ep.cameras.items()},
        "keys": {k: v["shape"] for k, v in m["arrays"].items()},
        "outcome": ep.outcome, "events": len(ep.events()),
    }
    if "interrupted" in m:
        out["interrupted"] = m["interrupted"]
    return out


class EpisodeSet:
    """An ordered set of episodes: every episode under a root folder, or an explicit list.

    ``len(s)``, ``s[i] -> Episode`` (opened on access), iteration, ``s.paths``,
    ``s.total_frames()``, ``s.summaries()``."""

    def __init__(self, root_or_paths: str | os.PathLike | Sequence[str | os.PathLike], *,
                 complete_only: bool = False):
        if isinstance(root_or_paths, (str, os.PathLike)):
            self.root: Path | None = Path(root_or_paths)
            paths = list_episodes(self.root)
        else:
            self.root = None
            paths = [Path(p) for p in root_or_paths]
        if complete_only:
            paths = [p for p in paths if _manifest_complete(p)]
        self.paths: list[Path] = paths

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, i: int) -> Episode:
        return Episode(self.paths[i])

    def __iter__(self) -> Iterator[Episode]:
        for p in self.paths:
            yield Episode(p)

    def total_frames(self) -> int:
        return sum(len(ep) for ep in self)

    def summaries(self) -> list[dict[str, Any]]:
        return [episode_summary(p) for p in self.paths]


def _manifest_complete(p: Path) -> bool:
    try:
        return bool(read_manifest(p).get("complete"))
    except ManifestError:
        return False


# ----------------------------------------------------------------------------------------------
# benchmark


def _bench_frame(rng: np.random.Generator, H: int, W: int, t: int) -> dict[str, np.ndarray]:
    # scene-like content (smooth shading + texture noise), not white noise, so that compression
    # costs what it costs on rendered frames
    yy, xx = np.mgrid[0:H, 0:W]
    base = ((xx + 3 * t) % 256).astype(np.uint8)
    rgb = np.stack([base, (yy % 256).astype(np.uint8), ((xx + yy) // 2 % 256).astype(np.uint8)], -1)
    rgb = (rgb + rng.integers(0, 8, rgb.shape, dtype=np.uint8))
    depth = (1.0 + 0.001 * yy + 0.0005 * xx + 0.002 * rng.standard_normal((H, W))).astype(np.float32)
    wrist = rgb[::2, ::2].copy()
    return {"rgb": rgb, "depth": depth, "wrist": wrist,
            "state": rng.standard_normal(8).astype(np.float32),
            "action": rng.standard_normal(7).astype(np.float32),
            "timestamp": np.float64(t / 30.0)}


def benchmark(tmpdir: str | os.PathLike, frames: int = 60, size: tuple[int, int] = (160, 320),
              flush_every: int = 10, fsync: bool = True) -> dict[str, float]:
    """Write then read one synthetic episode of ``frames`` frames (rgb + depth at ``size`` = (H, W),
    wrist at half size, state, action) in ``tmpdir``. Returns ``write_mb_s`` / ``read_mb_s``
    (uncompressed MB of frame data per second; write includes fsync, read is frame by frame
    through ``Episode.frame``), plus fps, sizes and compression ratio."""
    H, W = size
    rng = np.random.default_rng(0)
    data = [_bench_frame(rng, H, W, t) for t in range(frames)]
    raw = sum(a.nbytes for f in data for a in f.values())
    path = Path(tmpdir) / f"bench_episode_{os.getpid()}_{time.monotonic_ns()}"
    meta = EpisodeMeta(fps=30.0, task="benchmark")
    t0 = time.perf_counter()
    with EpisodeWriter(path, meta, flush_every=flush_every, fsync=fsync) as w:
        for f in data:
            w.append(f)
        w.close({"success": True})
    t_write = time.perf_counter() - t0
    t0 = time.perf_counter()
    ep = open_episode(path)
    nbytes = 0
    for t in range(len(ep)):
        nbytes += sum(a.nbytes for a in ep.frame(t).values())
    t_read = time.perf_counter() - t0
    disk = sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    shutil.rmtree(path, ignore_errors=True)
    mb = raw / 1e6
    return {"write_mb_s": mb / t_write, "read_mb_s": nbytes / 1e6 / t_read,
            "write_fps": frames / t_write, "read_fps": frames / t_read,
            "frames": float(frames), "mb": mb, "compression_ratio": raw / max(disk, 1)}
