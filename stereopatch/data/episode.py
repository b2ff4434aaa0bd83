"""Reading stored episodes (``open_episode``), listing them (``list_episodes``) and episode sets.
The writer is in store.py, which re-exports everything here."""

from __future__ import annotations

import logging
import json
import os
import threading
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from stereopatch.core.types import CameraModel, Observation
from .episode_format import (DATA, EVENTS, MANIFEST, CorruptChunkError, EpisodeError, EpisodeMeta,
                             ManifestError, inside_episode, read_manifest, resolve_in_root)

log = logging.getLogger("stereopatch.data")


class _ChunkCache:
    """Decoded chunks of one-frame reads, shared by every Episode of the process, bounded in bytes.

    An image chunk holds several frames (``chunk_frames``), and zarr decodes (and checks) the whole
    chunk to return one frame; keeping it decoded serves the chunk's other frames without decoding it
    again (the viewer stepping through frames). An entry is keyed by the chunk file's path, inode, size,
    mtime and ctime: a rewritten chunk (zarr writes through a temporary file and a rename; a change in
    place changes mtime and ctime) is another key and is read and checked afresh. A chunk file changed
    less than ``RACY_S`` ago is not kept (file times are coarse: a change in place within the same tick
    could otherwise keep its old key). ``STEREOPATCH_CHUNK_CACHE_MB`` sets the bound (0: off)."""

    RACY_S = 2.0

    def __init__(self, max_bytes: int):
        self.max_bytes = int(max_bytes)
        self.data: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self.bytes = 0
        self.stats = {"hits": 0, "misses": 0}
        self._lock = threading.Lock()

    @staticmethod
    def key(path: Path, st: os.stat_result) -> tuple | None:
        """The entry's key for chunk file ``path`` with stats ``st``; None when it changed too recently."""
        if time.time_ns() - max(st.st_mtime_ns, st.st_ctime_ns) < _ChunkCache.RACY_S * 1e9:
            return None
        return (str(path), st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)

    def get(self, key: tuple | None) -> np.ndarray | None:
        if key is None or self.max_bytes <= 0:
            return None
        with self._lock:
            block = self.data.get(key)
            if block is not None:
                self.data.move_to_end(key)
            self.stats["hits" if block is not None else "misses"] += 1
        return block

    def put(self, key: tuple | None, block: np.ndarray) -> None:
        if key is None or block.nbytes > self.max_bytes:
            return
        block.flags.writeable = False  # served by copies only
        with self._lock:
            old = self.data.pop(key, None)
            self.bytes += block.nbytes - (old.nbytes if old is not None else 0)
            self.data[key] = block
            while self.bytes > self.max_bytes:
                _, b = self.data.popitem(last=False)
                self.bytes -= b.nbytes

    def clear(self) -> None:
        with self._lock:
            self.data.clear()
            self.bytes = 0


