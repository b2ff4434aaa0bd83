"""``stereopatch episodes info`` and ``stereopatch import``: the data layer's commands."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Literal, Optional

import tyro


def episodes_info(dir: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="DIR")],
                  json: bool = False) -> int:
    """List the episodes under DIR: frames, fps, cameras (calibrated or not), outcome, complete flag.

    Args:
        dir: an episode folder or a folder holding episode folders (searched recursively).
        json: print one JSON document (a list of per-episode records) instead of a table.
    """
    import json as _json

    from .store import EpisodeError, EpisodeSet

    try:
        rows = EpisodeSet(dir).summaries()
    except EpisodeError as e:
        print(f"stereopatch episodes info: {e}", file=sys.stderr)
        return 2
    if json:
        print(_json.dumps(rows, indent=1))
        return 1 if any("error" in r for r in rows) else 0
    if not rows:
        print(f"no episodes under {dir}")
        return 0
    head = f"{'episode':<28} {'frames':>6} {'fps':>5} {'status':<10} {'camera':<12} {'success':<7} {'failure':<10} task"
    print(head)
    for r in rows:
        if "error" in r:
            print(f"{r['name']:<28} ERROR: {r['error']}")
            continue
        cam = r["cameras"].get("rgb")
        cam_s = f"{cam['width']}x{cam['height']}" if cam else "uncalibrated"
        status = "complete" if r["complete"] else "incomplete"
        succ = r["outcome"].get("success")
        succ_s = "-" if succ is None else ("yes" if succ else "no")
        fail = r["outcome"].get("failure_class") or "-"
        print(f"{r['name']:<28} {r['frames']:>6} {r['fps']:>5g} {status:<10} {cam_s:<12} {succ_s:<7} "
              f"{fail:<10} {r['task']}")
    total = sum(r.get("frames", 0) for r in rows)
    print(f"{len(rows)} episodes, {total} frames")
    return 1 if any("error" in r for r in rows) else 0
