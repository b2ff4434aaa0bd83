"""Tiny evaluation campaigns for the gallery tests: a results file (``stereopatch eval``'s format)
whose episodes are recorded beside it (``--record``: ``record/eval_<seed>``), 64x128 frames.

Episode ``i`` of a campaign (seed ``seed + i``) has ``frames`` frames; the gripper command closes
at frame ``close_at(i)`` and opens again ``2`` frames later; odd episodes fail. ``shift`` moves the
x action from frame ``diverge_at`` on (a second policy on the same start state)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from app_toys import H, W, camera

ORDER = ["reach", "grasp", "lift"]


def close_at(i: int, frames: int) -> int:
    return 1 + i % (frames - 3)


def outcome(i: int) -> dict:
    if i % 2 == 0:
        return {"success": True, "milestones": {m: True for m in ORDER}, "failure": None}
    if i % 4 == 1:  # the grasp missed
        return {"success": False, "milestones": {"reach": True, "grasp": False, "lift": False}, "failure": "empty"}
    return {"success": False, "milestones": {m: True for m in ORDER}, "failure": "multi"}  # every milestone, still a failure


def write_campaign(root: Path, policy: Path, *, n: int = 6, frames: int = 6, seed: int = 500, shift: float = 0.0,
                   diverge_at: int = 3, record: bool = True, name: str = "camp") -> Path:
    """``root/<name>.results.jsonl`` (+ ``root/<name>_record/eval_<seed>``); returns the results file."""
    from stereopatch.data.store import EpisodeMeta, EpisodeWriter

    root.mkdir(parents=True, exist_ok=True)
    res = root / f"{name}.results.jsonl"
    rec = root / f"{name}_record"
    import os

    head = {"type": "campaign", "format": "stereopatch-eval-results", "version": 1,
            "campaign": {"policy": os.path.relpath(policy, root), "policy_id": "toy", "task": "stack_extract",
                         "seed": seed, "episodes": n, "env": {}, "schedule": "toy", "milestone_order": ORDER,
                         "record": os.path.relpath(rec, root) if record else None}, "info": {}}
    lines = [json.dumps(head)]
    for i in range(n):
        o = outcome(i)
        lines.append(json.dumps({"type": "episode", "index": i, "seed": seed + i, "success": o["success"],
                                 "milestones": o["milestones"], "failure": o["failure"], "steps": frames,
                                 "split": None, "wall_s": 0.1, "extras": {}, "kind": None}))
        if not record:
            continue
        meta = EpisodeMeta(fps=10, task="stack_extract", cameras={"rgb": camera()},
                           state_names=["x", "y", "z", "opening"], action_names=["x", "y", "z", "gripper"],
                           extra={"env_spec": {"action_low": [-0.5, -0.5, 0.0, 0.0], "action_high": [0.5, 0.5, 0.5, 1.0]}})
        rng = np.random.default_rng(seed + i)
        c = close_at(i, frames)
        with EpisodeWriter(rec / f"eval_{seed + i:06d}", meta, fsync=False) as w:
            for t in range(frames):
                rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
                rgb[:8, :8] = (10 * i % 256, 200, 30)
                g = 1.0 if c <= t < c + 2 else 0.0
                x = 0.01 * t + (shift * (t - diverge_at + 1) if t >= diverge_at else 0.0)
                w.append({"rgb": rgb, "depth": np.full((H, W), 1.0, np.float32),
                          "wrist": rng.integers(0, 256, (16, 16, 3), dtype=np.uint8),
                          "state": np.array([0.01 * t, 0.0, 0.2 - 0.01 * t, 0.04], np.float32),
                          "action": np.array([x, 0.0, 0.2, g], np.float32)})
            w.close({**{k: v for k, v in o.items() if k != "failure"}, "failure_class": o["failure"], "steps": frames,
                     "seed": seed + i})
    res.write_text("\n".join(lines) + "\n")
    return res
