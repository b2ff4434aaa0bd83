"""Benchmark: what a closed-loop probe costs over the two plain campaigns it pairs.

    python bench/closed_loop_probe.py [--quick] [--policy DIR] [--episodes N] [--intervention KIND]

Prints ONE JSON line:

- ``closed_loop_probe_overhead``: wall time of the paired run (``stereopatch.evaluation.paired.run_paired``:
  control arm + intervention arm, each with its results file) over the wall time of two plain
  campaigns of the same policy, task, seed and episodes (``stereopatch.evaluation.evaluate.evaluate``,
  run back to back). 1.0 means the probe costs what the two campaigns cost; above it is the price
  of the intervention (an occlusion fill per step; a depth swap also steps and renders a donor scene);
- ``closed_loop_probe_overhead_per_step``: the same per simulated step (an intervention that makes
  episodes fail runs them to the step limit: longer episodes, not a slower loop);
- ``paired_wall_s``, ``plain_wall_s`` (both campaigns), ``episodes`` per arm, ``intervention``.

Every episode runs in this process with one torch thread (the serial executor). Episode counts
are small, so the figure is noisy on a busy CPU: the 1-minute load average before and after is
recorded.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="2 episodes per arm (default 6)")
    ap.add_argument("--policy", default=str(ROOT / "sample_data" / "policies" / "patch_mlp_act"))
    ap.add_argument("--task", default="stack_extract")
    ap.add_argument("--episodes", type=int, default=None)
    ap.add_argument("--intervention", default="occlude", choices=["occlude", "depth-edit", "depth-swap"])
    ap.add_argument("--seed", type=int, default=100000)
    a = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    from stereopatch.evaluation.evaluate import evaluate
    from stereopatch.evaluation.paired import Intervention, PairedCampaign, policy_grid, run_paired

    torch.set_num_threads(1)
    n = a.episodes or (2 if a.quick else 6)
    iv = Intervention(a.intervention, grid=policy_grid(a.policy),
                      cells=(1, 4, 8, 15) if a.intervention == "occlude" else None)
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    plain_steps = 0
    for _ in range(2):
        plain_steps += sum(r["steps"] for r in evaluate(a.policy, a.task, n, seed=a.seed, progress=False)["results"])
    plain = time.perf_counter() - t0
    with tempfile.TemporaryDirectory(prefix="bench-probe-") as tmp:
        t0 = time.perf_counter()
        s = run_paired(PairedCampaign(a.policy, a.task, n, iv, seed=a.seed), Path(tmp) / "probe.json", fsync=False)
        paired = time.perf_counter() - t0
        from stereopatch.evaluation.results import read_results

        paired_steps = sum(r.steps for f in s["results_files"].values() for r in read_results(f).episodes)
    print(json.dumps({"closed_loop_probe_overhead": round(paired / plain, 3), "paired_wall_s": round(paired, 2),
                      "closed_loop_probe_overhead_per_step": round((paired / paired_steps) / (plain / plain_steps), 3),
                      "plain_wall_s": round(plain, 2), "episodes": n, "intervention": iv.text(),
                      "difference": s["splits"]["all"]["difference"], "policy": Path(a.policy).name,
                      "task": a.task, "load_avg_1m": [round(load0, 2), round(os.getloadavg()[0], 2)]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
