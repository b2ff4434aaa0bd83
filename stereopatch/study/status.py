"""Reading a study folder: which cells exist, where each one stands (``stereopatch study status``)."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from . import cells as C


class StudyFolderError(ValueError):
    """The folder holds no study (no ``study.json``) or a broken one."""


class CellDamaged(StudyFolderError):
    """One cell's files are damaged (its ``cell.json``, its results); the rest of the study is not."""


# a key names a folder (cells/<key>, train/<train key>, data/<data key>): one plain path component
# (the runner's are 12 hex digits), never "..", never a slash
KEY = re.compile(r"[A-Za-z0-9_-]{1,64}")


def _is_int(v: Any, lo: int | None = None) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and (lo is None or v >= lo)


def check_cell(cell: Any, key: str) -> str | None:
    """Why ``cell`` (read from ``cells/<key>/cell.json``) cannot be used, or None when it can: every
    field the report, the status and the workbench read, of its type. Keys are folder names, so
    each must be one plain path component (``../`` in a ``train_key`` would lead outside the study
    folder); ``data_key`` and ``train_key`` may be absent (no data or policy to look for)."""
    if not isinstance(cell, dict):
        return "cell.json is missing or not a JSON object"
    for k in ("key", "data_key", "train_key"):
        v = cell.get(k)
        if (k == "key" or k in cell) and (not isinstance(v, str) or not KEY.fullmatch(v)):
            return f"cell.json: {k} {v!r} is not a cell key (letters, digits, '-', '_'; no path)"
    if cell["key"] != key:
        return f"cell.json: key {cell['key']!r} is not its folder's name {key!r}"
    for k in ("name", "task", "variant", "head"):
        if not isinstance(cell.get(k), str) or not cell[k]:
            return f"cell.json: missing {k!r} (a string)"
    if not _is_int(cell.get("seed"), 0):
        return f"cell.json: seed {cell.get('seed')!r} is not an integer >= 0"
    cov = cell.get("coverage")
    if not isinstance(cov, dict) or not isinstance(cov.get("label"), str) or not _is_int(cov.get("demos"), 0) \
            or not isinstance(cov.get("anchors", []), list):
        return "cell.json: missing or malformed 'coverage' (label, demos, anchors)"
    if not isinstance(cell.get("eval"), dict):
        return "cell.json: missing 'eval' (a table)"
    for k in ("collect", "train", "resources"):
        if cell.get(k) is not None and not isinstance(cell[k], dict):
            return f"cell.json: {k!r} is not a table"
    if not _is_int((cell.get("train") or {}).get("steps", 0), 0):
        return f"cell.json: train.steps {cell['train'].get('steps')!r} is not an integer >= 0"
    ev = cell["eval"]
    if not _is_int(ev.get("seed"), 0):
        return f"cell.json: eval.seed {ev.get('seed')!r} is not an integer >= 0"
    if "seen" in ev or "heldout" in ev:
        if not (_is_int(ev.get("seen"), 0) and _is_int(ev.get("heldout"), 0)):
            return "cell.json: eval.seen and eval.heldout must be integers >= 0"
    elif not _is_int(ev.get("episodes"), 0):
        return "cell.json: eval needs 'episodes' (or 'seen' and 'heldout')"
    return None


def scan_cells(out: str | Path) -> tuple[dict[str, Any], list[dict[str, Any]], list[dict[str, Any]]]:
    """The study manifest, its usable cells (the spec's order) and its damaged ones
    (``{"key", "name", "reason"}``); StudyFolderError only when the folder holds no study."""
    root = Path(out)
    manifest = C.read_json(root / "study.json")
    if not isinstance(manifest, dict) or not isinstance(manifest.get("cells"), list):
        raise StudyFolderError(f"{root} holds no study (study.json missing or unreadable)")
    cells, damaged = [], []
    for key in manifest["cells"]:
        if not isinstance(key, str) or not KEY.fullmatch(key):
            damaged.append({"key": str(key), "name": None,
                            "reason": f"study.json lists {key!r}, which is not a cell key (a plain folder name)"})
            continue
        cell = C.read_json(root / "cells" / key / "cell.json")
        why = check_cell(cell, key)
        if why is not None:
            name = cell.get("name") if isinstance(cell, dict) and isinstance(cell.get("name"), str) else None
            damaged.append({"key": key, "name": name, "reason": why})
            continue
        cells.append(cell)
    return manifest, cells, damaged


