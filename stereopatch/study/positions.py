"""Where a policy grasps: replay a cell's evaluation episodes and compare the gripper's position
when it first closes with the object's position and with the nearest demonstration anchor.

The question behind RQ2's held-out split: does a low-data policy read the object's position from
its observation (then it closes over the object wherever it is) or has it learnt a few reach
targets (then at held-out positions it closes over the nearest anchor it was shown)? For every
replayed episode: the object's xy, the nearest anchor and its distance, the gripper's xy at the
first close command, its distance to the object and to the nearest anchor, and whether it closed
nearer the anchor than the object (``snapped``). Replays are the evaluation's own episodes (same
reset seed, controller re-seeded, one torch thread) and their outcome is checked against the
recorded one.

    stereopatch study positions DIR --cell NAME [--split heldout] [--limit N] [--json OUT]
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from . import cells as C
from .report import kind_of, read_episodes, split_of
from .status import StudyFolderError, load_cells


class _Recorder:
    """A controller proxy that keeps the gripper position and command of every step."""

    def __init__(self, inner):
        self.inner, self.steps = inner, []

    def reset(self, seed=None):
        self.steps = []
        self.inner.reset(seed)

    def act(self, obs, info):
        a = np.asarray(self.inner.act(obs, info), dtype=np.float32)
        self.steps.append((np.asarray(obs.state[:3], dtype=np.float64).copy(), float(a[3])))
        return a


def replay_positions(out: str | Path, cell_name: str, split: str | None = "heldout",
                     limit: int | None = None) -> dict[str, Any]:
    import torch

    from ..envs import make_env
    from stereopatch.evaluation.evaluate import episode_options, make_controller, run_episode

    root = Path(out)
    _, cells = load_cells(root)
    cell = next((c for c in cells if c["name"] == cell_name or c["key"] == cell_name), None)
    if cell is None:
        raise StudyFolderError(f"no cell {cell_name!r}; cells: {', '.join(c['name'] for c in cells)}")
    policy = C.train_dir(root, cell)
    if not (policy / "config.json").is_file():
        raise StudyFolderError(f"cell {cell['name']}: its policy {policy} is not in the study folder")
    eps = [e for e in read_episodes(C.cell_dir(root, cell)) if split is None or split_of(e) == split]
    eps = eps[:limit] if limit else eps
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    env = make_env(cell["task"], preset=cell["preset"], **(cell.get("env") or {}))
    try:
        anchors = np.asarray(env.anchors)
        ctrl = _Recorder(make_controller(str(policy), env))
        rows = []
        for e in eps:
            i, seed = int(e["index"]), int(e["seed"])
            opts = episode_options(cell["task"], i)
            env.reset(seed=seed, options=opts)  # the same reset run_episode does: where the object starts
            obj = np.asarray(env.task_state()["object_pos"], dtype=np.float64)[:2]
            r = run_episode(env, ctrl, seed, opts)
            rows.append(_row(e, r, ctrl.steps, obj, anchors))
    finally:
        env.close()
        torch.set_num_threads(old)
    return {"cell": cell["name"], "key": cell["key"], "split": split, "episodes": rows,
            "summary": summarize_positions(rows)}


def _row(e: dict[str, Any], r, steps, obj: np.ndarray, anchors: np.ndarray) -> dict[str, Any]:
    d_anchor = np.linalg.norm(anchors - obj, axis=1)
    near = anchors[int(np.argmin(d_anchor))]
    close = next((p for p, g in steps if g > 0.5), None)  # the gripper's xyz when it first closes
    row = {"index": int(e["index"]), "seed": int(e["seed"]), "split": split_of(e), "kind": kind_of(e),
           "success": bool(r.success), "recorded_success": bool(e.get("success")), "failure": r.failure,
           "object_xy": obj.round(4).tolist(), "nearest_anchor": near.round(4).tolist(),
           "object_to_anchor_m": float(d_anchor.min()), "close_xy": None, "err_object_m": None,
           "err_anchor_m": None, "snapped": None}
    if close is not None:
        xy = close[:2]
        row.update(close_xy=xy.round(4).tolist(), err_object_m=float(np.linalg.norm(xy - obj)),
                   err_anchor_m=float(np.linalg.norm(xy - near)))
        row["snapped"] = row["err_anchor_m"] < row["err_object_m"]
    return row


def summarize_positions(rows: list[dict[str, Any]]) -> dict[str, Any]:
    def med(xs):
        xs = [x for x in xs if x is not None]
        return float(np.median(xs)) if xs else None

    out: dict[str, Any] = {"episodes": len(rows),
                           "replayed_as_recorded": sum(r["success"] == r["recorded_success"] for r in rows)}
    for label, sel in (("success", [r for r in rows if r["success"]]), ("failure", [r for r in rows if not r["success"]])):
        closed = [r for r in sel if r.get("err_object_m") is not None]
        out[label] = {"episodes": len(sel), "closed": len(closed),
                      "median_err_object_m": med([r["err_object_m"] for r in closed]),
                      "median_err_anchor_m": med([r["err_anchor_m"] for r in closed]),
                      "median_object_to_anchor_m": med([r["object_to_anchor_m"] for r in sel]),
                      "snapped": sum(bool(r.get("snapped")) for r in closed)}
    return out
