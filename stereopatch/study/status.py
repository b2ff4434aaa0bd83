"""Reading a study folder: which cells exist, where each one stands (``stereopatch study status``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from . import cells as C


class StudyFolderError(ValueError):
    """The folder holds no study (no ``study.json``) or a broken one."""


def load_cells(out: str | Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The study manifest and its cells' configurations, in the spec's order."""
    root = Path(out)
    manifest = C.read_json(root / "study.json")
    if not isinstance(manifest, dict) or "cells" not in manifest:
        raise StudyFolderError(f"{root} holds no study (study.json missing or unreadable)")
    cells = []
    for key in manifest["cells"]:
        cell = C.read_json(root / "cells" / key / "cell.json")
        if not isinstance(cell, dict):
            raise StudyFolderError(f"{root}/cells/{key}/cell.json missing or unreadable")
        cells.append(cell)
    return manifest, cells


def _last_step(log: Path) -> int | None:
    try:
        lines = log.read_text().splitlines()
        return int(json.loads(lines[-1])["step"]) if lines else None
    except (OSError, ValueError, KeyError, IndexError):
        return None


def _episodes_done(results: Path) -> tuple[int, int]:
    n = k = 0
    try:
        for line in results.read_text().splitlines():
            try:
                d = json.loads(line)
            except ValueError:
                continue
            if d.get("type") == "episode":
                n += 1
                k += bool(d.get("success"))
    except OSError:
        pass
    return n, k


def study_status(out: str | Path) -> dict[str, Any]:
    root = Path(out)
    manifest, cells = load_cells(root)
    rows = []
    for c in cells:
        st = C.read_json(C.cell_dir(root, c) / "state.json", {}) or {}
        status = "done" if C.stage_done(root, c, "eval") else st.get("status", "pending")
        ev = C.read_json(C.cell_dir(root, c) / "eval.json", {}) or {}
        n, k = _episodes_done(C.cell_dir(root, c) / "eval.results.jsonl")
        if ev:
            n, k = int(ev.get("episodes", n)), int(ev.get("successes", k))
        errors = st.get("errors", [])
        rows.append({"key": c["key"], "name": c["name"], "variant": c["variant"], "head": c["head"],
                     "coverage": c["coverage"]["label"], "seed": c["seed"], "status": status,
                     "collected": C.stage_done(root, c, "collect"), "trained": C.stage_done(root, c, "train"),
                     "train_step": _last_step(C.train_dir(root, c) / "train_log.jsonl"),
                     "train_steps": int(c["train"].get("steps", 0)), "eval_episodes": n,
                     "eval_total": C.eval_episodes(c), "eval_successes": k,
                     "attempts": st.get("attempts", {}), "last_error": errors[-1] if errors else None})
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    return {"name": manifest.get("name"), "out": str(root), "cells": rows, "counts": counts}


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
    return "\n".join(lines)
