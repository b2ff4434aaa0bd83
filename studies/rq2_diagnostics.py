"""Why (or whether) StereoPatch and Patch MLP differ at held-out positions: the workbench's own
diagnostics on a study's evaluation episodes.

    python studies/rq2_diagnostics.py sample_data/studies/rq2 --cells stereopatch-act-9x2-s0 patch_mlp-act-9x2-s0 \\
        [--split heldout|seen|all] [--episodes 6] [--frame 0] [--json OUT]

For the first N evaluation episodes of the split, each cell's policy replays the episode (the
evaluation's own seed; recorded to a temporary folder) and, on its first frame (or ``--frame``), the workbench
diagnostics are run through their command lines:

- ``workbench support --box <object>``: the object's pixel box (its 8 corners projected through the
  recorded camera): nominal footprint ``rho``, and ``N_eff``, the object cells whose action-response
  saliency stands out of the surrounding ring (median + 3 MAD): does the policy's action depend on
  the object's cells at all?
- ``workbench attention --u --v`` (policies with cross-attention): from the object's patch, the
  mean over blocks and heads of the attention's mass on the same cell, on its 3x3 neighbourhood,
  and its mean distance in cells: does the RGB patch on the object retrieve geometry from where the
  object is, or from elsewhere?
- ``workbench saliency``: the share of the action-response saliency on the wrist camera's tokens
  (the rest is on the scene camera's fused patch tokens): which camera do the actions hinge on?
- ``workbench swap --pairs``: each replayed episode's frame with the next one's (at frame 0 the same
  start pose, the object elsewhere) as donor: ``d_depth`` (the donor's depth, own RGB), ``d_rgb``
  (the donor's RGB, own depth) and their ratio: which modality moves the first actions when the
  object moves?
- for StereoPatch, the learned relative-position bias tables ``b_row``, ``b_col`` of each block
  (their range in logits; zero at initialisation): has the offset-aware prior been learnt?

Prints one JSON object (per cell: per-episode rows and their means).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np


def object_box(ep, xy) -> list[float]:
    from stereopatch.envs.tabletop import TABLE_Z
    from stereopatch.envs.tasks import PickPlaceEnv
    from stereopatch.core.geometry import project

    h = PickPlaceEnv.HALF
    corners = np.array([[xy[0] + sx * h, xy[1] + sy * h, TABLE_Z + z] for sx in (-1, 1) for sy in (-1, 1)
                        for z in (0.0, 2 * h)])
    uv, _ = project(corners, ep.camera)
    return [float(uv[:, 0].min()), float(uv[:, 1].min()), float(uv[:, 0].max()), float(uv[:, 1].max())]


def bias_tables(policy: str) -> list[dict]:
    """Per fusion block: the range (max - min, in logits) of the learned row and column offset tables
    and their value at offset 0 (zeros at initialisation)."""
    from stereopatch.checkpoint.store import load_policy

    out = []
    for b, blk in enumerate(load_policy(policy).perception.fusion.blocks):
        r, c = blk.b_row.detach(), blk.b_col.detach()
        out.append({"block": b, "b_row_range": float(r.max() - r.min()), "b_col_range": float(c.max() - c.min()),
                    "b_row_at_0": float(r[r.numel() // 2]), "b_col_at_0": float(c[c.numel() // 2])})
    return out


def wb(*args: str) -> dict:
    """Run ``workbench ARGS --json`` (the command line, parsed as the console script parses it, in this
    process: no interpreter start and torch import per call) and return its JSON."""
    import contextlib
    import io

    from workbench.cli import main as workbench_main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = workbench_main([*args, "--json"])
    if rc != 0:
        raise RuntimeError(f"workbench {args[0]} failed ({rc}): {err.getvalue()[-2000:]}")
    return json.loads(out.getvalue())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("study")
    ap.add_argument("--cells", nargs="+", required=True)
    ap.add_argument("--split", default="heldout", choices=["seen", "heldout", "all"])
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--frame", type=int, default=0,
                    help="the frame every diagnostic looks at (default 0, the first; the object's box is its "
                         "position at reset, so keep it before the first grasp)")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    from stereopatch.data.episode import open_episode
    from stereopatch.evaluation.evaluate import Campaign, EpisodeRunner, episode_options
    from stereopatch.study import cells as C
    from stereopatch.study.report import read_episodes, split_of
    from stereopatch.study.status import load_cells

    root = Path(a.study)
    _, cells = load_cells(root)
    by_name = {c["name"]: c for c in cells}
    out = {"study": str(root), "split": a.split, "frame": a.frame, "cells": {}}
    with tempfile.TemporaryDirectory(prefix="rq2diag_") as tmp:
        for name in a.cells:
            cell = by_name[name]
            policy = str(C.train_dir(root, cell))
            eps = [e for e in read_episodes(C.cell_dir(root, cell)) if a.split in ("all", split_of(e))][: a.episodes]
            rec = Path(tmp) / cell["key"]
            n = C.eval_episodes(cell)
            runner = EpisodeRunner(Campaign(policy, cell["task"], n, int(cell["eval"]["seed"]),
                                            {"preset": cell["preset"]}, str(rec)))
            rows = []
            try:
                for e in eps:
                    runner.env.reset(seed=int(e["seed"]), options=episode_options(cell["task"], int(e["index"])))
                    xy = np.asarray(runner.env.task_state()["object_pos"])[:2]
                    r = runner.run(int(e["index"]))
                    ep_dir = rec / f"eval_{int(e['seed']):06d}"
                    ep = open_episode(ep_dir)
                    box = object_box(ep, xy)
                    sup = wb("support", "--policy", policy, "--episodes", str(ep_dir), "--frame", str(a.frame),
                             "--box", *[f"{b:.2f}" for b in box])["results"][0]
                    sal = wb("saliency", "--policy", policy, "--episodes", str(ep_dir), "--frame", str(a.frame))
                    row = {"index": int(e["index"]), "kind": e.get("kind"), "success": bool(r.success),
                           "recorded_success": bool(e.get("success")), "box": [round(b, 1) for b in box],
                           "rho": sup["rho"], "n_eff": sup["n_eff"], "covered_cells": sup["covered_cells"],
                           "wrist_saliency_fraction": sal["wrist_fraction"]}
                    if cell["variant"] == "stereopatch":
                        uc, vc = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
                        att = wb("attention", "--policy", policy, "--episodes", str(ep_dir), "--frame", str(a.frame),
                                 "--u", f"{uc:.1f}", "--v", f"{vc:.1f}")
                        hs = att["heads"]
                        row.update(attention_self_mass=float(np.mean([h["self_mass"] for h in hs])),
                                   attention_neighbourhood_mass=float(np.mean([h["neighbourhood_mass"] for h in hs])),
                                   attention_mean_distance=float(np.mean([h["mean_distance"] for h in hs])),
                                   attention_patch=att["patch"])
                    rows.append(row)
                swap = None
                if len(rows) >= 2:
                    names = [f"eval_{int(e['seed']):06d}" for e in eps]
                    pf = Path(tmp) / f"{cell['key']}_swap_pairs.json"
                    pf.write_text(json.dumps([{"base": f"{names[i]}@{a.frame}", "donor": f"{names[(i + 1) % len(names)]}@{a.frame}"}
                                              for i in range(len(names))]))
                    sw = wb("swap", "--policy", policy, "--episodes", str(rec), "--pairs", str(pf))
                    swap = {k: sw[k] for k in ("d_depth_median", "d_rgb_median", "ratio_median", "ratio_ci95",
                                               "pairs", "k", "units") if k in sw}
            finally:
                runner.close()
            keys = [k for k in rows[0] if isinstance(rows[0][k], (int, float)) and not isinstance(rows[0][k], bool)
                    and k != "index"] if rows else []
            out["cells"][name] = {"episodes": rows,
                                  "mean": {k: float(np.mean([r[k] for r in rows])) for k in keys},
                                  "replayed_as_recorded": sum(r["success"] == r["recorded_success"] for r in rows),
                                  "swap": swap}
            if cell["variant"] == "stereopatch":
                out["cells"][name]["bias_tables"] = bias_tables(policy)
    text = json.dumps(out)
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    print(text)


if __name__ == "__main__":
    main()
