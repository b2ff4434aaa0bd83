"""Frozen-feature cache: encoder patch tokens computed once per (dataset, encoder, grid, preprocessing).

Because the encoders are frozen, ``Perception.features`` is a pure function of the images; training
then touches only projections, fusion and head (docs/data.md). Layout::

    <root>/<perception key>/<episode name>-<episode fingerprint>.safetensors

- the *perception key* hashes everything the features depend on: the variant's frozen parts,
  encoder configs, a hash of every frozen encoder weight, the grid, and ``PREPROCESS_VERSION``
  (bump it whenever preprocessing code changes meaning);
- the *episode fingerprint* hashes the episode's manifest bytes and the size and mtime of every
  data file, so a re-recorded or appended episode gets a new entry and is never served stale;
- each file stores per-key ``(T, N_p, C)`` float32 features and, in its metadata, the SHA-256 of
  every tensor; a file that fails to load or whose content hash differs is reported, deleted and
  rebuilt, never used.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..config import to_dict
from .episode import Episode

PREPROCESS_VERSION = 1


def _sha(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()


def perception_key(perception) -> str:
    """Hash of everything ``perception.features`` depends on (see module docstring)."""
    h = hashlib.sha256()
    ident: dict[str, Any] = {"version": PREPROCESS_VERSION, "variant_frozen": sorted(_frozen_parts(perception)),
                             "grid": list(perception.grid)}
    cfg = perception.cfg
    if perception.rgb_encoder is not None:
        ident["rgb"] = to_dict(cfg.rgb)
    if perception.depth_encoder is not None:
        ident["depth"] = to_dict(cfg.depth)
    if perception.raw is not None:
        ident["raw"] = {"cell": perception.raw.cell, "depth_scale": perception.raw.depth_scale}
    h.update(json.dumps(ident, sort_keys=True).encode())
    for enc in (perception.rgb_encoder, perception.depth_encoder):
        if enc is None:
            continue
        for name, t in sorted(enc.state_dict().items()):
            h.update(name.encode())
            h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:20]


def _frozen_parts(perception) -> list[str]:
    parts = []
    if perception.rgb_encoder is not None:
        parts.append("rgb")
    if perception.depth_encoder is not None:
        parts.append("depth")
    if perception.raw is not None:
        parts.append("raw")
    return parts


def episode_fingerprint(ep: Episode) -> str:
    """Hash of the episode's manifest bytes and the (path, size, mtime) of all its files."""
    h = hashlib.sha256()
    root = Path(ep.path)
    for p in sorted(root.rglob("*")):
        if p.is_file():
            st = p.stat()
            h.update(f"{p.relative_to(root)}:{st.st_size}:{st.st_mtime_ns}\n".encode())
    h.update((root / "manifest.json").read_bytes())
    return h.hexdigest()[:16]


class FeatureCache:
    """Per-episode frozen features of one Perception, computed on first use and kept on disk.

    ``get(ep)`` returns ``{"rgb": (T, N_p, C_R), "depth": (T, N_p, C_D)}`` (the keys
    ``perception.features`` produces) as float32 numpy arrays.
    """

    def __init__(self, root: str | os.PathLike, perception, batch_size: int = 32, progress: bool = False):
        self.perception = perception
        self.key = perception_key(perception)
        self.dir = Path(root) / self.key
        self.batch_size = int(batch_size)
        self.progress = progress
        self.stats = {"hits": 0, "misses": 0, "rebuilt_corrupt": 0}

    def path_for(self, ep: Episode) -> Path:
        return self.dir / f"{ep.name}-{episode_fingerprint(ep)}.safetensors"

    def get(self, ep: Episode) -> dict[str, np.ndarray]:
        path = self.path_for(ep)
        if path.exists():
            feats = self._load(path, ep)
            if feats is not None:
                self.stats["hits"] += 1
                return feats
            self.stats["rebuilt_corrupt"] += 1
        self.stats["misses"] += 1
        feats = compute_episode_features(self.perception, ep, self.batch_size)
        self._save(path, feats, ep)
        return feats

    def _load(self, path: Path, ep: Episode) -> dict[str, np.ndarray] | None:
        from safetensors import safe_open

        try:
            with safe_open(str(path), framework="numpy") as f:
                meta = f.metadata() or {}
                feats = {k: f.get_tensor(k) for k in f.keys()}
            hashes = json.loads(meta.get("sha256", "{}"))
            bad = [k for k, v in feats.items() if _sha(np.ascontiguousarray(v).tobytes()) != hashes.get(k)]
            if bad or set(hashes) != set(feats):
                raise ValueError(f"content hash mismatch for {bad or sorted(set(hashes) ^ set(feats))}")
            if any(v.shape[0] != len(ep) for v in feats.values()):
                raise ValueError("frame count differs from the episode")
        except Exception as e:  # noqa: BLE001 - any damage means: rebuild, never use
            warnings.warn(f"feature cache file {path} is corrupt ({e}); rebuilding it", stacklevel=2)
            path.unlink(missing_ok=True)
            return None
        return feats

    def _save(self, path: Path, feats: dict[str, np.ndarray], ep: Episode) -> None:
        from safetensors.numpy import save_file

        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {"sha256": json.dumps({k: _sha(np.ascontiguousarray(v).tobytes()) for k, v in feats.items()}),
                "episode": str(ep.path), "frames": str(len(ep)), "perception_key": self.key}
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        save_file({k: np.ascontiguousarray(v) for k, v in feats.items()}, str(tmp), metadata=meta)
        os.replace(tmp, path)


@torch.no_grad()
def compute_episode_features(perception, ep: Episode, batch_size: int = 32) -> dict[str, np.ndarray]:
    """Run the frozen part of ``perception`` over every frame of ``ep`` -> per-key ``(T, N_p, C)``."""
    out: dict[str, list[np.ndarray]] = {}
    for s in range(0, len(ep), batch_size):
        e = min(len(ep), s + batch_size)
        rgb = torch.from_numpy(np.ascontiguousarray(ep.array("rgb", s, e)))
        depth = torch.from_numpy(np.ascontiguousarray(ep.array("depth", s, e)).astype(np.float32))
        for k, v in perception.features(rgb, depth).items():
            out.setdefault(k, []).append(v.float().numpy())
    return {k: np.concatenate(v, axis=0) for k, v in out.items()}
