"""Frozen-feature cache: encoder patch tokens computed once per (episode, encoder, grid, preprocessing).

Because the encoders are frozen, ``Perception.features`` is a pure function of the images; training
then touches only projections, fusion and head (docs/data.md), and the workbench reads a frame's
features instead of running the encoders again. One cache serves all three (``stereopatch features``
fills it ahead of time). Layout::

    <root>/<perception key>/<episode name>-<episode fingerprint>.safetensors

- the *perception key* hashes everything the features depend on: the variant's frozen parts, the
  grid, and per encoder its config, a hash of its weights (``encoder_key``), its preprocessing
  (class, version, input size, constants: ``FrozenEncoder.preprocess_signature``), the precision its
  features are computed in on the device at hand (float32, or bfloat16/float16 under CUDA autocast),
  plus ``CACHE_VERSION`` (bump it whenever preprocessing code changes meaning without changing a
  signature, or the file layout changes). A changed weight file or preprocessing is another key:
  the old entries are never read for it;
- the *episode fingerprint* hashes the episode's manifest bytes and the size and mtime of every
  data file, so a re-recorded or appended episode gets a new entry and is never served stale; the
  entries of earlier versions of the same episode are deleted when the new one is written; it is
  memoised per Episode object and recomputed whenever the manifest's bytes or the stats of the
  manifest, events file or folders change (every frame write republishes the manifest);
- each file stores per-key ``(T, N_p, C)`` float32 features and, in its metadata, the SHA-256 of
  every frame of every tensor. Every read is verified: a whole-episode read checks every frame, a
  one-frame read (the workbench) checks that frame. A file that fails to load, or whose content
  differs from its hashes, is reported, deleted and rebuilt (whole-episode reads) or ignored
  (frame reads), never used.

The default root is ``$STEREOPATCH_FEATURE_CACHE``, else ``$XDG_CACHE_HOME/stereopatch/features``
(``~/.cache/stereopatch/features``): content-addressed, so one root serves every run and every
dataset.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
import warnings
import weakref
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from stereopatch.core.config import to_dict
from .episode import Episode

CACHE_VERSION = 2
PREPROCESS_VERSION = CACHE_VERSION  # the name earlier code used


def default_cache_dir() -> Path:
    """``$STEREOPATCH_FEATURE_CACHE``, else ``$XDG_CACHE_HOME/stereopatch/features`` (``~/.cache/...``)."""
    env = os.environ.get("STEREOPATCH_FEATURE_CACHE")
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "stereopatch" / "features"


def _sha(b) -> str:
    """SHA-256 of a bytes-like object (a C-contiguous array's buffer is hashed in place, not copied)."""
    return hashlib.sha256(b).hexdigest()


def _frame_hashes(a: np.ndarray) -> list[str]:
    a = np.ascontiguousarray(a)
    return [_sha(a[t]) for t in range(a.shape[0])]


_DTYPES = {"F32": np.float32, "F16": np.float16, "F64": np.float64}


def _tensor_layout(path: Path) -> tuple[int, dict[str, tuple[np.dtype, tuple[int, ...], int]]]:
    """Where each tensor's bytes lie in a safetensors file (its documented layout: an 8-byte little-endian
    header length, the JSON header, then the data): ``(data start, {key: (dtype, shape, begin)})``,
    checked against the file's size (ValueError when the header does not describe the file)."""
    with open(path, "rb") as fh:
        n = int.from_bytes(fh.read(8), "little")
        size = os.fstat(fh.fileno()).st_size
        if not 0 < n <= size - 8:
            raise ValueError(f"header length {n} does not fit the file's {size} bytes")
        head = json.loads(fh.read(n))
    start, out = 8 + n, {}
    for k, v in head.items():
        if k == "__metadata__":
            continue
        dt = _DTYPES.get(v.get("dtype"))
        shape = tuple(int(x) for x in v["shape"])
        begin, end = (int(x) for x in v["data_offsets"])
        if dt is None or len(shape) < 1 or end - begin != int(np.prod(shape)) * np.dtype(dt).itemsize \
                or not 0 <= begin <= end <= size - start:
            raise ValueError(f"tensor {k}: {v} does not describe a readable array")
        out[k] = (np.dtype(dt), shape, begin)
    return start, out


# ----------------------------------------------------------------------------------------------
# keys


def encoder_key(enc: Any) -> str:
    """Hash of one frozen encoder's identity: class, config, architecture spec, every weight tensor and
    the preprocessing signature. Computed once per encoder object (encoders are frozen)."""
    k = enc.__dict__.get("_encoder_key")
    if k is not None:
        return k
    h = hashlib.sha256()
    cfg = getattr(enc, "cfg", None)
    ident = {"class": type(enc).__name__, "grid": list(enc.grid), "out_dim": int(enc.out_dim),
             "config": to_dict(cfg) if cfg is not None else None,
             "spec": repr(getattr(enc, "spec", None)), "preprocess": enc.preprocess_signature()}
    ident["config"] and ident["config"].pop("path", None)  # where the weights live is not what they are
    h.update(json.dumps(ident, sort_keys=True).encode())
    for name, t in sorted(enc.state_dict().items()):
        h.update(name.encode())
        h.update(str(t.dtype).encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    k = h.hexdigest()[:24]
    enc.__dict__["_encoder_key"] = k
    return k


def _frozen_parts(perception) -> list[str]:
    parts = []
    if perception.rgb_encoder is not None:
        parts.append("rgb")
    if perception.depth_encoder is not None:
        parts.append("depth")
    if perception.raw is not None:
        parts.append("raw")
    return parts


def perception_key(perception, device: torch.device | str | None = None) -> str:
    """Hash of everything ``perception.features`` depends on (see module docstring), for features
    computed on ``device`` (default: where the encoders are)."""
    dev = None if device is None else torch.device(device)
    ident: dict[str, Any] = {"version": CACHE_VERSION, "variant_frozen": sorted(_frozen_parts(perception)),
                             "grid": list(perception.grid)}
    for branch, enc in (("rgb", perception.rgb_encoder), ("depth", perception.depth_encoder)):
        if enc is not None:
            ident[branch] = {"encoder": encoder_key(enc), "precision": enc.precision_used(dev)}
    if perception.raw is not None:
        ident["raw"] = {"cell": perception.raw.cell, "depth_scale": perception.raw.depth_scale}
    return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:20]


# episode object -> (stamp, fingerprint); weak keys: an entry lives as long as its Episode
_FINGERPRINTS: "weakref.WeakKeyDictionary[Any, tuple[tuple, str]]" = weakref.WeakKeyDictionary()
_FINGERPRINTS_LOCK = threading.Lock()


def _stat_stamp(p: Path) -> tuple:
    try:
        st = p.stat()
    except FileNotFoundError:
        return ()
    return (st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)


def _fingerprint_stamp(root: Path) -> tuple:
    """What the memoised fingerprint is checked against on every call (tens of microseconds, not a walk
    of every data file): the manifest's bytes and the stats of the manifest, the events file and the
    episode's folders. Every write of frame data (``EpisodeWriter.flush``) republishes the manifest
    with its new frame count, and a re-recorded or overwritten episode is a new manifest file."""
    data = root / "data"
    dirs = [root, data]
    try:
        dirs += sorted(e.path for e in os.scandir(data) if e.is_dir())
    except FileNotFoundError:
        pass
    return (str(root), (root / "manifest.json").read_bytes(), _stat_stamp(root / "manifest.json"),
            _stat_stamp(root / "events.jsonl"), tuple(_stat_stamp(Path(d)) for d in dirs))


def episode_fingerprint(ep: Episode) -> str:
    """Hash of the episode's manifest bytes and the (path, size, mtime) of all its files.

    Memoised per episode object (reading one cached frame must not walk every data file of the
    episode): the memo is kept while the object lives and reused only while the manifest's bytes and
    the stats of the manifest, events file and folders are unchanged (``_fingerprint_stamp``);
    otherwise it is computed afresh."""
    root = Path(ep.path)
    stamp = _fingerprint_stamp(root)
    with _FINGERPRINTS_LOCK:
        try:
            hit = _FINGERPRINTS.get(ep)
        except TypeError:  # not weak-referenceable: compute every time
            hit = None
    if hit is not None and hit[0] == stamp:
        return hit[1]
    fp = _episode_fingerprint_fresh(root)
    with _FINGERPRINTS_LOCK:
        try:
            _FINGERPRINTS[ep] = (stamp, fp)
        except TypeError:
            pass
    return fp


def _episode_fingerprint_fresh(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            st = p.stat()
            h.update(f"{p.relative_to(root)}:{st.st_size}:{st.st_mtime_ns}\n".encode())
    h.update((root / "manifest.json").read_bytes())
    return h.hexdigest()[:16]


# ----------------------------------------------------------------------------------------------
# the cache


class FeatureCache:
    """Per-episode frozen features of one Perception, computed on first use and kept on disk.

    ``get(ep)`` returns ``{"rgb": (T, N_p, C_R), "depth": (T, N_p, C_D)}`` (the keys
    ``perception.features`` produces) as float32 numpy arrays, computing and storing them when absent;
    ``frame(ep, t)`` returns one frame's ``{key: (N_p, C)}`` from a stored file, or None (it never
    computes). ``progress(done, total)`` is called while an episode is encoded.
    """

    def __init__(self, root: str | os.PathLike | None, perception, batch_size: int = 32, progress: bool = False,
                 device: torch.device | str | None = None):
        self.perception = perception
        self.key = perception_key(perception, device)
        self.root = Path(root) if root is not None else default_cache_dir()
        self.dir = self.root / self.key
        self.batch_size = int(batch_size)
        self.progress = progress
        self.stats = {"hits": 0, "misses": 0, "rebuilt_corrupt": 0, "stale_removed": 0}
        self._meta: dict[tuple[str, int, int], dict[str, Any]] = {}  # parsed headers by (path, size, mtime)
        self._lock = threading.Lock()

    def path_for(self, ep: Episode) -> Path:
        return self.dir / f"{ep.name}-{episode_fingerprint(ep)}.safetensors"

    def has(self, ep: Episode) -> bool:
        """Whether a stored file exists for the episode as it is now (not verified)."""
        return self.path_for(ep).is_file()

    # -- whole episodes --------------------------------------------------------------------------
    def get(self, ep: Episode, progress: Callable[[int, int], None] | None = None) -> dict[str, np.ndarray]:
        path = self.path_for(ep)
        if path.exists():
            feats = self._load(path, ep)
            if feats is not None:
                self.stats["hits"] += 1
                return feats
            self.stats["rebuilt_corrupt"] += 1
        self.stats["misses"] += 1
        feats = compute_episode_features(self.perception, ep, self.batch_size, progress=progress)
        self._save(path, feats, ep)
        return feats

    def _header(self, path: Path) -> dict[str, Any]:
        st = path.stat()
        mk = (str(path), st.st_size, st.st_mtime_ns)
        with self._lock:
            hit = self._meta.get(mk)
        if hit is not None:
            return hit
        from safetensors import safe_open

        with safe_open(str(path), framework="numpy") as f:  # safetensors checks the header
            meta = dict(f.metadata() or {})
            keys = list(f.keys())
        start, layout = _tensor_layout(path)
        if set(layout) != set(keys):
            raise ValueError(f"the header lists {sorted(layout)}, safetensors reads {sorted(keys)}")
        hdr = {"frames": int(meta.get("frames", -1)), "keys": keys, "data_start": start, "layout": layout,
               "frame_sha256": json.loads(meta.get("frame_sha256", "{}")), "perception_key": meta.get("perception_key")}
        with self._lock:
            self._meta[mk] = hdr
        return hdr

    def _load(self, path: Path, ep: Episode) -> dict[str, np.ndarray] | None:
        from safetensors import safe_open

        try:
            hdr = self._header(path)
            with safe_open(str(path), framework="numpy") as f:
                feats = {k: f.get_tensor(k) for k in f.keys()}
            hashes = hdr["frame_sha256"]
            if set(hashes) != set(feats):
                raise ValueError(f"hashes recorded for {sorted(hashes)}, tensors stored for {sorted(feats)}")
            if hdr["perception_key"] != self.key:
                raise ValueError(f"written for perception key {hdr['perception_key']}, not {self.key}")
            for k, v in feats.items():
                if v.shape[0] != len(ep) or len(hashes[k]) != len(ep):
                    raise ValueError(f"{k}: {v.shape[0]} frames stored, the episode has {len(ep)}")
                bad = [t for t, hx in enumerate(_frame_hashes(v)) if hx != hashes[k][t]]
                if bad:
                    raise ValueError(f"content hash mismatch for {k} at frames {bad[:5]}")
        except Exception as e:  # noqa: BLE001 - any damage means: rebuild, never use
            warnings.warn(f"feature cache file {path} is corrupt ({e}); rebuilding it", stacklevel=3)
            path.unlink(missing_ok=True)
            return None
        return feats

    def _save(self, path: Path, feats: dict[str, np.ndarray], ep: Episode) -> None:
        from safetensors.numpy import save_file

        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {"frame_sha256": json.dumps({k: _frame_hashes(v) for k, v in feats.items()}),
                "episode": str(Path(ep.path).resolve()), "frames": str(len(ep)), "perception_key": self.key,
                "cache_version": str(CACHE_VERSION)}
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        save_file({k: np.ascontiguousarray(v) for k, v in feats.items()}, str(tmp), metadata=meta)
        os.replace(tmp, path)
        self._remove_stale(path, ep)

    def _remove_stale(self, current: Path, ep: Episode) -> None:
        """Delete this episode's entries for earlier fingerprints (same episode folder)."""
        from safetensors import safe_open

        here = str(Path(ep.path).resolve())
        for p in self.dir.glob(f"{ep.name}-*.safetensors"):
            if p == current:
                continue
            try:
                with safe_open(str(p), framework="numpy") as f:
                    same = (f.metadata() or {}).get("episode") == here
            except Exception:  # noqa: BLE001 - unreadable: not ours to judge, leave it
                continue
            if same:
                p.unlink(missing_ok=True)
                self.stats["stale_removed"] += 1

    # -- one frame (the workbench) ---------------------------------------------------------------
    def frame(self, ep: Episode, t: int) -> dict[str, np.ndarray] | None:
        """Frame ``t``'s stored features ``{key: (N_p, C)}`` (verified against its hashes), or None when
        the episode has no stored file (or it does not verify: a warning says so). Never computes."""
        path = self.path_for(ep)
        if not path.is_file():
            return None
        t = int(t)
        try:
            hdr = self._header(path)
            if hdr["perception_key"] != self.key or hdr["frames"] != len(ep):
                raise ValueError("written for another perception or another length of the episode")
            if not 0 <= t < hdr["frames"]:
                raise ValueError(f"frame {t} is outside the file's {hdr['frames']} frames")
            out = {}
            with open(path, "rb", buffering=0) as fh:  # the frame's bytes only, read once, into their array
                for k in hdr["keys"]:
                    dt, shape, begin = hdr["layout"][k]
                    if shape[0] != hdr["frames"]:
                        raise ValueError(f"{k}: {shape[0]} frames stored, the header says {hdr['frames']}")
                    a = np.empty(shape[1:], dt)
                    got = os.preadv(fh.fileno(), [memoryview(a).cast("B")], hdr["data_start"] + begin + t * a.nbytes)
                    if got != a.nbytes:
                        raise ValueError(f"{k}: frame {t} is cut short ({got} of {a.nbytes} bytes)")
                    if _sha(a) != hdr["frame_sha256"][k][t]:
                        raise ValueError(f"content hash mismatch for {k} at frame {t}")
                    out[k] = a
            return out
        except Exception as e:  # noqa: BLE001 - never serve damaged features
            warnings.warn(f"feature cache file {path} cannot serve frame {t} ({e}); encoding the frame instead",
                          stacklevel=2)
            return None


@torch.no_grad()
def compute_episode_features(perception, ep: Episode, batch_size: int = 32,
                             progress: Callable[[int, int], None] | None = None) -> dict[str, np.ndarray]:
    """Run the frozen part of ``perception`` over every frame of ``ep`` -> per-key ``(T, N_p, C)``
    float32, on the device the encoders are on. ``progress(done, total)`` after every batch."""
    out: dict[str, list[np.ndarray]] = {}
    p = next(iter(perception.parameters()), None)
    dev = p.device if p is not None else torch.device("cpu")
    for s in range(0, len(ep), batch_size):
        e = min(len(ep), s + batch_size)
        rgb = torch.from_numpy(np.ascontiguousarray(ep.array("rgb", s, e))).to(dev)
        depth = torch.from_numpy(np.ascontiguousarray(ep.array("depth", s, e)).astype(np.float32)).to(dev)
        for k, v in perception.features(rgb, depth).items():
            out.setdefault(k, []).append(v.float().cpu().numpy())
        if progress is not None:
            progress(e, len(ep))
    return {k: np.concatenate(v, axis=0) for k, v in out.items()}
