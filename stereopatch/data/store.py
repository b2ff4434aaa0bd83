"""Native episode store: one folder per episode, zarr v3 arrays + a JSON manifest (docs/data.md).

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

Reading validates: ``read_manifest`` checks every manifest field (types, ``frames >= 0``,
``fps > 0``, each array's numeric dtype, shape and ``chunk_frames >= 1``; ManifestError names the
field), an array whose stored layout differs from its manifest spec is a CorruptChunkError, and
every file an episode reads (manifest, events, array metadata, each chunk) must resolve inside the
episode folder (PathEscapeError otherwise: a symlinked array or chunk cannot lead out). All store
errors are ``validation.DataError``s.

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
import os
import shutil
import socket
import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .episode import (Episode, EpisodeSet, episode_summary, is_episode, list_episodes,  # noqa: F401
                      open_episode)
from .episode_format import (DATA, DEFAULT_UNITS, EVENTS, IMAGE_KEYS, MANIFEST,  # noqa: F401
                             SCHEMA, SCHEMA_VERSION, VECTOR_KEYS, CorruptChunkError, EpisodeError,
                             EpisodeMeta, FrameError, ManifestError, PathEscapeError, _atomic_write_json,
                             _check_key, _chunk_frames, _coerce, _fsync_path, _json_fields, _now,
                             normalize_outcome, read_manifest, resolve_in_root)

__all__ = [
    "EpisodeWriter", "EpisodeMeta", "Episode", "EpisodeSet", "open_episode", "list_episodes",
    "is_episode", "episode_summary", "read_manifest", "normalize_outcome", "resolve_in_root",
    "benchmark", "EpisodeError", "ManifestError", "CorruptChunkError", "FrameError",
    "PathEscapeError", "SCHEMA", "SCHEMA_VERSION", "IMAGE_KEYS", "VECTOR_KEYS", "DEFAULT_UNITS",
]


_POOL = None


def _sync_pool():
    global _POOL
    if _POOL is None:
        from concurrent.futures import ThreadPoolExecutor

        _POOL = ThreadPoolExecutor(max_workers=8, thread_name_prefix="episode-fsync")
    return _POOL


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
        blocks = {key: np.stack([f[key] for f in self._buffer]) for key in self._arrays}
        self._write_blocks(blocks, n0, n1)
        touched: list[Path] = []
        for key in self._arrays:
            if self.fsync:
                cf = self._spec[key]["chunk_frames"]
                for c in range(n0 // cf, (n1 - 1) // cf + 1):
                    touched.append(self._chunk_path(key, c))
                touched.append(self.path / DATA / key / "zarr.json")
        if self.fsync:  # in parallel: the filesystem batches concurrent syncs (~2.5x faster here)
            pool = _sync_pool()
            list(pool.map(_fsync_path, touched))
            list(pool.map(lambda d: _fsync_path(d, directory=True), {p.parent for p in touched}))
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
        rec = {"step": int(step), "kind": kind, "time": _now(), "data": _json_fields(dict(data or {}), "event data")}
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
                # flat chunk names (c.<t>.0.0.0): one folder per array, so one folder fsync per flush
                chunk_key_encoding={"name": "default", "separator": "."},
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

    def _write_blocks(self, blocks: dict[str, np.ndarray], n0: int, n1: int) -> None:
        """Grow every array to ``n1`` frames and write frames ``[n0, n1)``, all keys concurrently
        on zarr's event loop (sequentially if that path is unavailable)."""
        arrays = self._arrays
        try:
            import asyncio

            from zarr.core.sync import sync
        except ImportError:
            sync = None
        if sync is not None:
            async def one(a, block):
                await a.async_array.resize((n1,) + tuple(a.shape[1:]))
                await a.async_array.setitem(slice(n0, n1), block)

            async def all_keys():
                await asyncio.gather(*(one(arrays[k], b) for k, b in blocks.items()))

            sync(all_keys())
            return
        for key, block in blocks.items():
            arrays[key].resize((n1,) + tuple(arrays[key].shape[1:]))
            arrays[key][n0:n1] = block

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
