"""The statistics of a closed-loop probe's pairs (definitions in ``stereopatch.evaluation.paired``'s
module docstring): McNemar's exact test and Newcombe's method-10 interval of a paired difference."""

from __future__ import annotations

import math
from typing import Any, Sequence

from stereopatch.evaluation.report import Z95, wilson_interval


def mcnemar_exact_p(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value of ``b`` vs ``c`` discordant pairs (module docstring)."""
    b, c = int(b), int(c)
    if b < 0 or c < 0:
        raise ValueError(f"discordant counts must be >= 0, got {b}, {c}")
    m = b + c
    if m == 0:
        return 1.0
    k = min(b, c)
    tail = sum(math.comb(m, j) for j in range(k + 1)) / 2.0 ** m
    return min(1.0, 2.0 * tail)


def newcombe_paired_interval(both: int, only_1: int, only_2: int, neither: int, z: float = Z95
                             ) -> tuple[float, float]:
    """Newcombe's method-10 interval of ``p1 - p2`` from a paired 2x2 table: ``both`` (success in
    1 and 2), ``only_1`` (1 only), ``only_2`` (2 only), ``neither`` (module docstring)."""
    e, f, g, h = (int(x) for x in (both, only_1, only_2, neither))
    n = e + f + g + h
    if n <= 0:
        return -1.0, 1.0
    p1, p2 = (e + f) / n, (e + g) / n
    l1, u1 = wilson_interval(e + f, n, z)
    l2, u2 = wilson_interval(e + g, n, z)
    den = (e + f) * (g + h) * (e + g) * (f + h)
    phi = (e * h - f * g) / math.sqrt(den) if den > 0 else 0.0
    d = p1 - p2
    dl = math.sqrt(max(0.0, (p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2))
    du = math.sqrt(max(0.0, (u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2))
    return max(-1.0, d - dl), min(1.0, d + du)


def paired_stats(control: Sequence[bool], intervention: Sequence[bool]) -> dict[str, Any]:
    """The paired comparison of two success lists (same start states, same order)."""
    if len(control) != len(intervention):
        raise ValueError(f"paired lists differ in length: {len(control)} and {len(intervention)}")
    cs, ts = [bool(x) for x in control], [bool(x) for x in intervention]
    n = len(cs)
    both = sum(c and t for c, t in zip(cs, ts))
    only_c = sum(c and not t for c, t in zip(cs, ts))  # b: the intervention broke it
    only_t = sum(t and not c for c, t in zip(cs, ts))  # c: the intervention fixed it
    neither = n - both - only_c - only_t
    lo, hi = newcombe_paired_interval(both, only_t, only_c, neither)
    return {"pairs": n, "control_successes": both + only_c, "intervention_successes": both + only_t,
            "control_rate": (both + only_c) / n if n else None,
            "intervention_rate": (both + only_t) / n if n else None,
            "difference": (only_t - only_c) / n if n else None, "difference_ci95": [lo, hi],
            "table": {"both": both, "control_only": only_c, "intervention_only": only_t, "neither": neither},
            "mcnemar_p": mcnemar_exact_p(only_c, only_t), "interval": "newcombe-10", "test": "mcnemar-exact"}


__all__ = ["mcnemar_exact_p", "newcombe_paired_interval", "paired_stats"]
