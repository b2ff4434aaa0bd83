"""Frame features for the workbench: the on-disk feature cache and one in-memory memo.

With real encoders one frame costs up to seconds on a CPU, and the viewer and the diagnostics ask
for the same frames again and again. :class:`SessionFeatures` gives every policy the Session loads
one shared ``FeatureMemo`` (``stereopatch.encoders.memo``: each distinct image goes through a
frozen encoder at most once; policies with the same encoder weights share entries) and, before a
frame is analysed, reads that frame's stored features from the feature cache that ``stereopatch
features`` or training filled (``stereopatch.training.features.CachedFeatures``: verified reads, never a
computation, never a write). Latency profiles run with the memo suspended: they time the real
encoders.

The cache root is ``$STEREOPATCH_FEATURE_CACHE``, else ``~/.cache/stereopatch/features`` (as for
``stereopatch features`` and ``stereopatch train``); ``cache_dir=False`` turns the disk cache off
(the memo stays).
"""

from __future__ import annotations

import contextlib
import threading
from pathlib import Path
from typing import Any, Iterator, Sequence


class SessionFeatures:
    """One memo for every loaded policy, plus a reader of the on-disk cache per policy."""

    def __init__(self, cache_dir: str | Path | None | bool = None, memo_mb: int = 256):
        from stereopatch.encoders.memo import FeatureMemo

        self.cache_dir = cache_dir
        self.memo = FeatureMemo(max_bytes=int(memo_mb) << 20)
        self._readers: dict[int, Any] = {}
        self._lock = threading.Lock()

    def attach(self, policy: Any) -> None:
        """Attach the shared memo (and, unless the disk cache is off, a cache reader) to ``policy``."""
        from stereopatch.encoders.memo import attach_memo
        from stereopatch.training.features import CachedFeatures

        if self.cache_dir is False:
            attach_memo(policy.perception, self.memo)
            return
        reader = CachedFeatures(policy, None if self.cache_dir in (None, True) else self.cache_dir, memo=self.memo)
        with self._lock:
            self._readers[id(policy)] = reader

    def prime(self, policy: Any, episode: Any, frames: Sequence[int], observations: Sequence[Any] | None = None) -> int:
        """Serve ``frames`` of ``episode`` from the disk cache to ``policy``'s encoders (returns how many
        were stored there); a no-op when the disk cache is off or the policy was not attached."""
        with self._lock:
            reader = self._readers.get(id(policy))
        if reader is None:
            return 0
        return reader.prime(episode, frames, observations)

    @contextlib.contextmanager
    def suspended(self) -> Iterator[None]:
        """Run the real encoders inside the block (latency profiles)."""
        with self.memo.suspended():
            yield

    def summary(self) -> dict[str, Any]:
        with self._lock:
            readers = list(self._readers.values())
        served = sum(r.stats["frames_from_cache"] for r in readers)
        absent = sum(r.stats["frames_not_cached"] for r in readers)
        return {"memo_entries": len(self.memo), "memo_mb": round(self.memo.bytes / 2 ** 20, 1),
                "memo_hits": self.memo.stats["hits"], "memo_misses": self.memo.stats["misses"],
                "frames_from_disk_cache": served, "frames_not_in_disk_cache": absent,
                "disk_cache": self.cache_dir is not False}
