"""``stereopatch features``: precompute a policy's frozen encoder features for every frame of episodes.

The features go into the on-disk feature cache (``stereopatch.data.cache``) that training, ``workbench
serve`` and the diagnostics read: after one pass here, none of them runs the frozen encoders on these
frames again. Entries are keyed by the encoders' weights, preprocessing and precision and by each
episode's fingerprint; entries already present are verified (and rebuilt when damaged), stale ones
(an episode re-recorded or appended) are replaced.

:class:`CachedFeatures` is the reading side for frame-by-frame users (the workbench viewer and the
headless diagnostics): it puts the stored features of the frames about to be analysed into a
``FeatureMemo`` attached to the policy's encoders, so that encoding those frames becomes a lookup.
It never runs an encoder and never writes the cache; frames that are not stored are encoded as
usual (and the memo keeps them, so each is encoded at most once).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np


def precompute(policy: Any, episode_paths: Sequence[str | Path], cache_dir: str | None = None, *,
               batch_size: int = 16, progress: bool = True) -> dict[str, Any]:
    """Fill the feature cache for ``policy``'s frozen encoders over every frame of the episodes;
    returns a summary (cache folder, key, episodes, frames, frames encoded, hits, misses, seconds)."""
    from tqdm import tqdm

    from stereopatch.data.cache import FeatureCache
    from stereopatch.data.episode import open_episode

    cache = FeatureCache(cache_dir, policy.perception, batch_size=batch_size, device=policy.device)
    eps = [open_episode(p) for p in episode_paths]
    total = sum(len(e) for e in eps)
    t0 = time.perf_counter()
    encoded = 0
    bar = tqdm(total=total, desc=f"features {policy.cfg.name}", unit="frame", disable=not progress)
    try:
        for ep in eps:
            before = bar.n
            misses = cache.stats["misses"]

            def tick(done: int, n: int, base: int = before) -> None:
                bar.update(base + done - bar.n)

            cache.get(ep, progress=tick)
            if cache.stats["misses"] > misses:
                encoded += len(ep)
            bar.update(before + len(ep) - bar.n)
    finally:
        bar.close()
    encs = {b: getattr(policy.perception, f"{b}_encoder") for b in ("rgb", "depth")}
    return {"policy": policy.cfg.name, "cache_dir": str(cache.root), "perception_key": cache.key,
            "device": str(policy.device),
            "precision": {b: e.precision_used() for b, e in encs.items() if e is not None},
            "episodes": len(eps), "frames": total, "frames_encoded": encoded, **cache.stats,
            "seconds": round(time.perf_counter() - t0, 2)}


class CachedFeatures:
    """Serve ``policy``'s frozen features of recorded frames from the on-disk feature cache.

    ``memo`` (a ``FeatureMemo``; a new one by default) is attached to the policy's frozen encoders;
    :meth:`prime` reads the stored features of given frames of an episode (each read verified
    against its per-frame hash, ``FeatureCache.frame``) and stores them in the memo under the
    frames' raw images, so ``policy.features`` / ``infer`` on those frames run no encoder. Nothing
    is computed or written here. ``stats``: frames served from the cache, frames the cache did not
    hold, and the memo's own hit / miss counts.
    """

    def __init__(self, policy: Any, cache_dir: str | Path | None = None, memo: Any = None):
        from stereopatch.data.cache import FeatureCache
        from stereopatch.encoders.memo import FeatureMemo, attach_memo

        self.policy = policy
        per = policy.perception
        self.encoders = {b: e for b, e in (("rgb", per.rgb_encoder), ("depth", per.depth_encoder)) if e is not None}
        self.memo = memo if memo is not None else FeatureMemo()
        attach_memo(per, self.memo)
        # raw RGB-D control: its "features" are not an encoder's, nothing to serve
        self.cache = FeatureCache(cache_dir, per, device=policy.device) if self.encoders else None
        self.stats = {"frames_from_cache": 0, "frames_not_cached": 0}
        self._done: set[tuple[str, str, int]] = set()

    def prime(self, ep: Any, frames: Iterable[int], observations: Sequence[Any] | None = None) -> int:
        """Put the stored features of ``frames`` of episode ``ep`` into the memo; returns how many
        frames came from the cache. ``observations`` (one per frame, optional) saves re-reading the
        frames' images."""
        import torch

        if self.cache is None:
            return 0
        ep = getattr(ep, "_episode", ep)  # a NamedEpisode: the stored episode underneath
        frames = [int(t) % len(ep) for t in frames]
        obs = list(observations) if observations is not None else [None] * len(frames)
        if len(obs) != len(frames):
            raise ValueError(f"{len(obs)} observations for {len(frames)} frames")
        found = 0
        for t, o in zip(frames, obs):
            key = (str(ep.path), self.cache.key, t)
            if key in self._done and all(self.memo.get(e, self._raw(b, ep, t, o)) is not None
                                         for b, e in self.encoders.items()):
                found += 1
                continue
            f = self.cache.frame(ep, t)
            if f is None or not set(self.encoders) <= set(f):
                self.stats["frames_not_cached"] += 1
                continue
            for b, enc in self.encoders.items():
                self.memo.put(enc, self._raw(b, ep, t, o), torch.from_numpy(f[b]), from_cache=True)
            self._done.add(key)
            self.stats["frames_from_cache"] += 1
            found += 1
        return found

    @staticmethod
    def _raw(branch: str, ep: Any, t: int, obs: Any):
        """The raw input the policy hands the ``branch`` encoder for frame ``t`` (what the memo keys on):
        RGB ``(H, W, 3)`` uint8, depth ``(H, W)`` float32, as ``Policy.to_tensors`` builds them."""
        import torch

        if obs is not None:
            a = obs.rgb if branch == "rgb" else obs.depth
        else:
            a = ep.frame(t, [branch])[branch]
        dtype = np.uint8 if branch == "rgb" else np.float32
        return torch.from_numpy(np.ascontiguousarray(a, dtype=dtype))

    def summary(self) -> dict[str, Any]:
        return {**self.stats, "memo": dict(self.memo.stats),
                "cache_dir": None if self.cache is None else str(self.cache.root)}


