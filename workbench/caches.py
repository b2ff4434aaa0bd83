"""The Session's byte-bounded caches: an LRU sized by what each value keeps alive, and the budget's shares.

Every cache of a :class:`~workbench.session.Session` is a :class:`LRU` (byte-bounded, some also
count-bounded); they share one budget (``cache_mb``: analyses 1/2, observations 1/4, encoder
features 3/16, other results 1/16; :data:`CACHE_SHARES`), each value sized by :func:`nbytes` (the
buffers it keeps alive). The Session holds the caches; this module only defines them.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any, Callable

import numpy as np

__all__ = ["LRU", "MISC_ENTRIES", "DEFAULT_CACHE_MB", "CACHE_SHARES", "nbytes", "obs_bytes", "analysis_bytes"]


MISC_ENTRIES = 256  # timelines, profiles, swaps, probe results kept at most (besides their byte share)
DEFAULT_CACHE_MB = 1024
# how the cache budget (``Session(cache_mb=...)``, ``serve --cache-mb``) is shared out; every cache is
# byte-bounded and /api/health reports each (docs/app.md, "Memory")
CACHE_SHARES = {"analysis": 8, "observations": 4, "features": 3, "results": 1}  # sixteenths


class LRU:
    """A byte-bounded LRU of computed values (``size(value)`` bytes each; at most ``max_entries``)."""

    def __init__(self, max_bytes: int, size: Callable[[Any], int], max_entries: int | None = None):
        self.max_bytes, self.size, self.max_entries = int(max_bytes), size, max_entries
        self.data: OrderedDict[Any, tuple[Any, int]] = OrderedDict()
        self.bytes = 0
        self.evictions = 0

    def get(self, key: Any) -> Any:
        hit = self.data.get(key)
        if hit is None:
            return None
        self.data.move_to_end(key)
        return hit[0]

    def put(self, key: Any, value: Any) -> None:
        n = int(self.size(value))
        old = self.data.pop(key, None)
        if old is not None:
            self.bytes -= old[1]
        self.data[key] = (value, n)
        self.bytes += n
        while len(self.data) > 1 and (self.bytes > self.max_bytes or
                                      (self.max_entries is not None and len(self.data) > self.max_entries)):
            _, (_, m) = self.data.popitem(last=False)
            self.bytes -= m
            self.evictions += 1

    def pop(self, key: Any) -> None:
        old = self.data.pop(key, None)
        if old is not None:
            self.bytes -= old[1]

    def clear(self) -> None:
        self.data.clear()
        self.bytes = 0

    def __len__(self) -> int:
        return len(self.data)

    def info(self) -> dict[str, Any]:
        out = {"entries": len(self.data), "mb": round(self.bytes / 2 ** 20, 1),
               "max_mb": round(self.max_bytes / 2 ** 20, 1), "evictions": self.evictions}
        if self.max_entries is not None:
            out["max_entries"] = self.max_entries
        return out


def nbytes(value: Any) -> int:
    """Memory held by ``value``: the buffers of every numpy array and torch tensor reachable from it
    (through dataclasses, objects, dicts, lists, tuples; each buffer counted once, a view counts its
    whole base buffer: that is what stays alive), plus strings and bytes and 64 bytes per object."""
    seen: set[Any] = set()
    total = 0
    stack = [value]
    while stack and len(seen) < 1_000_000:  # a bound on the walk, never reached by cached values
        o = stack.pop()
        if o is None or isinstance(o, (bool, int, float, complex)) or id(o) in seen:
            continue
        seen.add(id(o))
        if isinstance(o, np.ndarray):
            root = o
            while isinstance(root.base, np.ndarray):
                root = root.base
            if root is not o:
                if id(root) in seen:
                    continue
                seen.add(id(root))
            total += int(root.nbytes)
            if root.dtype == object:
                stack.extend(root.ravel().tolist())
            continue
        storage = getattr(o, "untyped_storage", None)
        if storage is not None and callable(storage):  # a torch tensor: its storage, once
            st = storage()
            key = ("storage", st.data_ptr())
            if key not in seen:
                seen.add(key)
                total += int(st.nbytes())
            continue
        if isinstance(o, (str, bytes, bytearray)):
            total += len(o)
            continue
        total += 64
        if isinstance(o, dict):
            stack.extend(o.keys())
            stack.extend(o.values())
        elif isinstance(o, (list, tuple, set, frozenset)):
            stack.extend(o)
        elif hasattr(o, "__dict__") and not isinstance(o, type) and not callable(o):
            stack.extend(vars(o).values())
        elif hasattr(o, "__slots__"):
            stack.extend(getattr(o, k) for k in o.__slots__ if hasattr(o, k))
    return total


def obs_bytes(o: Any) -> int:
    return nbytes(o)


def analysis_bytes(a: Any) -> int:
    """A cached analysis: what it holds now plus what it computes lazily (head statistics: six
    ``(L, heads, N_p)`` arrays; the attended cells' world points; the weights ``(L, heads, N_p, N_p)``
    of a bundle that computes them when read)."""
    n = nbytes(a)
    b = a.attention
    if b is not None:
        L, heads, n_p = int(b.blocks), int(b.heads), int(b.grid[0]) * int(b.grid[1])
        n += 6 * 8 * L * heads * n_p + 3 * 8 * n_p
        if getattr(b, "computed", True) is False:  # diagnostics.attention_rows.RowAttention: and its kept rows
            n += 4 * L * heads * n_p * (n_p + int(getattr(b, "ROWS_KEPT", 0)))
    return n