def load_cells(out: str | Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The study manifest and its cells' configurations, in the spec's order; a damaged cell raises
    :class:`CellDamaged` naming it (:func:`scan_cells` lists damaged cells instead)."""
    root = Path(out)
    manifest, cells, damaged = scan_cells(root)
    if damaged:
        d = damaged[0]
        raise CellDamaged(f"{root}/cells/{d['key']}: {d['reason']}")
    return manifest, cells


def _last_step(log: Path) -> int | None:
    try:
        lines = log.read_text().splitlines()
        return int(json.loads(lines[-1])["step"]) if lines else None
    except (OSError, ValueError, KeyError, IndexError, TypeError):
        return None


def _dict(v: Any) -> dict[str, Any]:
    return v if isinstance(v, dict) else {}


def _episodes_done(results: Path) -> tuple[int, int]:
    n = k = 0
    try:
        for line in results.read_text().splitlines():
            try:
                d = json.loads(line)
            except ValueError:
                continue
            if isinstance(d, dict) and d.get("type") == "episode":
                n += 1
                k += bool(d.get("success"))
    except (OSError, UnicodeDecodeError):
        pass
    return n, k


def study_status(out: str | Path) -> dict[str, Any]:
    root = Path(out)
    manifest, cells, damaged = scan_cells(root)
    rows = []
    for c in cells:
        st = _dict(C.read_json(C.cell_dir(root, c) / "state.json", {}))
        status = "done" if (C.cell_dir(root, c) / "eval.json").is_file() else str(st.get("status", "pending"))
        ev = _dict(C.read_json(C.cell_dir(root, c) / "eval.json", {}))
        n, k = _episodes_done(C.cell_dir(root, c) / "eval.results.jsonl")
        if _is_int(ev.get("episodes"), 0) and _is_int(ev.get("successes"), 0):
            n, k = ev["episodes"], ev["successes"]
        errors = st.get("errors") if isinstance(st.get("errors"), list) else []
        last = errors[-1] if errors else None
        if isinstance(last, dict) and isinstance(last.get("log"), str) and last["log"]:
            from stereopatch.evaluation.results import resolve_path  # state.json names its log relative to itself

            last = {**last, "log": resolve_path(last["log"], C.cell_dir(root, c) / "state.json")}
        rows.append({"key": c["key"], "name": c["name"], "variant": c["variant"], "head": c["head"],
                     "coverage": c["coverage"]["label"], "seed": c["seed"], "status": status,
                     "collected": "data_key" in c and C.stage_done(root, c, "collect"),
                     "trained": "train_key" in c and C.stage_done(root, c, "train"),
                     "train_step": _last_step(C.train_dir(root, c) / "train_log.jsonl") if "train_key" in c else None,
                     "train_steps": int((c.get("train") or {}).get("steps", 0)), "eval_episodes": n,
                     "eval_total": C.eval_episodes(c), "eval_successes": k,
                     "attempts": st.get("attempts", {}), "last_error": last})
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    if damaged:
        counts["damaged"] = len(damaged)
    return {"name": manifest.get("name"), "out": str(root), "cells": rows, "counts": counts, "damaged": damaged}


def format_status(st: dict[str, Any]) -> str:
    head = f"study {st['name']} in {st['out']}: " + ", ".join(f"{v} {k}" for k, v in sorted(st["counts"].items()))
    lines = [head, "", f"{'cell':<34} {'status':<12} {'train':>13} {'eval':>9} {'success':>8}"]
    for r in st["cells"]:
        step = "-" if r["train_step"] is None else f"{r['train_step']}/{r['train_steps']}"
        if r["trained"]:
            step = f"{r['train_steps']}/{r['train_steps']}"
        ev = f"{r['eval_episodes']}/{r['eval_total']}"
        succ = f"{r['eval_successes']}/{r['eval_episodes']}" if r["eval_episodes"] else "-"
        lines.append(f"{r['name']:<34} {r['status']:<12} {step:>13} {ev:>9} {succ:>8}")
        if r["status"] == "failed" and r["last_error"]:
            e = r["last_error"]
            lines.append(f"    failed in {e.get('stage')}: {e.get('error')} (log: {e.get('log')})")
    for d in st.get("damaged", []):
        lines.append(f"{d['name'] or d['key']:<34} {'damaged':<12} {d['reason']}")
    return "\n".join(lines)