CHUNKS = _ChunkCache(int(float(os.environ.get("STEREOPATCH_CHUNK_CACHE_MB", "64")) * 2 ** 20))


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
        inside_episode(self.path, EVENTS)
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
        keys = list(keys if keys is not None else self.keys)
        return self._read_frame(keys, t)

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
            inside_episode(self.path, f"{DATA}/{key}/zarr.json")
            try:
                arr = zarr.open_array(str(self.path / DATA / key), mode="r")
            except Exception as e:
                raise CorruptChunkError(
                    f"episode {self.path}: array {key!r} cannot be opened ({type(e).__name__}: {e}); "
                    f"frames 0-{len(self) - 1} of {key!r} are unreadable", key, (0, len(self) - 1)) from None
            self._check_layout(key, arr)
            if arr.shape[0] < need:
                raise CorruptChunkError(
                    f"episode {self.path}: array {key!r} holds {arr.shape[0]} frames but the manifest "
                    f"promises {need}; frames {arr.shape[0]}-{need - 1} of {key!r} are missing",
                    key, (arr.shape[0], need - 1))
            self._arrays[key] = arr
        return arr

    def _check_layout(self, key: str, arr: Any) -> None:
        """The stored array has the frame shape, dtype and chunking its manifest spec names."""
        spec = self.manifest["arrays"][key]
        want = (tuple(spec["shape"]), np.dtype(spec["dtype"]), (int(spec["chunk_frames"]),) + tuple(spec["shape"]))
        got = (tuple(arr.shape[1:]), np.dtype(arr.dtype), tuple(arr.chunks))
        if got != want:
            raise CorruptChunkError(
                f"episode {self.path}: array {key!r} is stored as frames {got[0]} {got[1]} in chunks {got[2]}, but "
                f"{MANIFEST} says {want[0]} {want[1]} in chunks {want[2]}; frames 0-{len(self) - 1} of {key!r} "
                f"cannot be trusted", key, (0, max(len(self) - 1, 0)))

    def _chunk_error(self, key: str, c: int, cf: int, why: str) -> CorruptChunkError:
        a, b = c * cf, min((c + 1) * cf, len(self)) - 1
        return CorruptChunkError(f"episode {self.path}: chunk {c} of {key!r} (frames {a}-{b}) is {why}",
                                 key, (a, b))

    def _check_chunks(self, key: str, arr, start: int, stop: int) -> range:
        cf = int(self.manifest["arrays"][key]["chunk_frames"])
        chunks = range(start // cf, (stop - 1) // cf + 1)
        for c in chunks:  # zarr returns the fill value for a missing chunk: treat it as damage
            self._chunk_file(key, arr, c, cf)
        return chunks

    def _chunk_file(self, key: str, arr, c: int, cf: int) -> Path:
        """Chunk ``c``'s file of array ``key`` (symlinks may not lead out; CorruptChunkError when missing)."""
        rel = arr.metadata.encode_chunk_key((c,) + (0,) * (arr.ndim - 1))
        p = inside_episode(self.path, f"{DATA}/{key}/{rel}")
        if not p.is_file():
            raise self._chunk_error(key, c, cf, "missing")
        return p

    def _read_frame(self, keys: list[str], t: int) -> dict[str, np.ndarray]:
        """Frame ``t`` of ``keys``: each from its decoded chunk in ``CHUNKS`` when kept there, else its
        whole chunk read (and checked) as ``_read_many`` reads, kept, and the frame copied out."""
        out: dict[str, np.ndarray] = {}
        todo: dict[str, tuple] = {}  # key -> (cache key, first frame, stop)
        for k in keys:
            arr = self._array(k, t + 1)
            cf = int(self.manifest["arrays"][k]["chunk_frames"])
            c = t // cf
            path = self._chunk_file(k, arr, c, cf)
            ck = CHUNKS.key(path, path.stat()) if CHUNKS.max_bytes > 0 else None
            block = CHUNKS.get(ck)
            if block is not None and block.shape[0] > t - c * cf:
                out[k] = block[t - c * cf].copy()
            else:
                todo[k] = (ck, c * cf, min((c + 1) * cf, int(arr.shape[0])))
        if todo:
            for k, block in self._read_many({k: v[1:] for k, v in todo.items()}).items():
                CHUNKS.put(todo[k][0], block)
                out[k] = block[t - todo[k][1]].copy()
        return {k: out[k] for k in keys}

    def _read_many(self, ranges: dict[str, tuple[int, int]]) -> dict[str, np.ndarray]:
        """Several keys at once, frames ``[start, stop)`` of each: one round trip through zarr's event
        loop for all of them."""
        keys = list(ranges)
        arrays = {k: self._array(k, b) for k, (_, b) in ranges.items()}
        for k, arr in arrays.items():
            self._check_chunks(k, arr, *ranges[k])
        if len(keys) > 1:
            try:
                import asyncio

                from zarr.core.sync import sync

                async def gather():
                    return await asyncio.gather(*(a.async_array.getitem(slice(*ranges[k]))
                                                  for k, a in arrays.items()))

                return {k: np.asarray(v) for k, v in zip(keys, sync(gather()))}
            except Exception as e:  # read key by key below, so that an error names its key and frames
                log.debug("episode %s: batched read failed (%s); reading key by key", self.path, e)
        return {k: self._read(k, *ranges[k]) for k in keys}

    def _read(self, key: str, start: int, stop: int) -> np.ndarray:
        arr = self._array(key, stop)
        cf = int(self.manifest["arrays"][key]["chunk_frames"])
        chunks = self._check_chunks(key, arr, start, stop)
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
