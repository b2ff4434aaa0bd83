"""``stereopatch features``: precompute a policy's frozen encoder features for every frame of episodes.

The features go into the on-disk feature cache (``stereopatch.data.cache``) that training, ``workbench
serve`` and the diagnostics read: after one pass here, none of them runs the frozen encoders on these
frames again. Entries are keyed by the encoders' weights, preprocessing and precision and by each
episode's fingerprint; entries already present are verified (and rebuilt when damaged), stale ones
(an episode re-recorded or appended) are replaced.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Sequence


def precompute(policy: Any, episode_paths: Sequence[str | Path], cache_dir: str | None = None, *,
               batch_size: int = 16, progress: bool = True) -> dict[str, Any]:
    """Fill the feature cache for ``policy``'s frozen encoders over every frame of the episodes;
    returns a summary (cache folder, key, episodes, frames, frames encoded, hits, misses, seconds)."""
    from tqdm import tqdm

    from .data.cache import FeatureCache
    from .data.episode import open_episode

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

    from .checkpoint import load_policy
    from .data.episode import list_episodes
    from .device import resolve_device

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