def features_cli(policy: str, episodes: tuple[str, ...], device: str = "auto", cache_dir: str | None = None,
                 batch_size: int = 16, threads: int | None = None, quiet: bool = False) -> int:
    """Precompute a policy's frozen encoder features for every frame of the given episodes.

    Training (``stereopatch train``), ``workbench serve`` and the workbench diagnostics then read these
    features instead of running the encoders. Prints one JSON summary line.

    Args:
        policy: the policy checkpoint directory whose encoders to run.
        episodes: episode folder(s) (each an episode or a folder of episodes).
        device: auto, cpu, cuda, cuda:N or mps; on CUDA the ViT encoders run in bfloat16 autocast
            (those features are cached apart from float32 ones).
        cache_dir: feature-cache root (default: $STEREOPATCH_FEATURE_CACHE or ~/.cache/stereopatch/features).
        batch_size: frames per encoder batch.
        threads: torch CPU threads (default: torch's choice).
        quiet: no progress bar.
    """
    import torch

    from stereopatch.checkpoint.store import load_policy
    from stereopatch.data.episode import list_episodes
    from stereopatch.core.device import resolve_device

    dev = resolve_device(device)
    if threads:
        torch.set_num_threads(int(threads))
    paths: list[Path] = []
    for d in episodes:
        found = list_episodes(d)
        if not found:
            raise FileNotFoundError(f"no episodes under {d!r}")
        paths += found
    pol = load_policy(policy, device=dev)
    out = precompute(pol, paths, cache_dir, batch_size=batch_size, progress=not quiet)
    print(json.dumps(out))
    return 0
