"""Study reports: per-cell split results, Wilson intervals, cumulative milestones, failure classes.

Everything is recomputed from the per-episode results each finished cell recorded (its
``eval.results.jsonl``, else the ``results`` list of its ``eval.json``), so a report never
depends on how an older evaluation summarised itself.

- Splits: ``seen`` (anchor positions) and ``heldout`` (any other position; the position kind,
  ``between`` or ``beyond``, is counted too); ``all`` is both. Tasks without splits have ``all`` only.
- Success: k/N with the 95% Wilson score interval.
- Milestones are cumulative over the split's episodes, as in the paper: an episode counts for
  milestone m only if it reached m and every milestone before it in the task's order. So the
  counts never increase along the chain (reach >= grasp >= lift >= place).
- Failures: every unsuccessful episode has exactly one class (the env's, else ``timeout``).

``report.json``: ``{"name", "task", "milestone_order", "cells": [...], "groups": [...]}``; each cell
has ``variant``, ``head``, ``coverage``, ``seed``, ``splits: {seen: {successes, episodes, ...},
heldout: {...}, all: {...}}``, ``milestones`` and ``failures`` (of all its episodes); ``groups``
pools the seeds of each (variant, head, coverage); ``unfinished`` lists the cells not evaluated yet,
``damaged`` the cells left out because their files are damaged (``{"key", "name", "reason"}``: a
``cell.json`` that lacks a field or whose keys are no content hashes, a results line that is no
episode record), so one damaged cell never hides the others.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Iterable

from . import cells as C
from .status import CellDamaged, scan_cells

SPLITS = ("seen", "heldout")


def wilson(k: int, n: int) -> tuple[float, float]:
    from stereopatch.evaluation.evaluate import wilson_interval

    return wilson_interval(k, n)


def seed_interval(runs: list[tuple[int, int]]) -> dict[str, Any]:
    """Seeds pooled with their seed-to-seed variation: ``runs`` is ``(successes, episodes)`` per
    training seed. The pooled Wilson interval treats every episode as independent; when the seeds'
    rates spread more than binomial noise allows, the episodes of one seed are not independent of
    each other, so the interval is widened by the design effect ``D = max(1, s^2 / (p (1 - p) / n))``
    (``s^2`` the sample variance of the per-seed rates, ``p`` the pooled rate, ``n`` the mean episodes
    per seed): the Wilson interval of ``K / D`` successes in ``N / D`` episodes (a quasi-binomial
    interval). One seed gives ``D = 1``: the plain Wilson interval."""
    runs = [(int(k), int(n)) for k, n in runs]
    K, N = sum(k for k, _ in runs), sum(n for _, n in runs)
    rates = [k / n for k, n in runs if n]
    p = K / N if N else 0.0
    deff = 1.0
    if len(rates) >= 2 and 0.0 < p < 1.0:
        mean = sum(rates) / len(rates)
        s2 = sum((r - mean) ** 2 for r in rates) / (len(rates) - 1)
        deff = max(1.0, s2 / (p * (1 - p) / (N / len(runs))))
    lo, hi = wilson(K / deff, N / deff) if N else (0.0, 1.0)
    return {"seed_rates": rates, "seed_spread": [min(rates), max(rates)] if rates else None,
            "design_effect": deff, "ci95_seeds": [lo, hi]}


def cumulative_milestones(episodes: Iterable[dict[str, Any]], order: list[str]) -> dict[str, int]:
    """Episodes that reached each milestone *and every earlier one* (``order`` is the chain)."""
    counts = {m: 0 for m in order}
    for ep in episodes:
        ms = ep.get("milestones") or {}
        for m in order:
            if not ms.get(m):
                break
            counts[m] += 1
    return counts


def split_of(ep: dict[str, Any]) -> str | None:
    s = ep.get("split")
    if s is None:
        return None
    return "seen" if s == "seen" else "heldout"


def kind_of(ep: dict[str, Any]) -> str | None:
    return ep.get("kind") or (ep.get("extras") or {}).get("position_kind")


def aggregate(episodes: list[dict[str, Any]], order: list[str]) -> dict[str, Any]:
    """Success, interval, cumulative milestones and failure classes of a list of episodes."""
    n = len(episodes)
    k = sum(bool(e.get("success")) for e in episodes)
    lo, hi = wilson(k, n)
    failures: dict[str, int] = {}
    kinds: dict[str, list[int]] = {}
    for e in episodes:
        if not e.get("success"):
            cls = e.get("failure") or "timeout"
            failures[cls] = failures.get(cls, 0) + 1
        kd = kind_of(e)
        if kd:
            kinds.setdefault(kd, [0, 0])
            kinds[kd][0] += bool(e.get("success"))
            kinds[kd][1] += 1
    return {"successes": k, "episodes": n, "rate": k / n if n else 0.0, "ci95": [lo, hi],
            "milestones": cumulative_milestones(episodes, order), "failures": dict(sorted(failures.items())),
            "kinds": {kd: {"successes": a, "episodes": b} for kd, (a, b) in sorted(kinds.items())}}


def check_episode(d: Any) -> str | None:
    """Why the episode record ``d`` (a results line or an ``eval.json`` result) cannot be read, or None."""
    if not isinstance(d, dict):
        return f"expected a JSON object, got {type(d).__name__}"
    for k, lo in (("index", 0), ("seed", 0)):
        v = d.get(k)
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            return f"episode {k} {v!r} is not an integer >= {lo}"
    if not isinstance(d.get("success"), bool):
        return f"episode {d['index']}: success {d.get('success')!r} is not true or false"
    for k, types in (("milestones", (dict,)), ("failure", (str,)), ("split", (str,)), ("kind", (str,)),
                     ("extras", (dict,)), ("steps", (int,))):
        v = d.get(k)
        if v is not None and (not isinstance(v, types) or isinstance(v, bool)):
            return f"episode {d['index']}: {k} {v!r} is not a {types[0].__name__}"
    kd = kind_of(d)
    if kd is not None and not isinstance(kd, str):
        return f"episode {d['index']}: position kind {kd!r} is not a string"
    return None


def read_episodes(cdir: Path) -> list[dict[str, Any]]:
    """The per-episode results of a finished cell (results file first, else eval.json). A last line
    cut off by a crash is ignored; any other line that is not an episode record (or the header)
    raises :class:`CellDamaged` naming the file and line."""
    eps: dict[int, dict[str, Any]] = {}
    res = cdir / "eval.results.jsonl"
    if res.is_file():
        try:
            text = res.read_text()
        except (OSError, UnicodeDecodeError) as e:
            raise CellDamaged(f"{res.name} is unreadable ({type(e).__name__})") from None
        lines = text.split("\n")
        torn_ok = not text.endswith("\n")  # no final newline: the last line may be torn
        if lines and lines[-1] == "":
            lines.pop()
        for no, line in enumerate(lines, 1):
            try:
                d = json.loads(line)
            except ValueError:
                if torn_ok and no == len(lines):
                    continue  # a line torn by a crash
                raise CellDamaged(f"{res.name} line {no} is not JSON: {_short(line)}") from None
            if isinstance(d, dict) and d.get("type") != "episode":
                continue  # the campaign header
            why = check_episode(d)
            if why is not None:
                raise CellDamaged(f"{res.name} line {no}: {why}")
            eps.setdefault(d["index"], d)  # first record per index, as the results reader
    if not eps:
        summary = C.read_json(cdir / "eval.json", {})
        results = summary.get("results", []) if isinstance(summary, dict) else None
        if not isinstance(results, list):
            raise CellDamaged("eval.json is not a JSON object with a 'results' list")
        for i, d in enumerate(results):
            why = check_episode(d)
            if why is not None:
                raise CellDamaged(f"eval.json results[{i}]: {why}")
            eps.setdefault(d["index"], d)
    return [eps[i] for i in sorted(eps)]


def _short(line: str, n: int = 40) -> str:
    return repr(line if len(line) <= n else line[:n] + "...")


def cell_report(cell: dict[str, Any], episodes: list[dict[str, Any]], order: list[str]) -> dict[str, Any]:
    splits = {}
    if any(split_of(e) for e in episodes):
        for s in SPLITS:
            splits[s] = aggregate([e for e in episodes if split_of(e) == s], order)
    allsum = aggregate(episodes, order)
    splits["all"] = allsum
    return {"key": cell["key"], "name": cell["name"], "task": cell["task"], "variant": cell["variant"],
            "head": cell["head"], "coverage": cell["coverage"], "seed": cell["seed"], "splits": splits,
            "milestones": allsum["milestones"], "failures": allsum["failures"],
            "eval": f"cells/{cell['key']}/eval.json", "eval_seed": cell["eval"]["seed"]}


def milestone_order(task: str) -> list[str]:
    from ..envs.tasks import TASKS

    return list(getattr(TASKS.get(task), "milestone_names", ()) or ())


def build_report(out: str | Path, title: str | None = None) -> dict[str, Any]:
    """The report of every finished cell of the study in ``out`` (unfinished cells are listed)."""
    root = Path(out)
    manifest, cells, damaged = scan_cells(root)
    spec_study = (manifest.get("spec") or {}).get("study") if isinstance(manifest.get("spec"), dict) else None
    task = cells[0]["task"] if cells else (spec_study or {}).get("task") if isinstance(spec_study, dict) else None
    task = task if isinstance(task, str) else None
    order = milestone_order(task) if task else []
    done, pending = [], []
    grouped: dict[tuple, list[list[dict[str, Any]]]] = {}
    for c in cells:
        cdir = C.cell_dir(root, c)
        if not (cdir / "eval.json").is_file():
            st = C.read_json(cdir / "state.json", {})
            status = st.get("status", "pending") if isinstance(st, dict) else "pending"
            pending.append({"name": c["name"], "key": c["key"], "status": str(status)})
            continue
        try:
            eps = read_episodes(cdir)
        except CellDamaged as e:
            damaged.append({"key": c["key"], "name": c["name"], "reason": str(e)})
            continue
        done.append(cell_report(c, eps, order))
        grouped.setdefault((c["variant"], c["head"], c["coverage"]["label"]), []).append(eps)
    groups = []
    for (variant, head, label), runs in grouped.items():
        cov = next(r["coverage"] for r in done if r["variant"] == variant and r["head"] == head
                   and r["coverage"]["label"] == label)
        pooled = [e for run in runs for e in run]
        rep = cell_report({"key": None, "name": f"{variant}-{head}-{label}", "task": task, "variant": variant,
                           "head": head, "coverage": cov, "seed": None, "eval": {"seed": None}}, pooled, order)
        rep.update(seeds=len(runs))
        for sname, summ in rep["splits"].items():
            per_seed = [(sum(1 for e in run if e.get("success") and (sname == "all" or split_of(e) == sname)),
                         sum(1 for e in run if sname == "all" or split_of(e) == sname)) for run in runs]
            summ.update(seed_interval(per_seed))
        for k in ("key", "seed", "eval", "eval_seed"):
            rep.pop(k)
        groups.append(rep)
    return {"name": title or manifest.get("name"), "task": task, "milestone_order": order,
            "generated": time.strftime("%Y-%m-%d %H:%M:%S"), "cells": done, "groups": groups,
            "unfinished": pending, "damaged": damaged}


# ----------------------------------------------------------------------------------------------
# markdown


def fmt_rate(s: dict[str, Any], ci: bool = True) -> str:
    """``k/n (p%) [lo-hi]``; seeds pooled (more than one seed rate) add the spread of the per-seed
    rates and use the interval that includes seed-to-seed variation (:func:`seed_interval`)."""
    k, n = s["successes"], s["episodes"]
    if not n:
        return "-"
    several = len(s.get("seed_rates") or ()) > 1
    lo, hi = s["ci95_seeds"] if several else s["ci95"]
    txt = f"{k}/{n} ({100.0 * k / n:.1f}%)"
    if ci:
        txt += f" [{100 * lo:.0f}-{100 * hi:.0f}]"
    if several:
        a, b = s["seed_spread"]
        txt += f" seeds {100 * a:.0f}-{100 * b:.0f}%"
    return txt


def markdown_report(rep: dict[str, Any]) -> str:
    order = rep["milestone_order"]
    pooled = any(int(g.get("seeds") or 1) > 1 for g in rep["groups"])
    interval = ("the 95% Wilson interval in brackets (a row with several training seeds: their episodes "
                "pooled, the interval widened by the design effect of the seeds' spread, then that spread as "
                "`seeds lo-hi%`)" if pooled else "the 95% Wilson interval in brackets")
    lines = [f"# {rep['name']}", "",
             f"Task `{rep['task']}`; success k/N (%) with {interval}; milestones are "
             "cumulative (an episode counts for a milestone only if it reached every earlier one too). "
             f"Generated {rep['generated']}.", ""]
    by_cov: dict[str, list[dict[str, Any]]] = {}
    for g in rep["groups"]:
        by_cov.setdefault(f"{g['head']} | {g['coverage']['label']}", []).append(g)
    for name, groups in by_cov.items():
        head, label = name.split(" | ")
        cov = groups[0]["coverage"]
        desc = (f"{cov['n_anchors']} anchors x {cov['demos_per_anchor']} demonstrations = {cov['demos']}"
                if cov.get("n_anchors") else f"{cov['demos']} demonstrations")
        has_splits = "seen" in groups[0]["splits"]
        lines += [f"## {head.upper()}, coverage {label} ({desc})", ""]
        if has_splits:
            lines += ["| variant | seeds | seen | held-out | combined |", "|---|---|---|---|---|"]
            for g in groups:
                s = g["splits"]
                lines.append(f"| {g['variant']} | {g['seeds']} | {fmt_rate(s['seen'])} | {fmt_rate(s['heldout'])} "
                             f"| {fmt_rate(s['all'])} |")
        else:
            lines += ["| variant | seeds | success |", "|---|---|---|"]
            for g in groups:
                lines.append(f"| {g['variant']} | {g['seeds']} | {fmt_rate(g['splits']['all'])} |")
        lines += ["", "Cumulative milestones and failure classes:", "",
                  "| variant | split | " + " | ".join(order) + " | failures |",
                  "|---|---|" + "---|" * len(order) + "---|"]
        for g in groups:
            for sname, s in g["splits"].items():
                if not s["episodes"]:
                    continue
                ms = " | ".join(f"{s['milestones'].get(m, 0)}/{s['episodes']}" for m in order)
                fails = ", ".join(f"{k} {v}" for k, v in s["failures"].items()) or "-"
                kinds = ""
                if sname == "heldout" and s["kinds"]:
                    kinds = " (" + ", ".join(f"{kd} {v['successes']}/{v['episodes']}" for kd, v in s["kinds"].items()) + ")"
                lines.append(f"| {g['variant']} | {sname}{kinds} | {ms} | {fails} |")
        lines.append("")
    if rep["unfinished"]:
        lines += ["Unfinished cells: " + ", ".join(f"{u['name']} ({u['status']})" for u in rep["unfinished"]), ""]
    if rep.get("damaged"):
        lines += ["Damaged cells (left out): " + "; ".join(f"{d['name'] or d['key']} ({d['reason']})"
                                                          for d in rep["damaged"]), ""]
    return "\n".join(lines)
