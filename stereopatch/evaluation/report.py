"""Campaign reports computed from episode results: the paper's kind of numbers and tables.

- **Success** ``k/N`` with a 95% Wilson score interval; success is the task's own criterion.
- **Milestones are cumulative over a common denominator** (every episode of the group): an episode
  counts for milestone *m_j* only if it reached *m_1 ... m_j*, every milestone up to and including
  it in the task's order (``reach``, ``grasp``, ``lift`` [, ``place``]), each at some step of the
  episode. So the counts never increase along the order; ``milestones_raw`` keeps the plain count
  of episodes that reached each milestone, for diagnosis (e.g. a grasp without a detected reach).
- **Failures**: the failure class of every unsuccessful episode (``timeout`` when none was given).
- **Splits**: for ``pick_place`` the same block per split (``seen``, ``heldout``), and inside a split
  whose episodes have several position kinds, per kind (``between``, ``beyond``).
"""

from __future__ import annotations

import math
from dataclasses import asdict
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from stereopatch.evaluation.results import EpisodeResult, Results

Z95 = 1.959963984540054
SPLIT_ORDER = ("seen", "heldout")


def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k/n (95% by default); (0, 1) for n = 0."""
    if n <= 0:
        return 0.0, 1.0
    if not 0 <= k <= n:
        raise ValueError(f"wilson_interval: need 0 <= k <= n, got k={k}, n={n}")
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def format_rate(k: int, n: int) -> str:
    """The paper's style: ``66/80 (82.5%)``."""
    return f"{k}/{n} ({100.0 * k / n:.1f}%)" if n else f"{k}/{n} (-)"


def milestone_names(results: Sequence[EpisodeResult], order: Sequence[str] | None = None) -> list[str]:
    """The milestone chain: ``order`` first, then any other name in first-seen order."""
    names = list(order or [])
    for r in results:
        for m in r.milestones:
            if m not in names:
                names.append(m)
    return names


def cumulative_milestones(reached: dict[str, bool], order: Sequence[str]) -> dict[str, bool]:
    """``{m_j: m_1 and ... and m_j}`` along ``order`` (a name missing from ``reached`` is not reached)."""
    out, ok = {}, True
    for m in order:
        ok = ok and bool(reached.get(m, False))
        out[m] = ok
    return out


def _block(results: Sequence[EpisodeResult], names: list[str]) -> dict[str, Any]:
    """The counts of one group of episodes (no further splitting)."""
    n = len(results)
    k = sum(bool(r.success) for r in results)
    lo, hi = wilson_interval(k, n)
    cum = {m: 0 for m in names}
    raw = {m: 0 for m in names}
    failures: dict[str, int] = {}
    for r in results:
        for m, ok in cumulative_milestones(r.milestones, names).items():
            cum[m] += ok
        for m in names:
            raw[m] += bool(r.milestones.get(m, False))
        if not r.success:
            cls = r.failure or "timeout"
            failures[cls] = failures.get(cls, 0) + 1
    return {
        "episodes": n,
        "successes": k,
        "success_rate": k / n if n else 0.0,
        "success_ci95": [lo, hi],
        "success_str": format_rate(k, n),
        "milestones": cum,
        "milestones_str": {m: format_rate(c, n) for m, c in cum.items()},
        "milestones_raw": raw,
        "failures": dict(sorted(failures.items())),
        "mean_steps": float(np.mean([r.steps for r in results])) if n else 0.0,
    }


def _ordered(keys: set[str], first: Sequence[str]) -> list[str]:
    return [k for k in first if k in keys] + sorted(keys - set(first))


def summarize(results: Sequence[EpisodeResult], milestone_order: Sequence[str] | None = None) -> dict[str, Any]:
    """Aggregate episode results (see the module docstring): the block of all episodes, plus
    ``splits`` (one block per split, each with ``kinds`` when its episodes have several kinds)."""
    names = milestone_names(results, milestone_order)
    out = {**_block(results, names), "milestone_order": names}
    splits = {r.split for r in results if r.split}
    if splits:
        out["splits"] = {}
        for s in _ordered(splits, SPLIT_ORDER):
            sub = [r for r in results if r.split == s]
            block = _block(sub, names)
            kinds = {r.kind for r in sub if r.kind}
            if kinds - {s}:
                block["kinds"] = {k: _block([r for r in sub if r.kind == k], names)
                                  for k in _ordered(kinds, ("seen", "between", "beyond"))}
            out["splits"][s] = block
    return out


def campaign_summary(res: Results) -> dict[str, Any]:
    """The summary of a results file: ``summarize`` plus the campaign (policy, task, seed, ...),
    whether it is complete (``missing`` episode indices) and the per-episode ``results``."""
    camp = res.campaign
    eps = [r for r in res.episodes if 0 <= r.index < res.expected]
    s = summarize(eps, camp.get("milestone_order"))
    missing = res.missing
    s.update({"policy": camp.get("policy"), "task": camp.get("task"), "seed": camp.get("seed"),
              "n_action_steps": camp.get("n_action_steps"),  # None: the policy's own execution
              "episodes_planned": res.expected, "complete": not missing, "missing": missing,
              "episode_wall_s": float(sum(r.wall_s for r in eps)), "results_file": str(res.path),
              "results": [asdict(r) for r in eps]})
    if camp.get("encoder_precision"):  # a reduced-precision encoder option (--encoder-precision)
        s["encoder_precision"] = camp["encoder_precision"]
    return s


def report_title(summary: dict[str, Any]) -> str:
    """``<policy> on <task> (seeds a..b)``, with ``N actions per inference`` for a campaign that reused
    chunks (``--n-action-steps``) and ``k of N episodes`` when incomplete."""
    pol = summary.get("policy") or "?"
    name = pol if pol == "expert" else Path(str(pol)).name
    seed, n = summary.get("seed"), summary.get("episodes_planned", summary["episodes"])
    seeds = f"seeds {seed}..{seed + n - 1}" if isinstance(seed, int) and n else "seeds ?"
    title = f"{name} on {summary.get('task')} ({seeds})"
    if summary.get("n_action_steps"):
        title += f", {summary['n_action_steps']} actions per inference"
    if summary.get("encoder_precision"):
        title += f", encoders {summary['encoder_precision']}"
    if not summary.get("complete", True):
        title += f", incomplete: {summary['episodes']} of {n} episodes"
    return title


def markdown_table(summary: dict[str, Any], title: str = "") -> str:
    """A paper-style table: a row for all episodes, one per split and per held-out kind; columns
    success, its 95% CI, the cumulative milestones (in order) and the failure classes."""
    names = list(summary.get("milestone_order") or summary["milestones"])
    head = ["split", "success", "95% CI"] + names + ["failures"]
    parts: list[tuple[str, dict[str, Any]]] = [("all", summary)]
    for name, s in summary.get("splits", {}).items():
        parts.append((name, s))
        parts += [(f"{name}: {k}", ks) for k, ks in s.get("kinds", {}).items()]
    rows = []
    for name, s in parts:
        lo, hi = s["success_ci95"]
        fails = ", ".join(f"{k} {v}" for k, v in sorted(s["failures"].items())) or "-"
        rows.append([name, s["success_str"], f"[{100 * lo:.1f}, {100 * hi:.1f}]%"]
                    + [s["milestones_str"].get(m, "-") for m in names] + [fails])
    lines = ([f"**{title}**", ""] if title else []) + ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    if names:
        lines += ["", "Milestones are cumulative: an episode counts for a milestone only if it also reached "
                      "every earlier one (" + " > ".join(names) + "); all over the row's episodes."]
    return "\n".join(lines)
