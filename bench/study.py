"""Benchmark: the study runner's own cost, cluster equivalence and resume after SIGKILL.

    python bench/study.py [--quick]

A small stack_extract study (two perception variants x two training seeds, a few training steps,
a few evaluation episodes each) runs three ways:

1. embedded Ray with one CPU, so cells run one after another: ``per_cell_overhead_s`` is the
   driver's wall time, less Ray's start and stop and less the time the stages themselves took
   inside their tasks, per cell (scheduling, task start-up, state files, progress);
2. on a real two-node Ray cluster on 127.0.0.1 (``ray start --head --node-ip-address 127.0.0.1``
   plus a second ``ray start --address ...``, one CPU each, stopped by this script through the
   process groups it started, never with a machine-wide ``ray stop``): ``local_vs_cluster_identical``
   says whether every cell's per-episode results equal the embedded run's;
3. ``stereopatch study run`` as a subprocess, SIGKILLed once some but not all cells finished, then
   run again with ``--resume``: ``resume_skipped_cells`` is how many finished cells the second run
   skipped, ``resume_redid_finished`` whether it rewrote any of them (must be false).

The collected demonstrations are made once and copied into the other runs' folders (they are
keyed by content, so the runs find them). torch uses one thread per task. Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

SPEC = """
[study]
name = "bench"
task = "stack_extract"
variants = ["patch_mlp", "appearance"]
seeds = [0, 1]
[[coverage]]
demos = 2
[train]
steps = {steps}
batch_size = 4
ckpt_every = 2
val_fraction = 0.0
threads = 1
[eval]
episodes = {episodes}
seed = 90000
"""


def episodes_of(out: Path, cells) -> dict[str, list]:
    from stereopatch.study.report import read_episodes

    res = {}
    for c in cells:
        eps = read_episodes(out / "cells" / c.key)
        res[c.key] = [{k: v for k, v in e.items() if k not in ("wall_s", "finished")} for e in eps]
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer steps and episodes")
    a = ap.parse_args()
    from stereopatch.core.raynet import LocalCluster
    from stereopatch.study.runner import run_study
    from stereopatch.study.spec import load_spec

    steps, episodes = (4, 2) if a.quick else (20, 4)
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench_study_") as tmp:
        t = Path(tmp)
        spec = t / "bench.toml"
        spec.write_text(SPEC.format(steps=steps, episodes=episodes))
        study = load_spec(spec)
        n = len(study.cells)

        # 0. the shared demonstrations, once
        pre = run_study(study, t / "pre", num_cpus=2, stop_after="collect", progress=False)
        assert not pre["failed"], pre["failed"]

        def fresh(name: str) -> Path:
            out = t / name
            out.mkdir()
            shutil.copytree(t / "pre" / "data", out / "data")
            return out

        # 1. embedded, one CPU: cells one after another
        emb_out = fresh("embedded")
        emb = run_study(study, emb_out, resume=True, num_cpus=1, progress=False)
        overhead = emb["overhead_s"] / max(1, n)

        # 2. a real two-node cluster on loopback
        cl_out = fresh("cluster")
        t0 = time.perf_counter()
        cluster = LocalCluster(nodes=2, cpus_per_node=1).start()
        cluster_start = time.perf_counter() - t0
        try:
            cl = run_study(study, cl_out, resume=True, ray_address=cluster.address, progress=False)
        finally:
            t0 = time.perf_counter()
            cluster.stop()
            cluster_stop = time.perf_counter() - t0
        e1, e2 = episodes_of(emb_out, study.cells), episodes_of(cl_out, study.cells)
        identical = all(len(e1[k]) == episodes for k in e1) and e1 == e2

        # 3. SIGKILL mid-study, then --resume
        kill_out = fresh("killed")
        cmd = [sys.executable, "-m", "stereopatch.cli", "study", "run", str(spec), "--out", str(kill_out),
               "--resume", "--num-cpus", "1", "--quiet"]
        p = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        evals = [kill_out / "cells" / c.key / "eval.json" for c in study.cells]
        try:
            deadline = time.monotonic() + 300
            while time.monotonic() < deadline and p.poll() is None and not any(e.is_file() for e in evals):
                time.sleep(0.1)
            killed_mid = p.poll() is None and not all(e.is_file() for e in evals)
            os.kill(p.pid, signal.SIGKILL)
            p.wait(timeout=30)
        finally:
            try:
                os.killpg(p.pid, signal.SIGKILL)  # what the killed driver had started in its session
            except ProcessLookupError:
                pass
        finished = {e: (e.read_bytes(), e.stat().st_mtime_ns) for e in evals if e.is_file()}
        again = run_study(study, kill_out, resume=True, num_cpus=1, progress=False)
        redone = any((e.read_bytes(), e.stat().st_mtime_ns) != v for e, v in finished.items())

    print(json.dumps({
        "cells": n, "cells_done": emb["done"] + emb["skipped"],
        "per_cell_overhead_s": round(overhead, 3),
        "local_vs_cluster_identical": bool(identical),
        "resume_skipped_cells": again["skipped"], "resume_finished_before_kill": len(finished),
        "resume_killed_mid_study": bool(killed_mid), "resume_redid_finished": bool(redone),
        "resume_done": again["done"] + again["skipped"],
        "cluster_nodes": 2, "cluster_cells_done": cl["done"], "cluster_start_s": round(cluster_start, 2),
        "cluster_stop_s": round(cluster_stop, 2), "embedded_ray_start_s": round(emb["ray_start_s"], 2),
        "embedded_wall_s": round(emb["wall_s"], 2), "embedded_busy_s": round(emb["busy_s"], 2),
        "steps": steps, "episodes_per_cell": episodes, "wall_s": round(time.perf_counter() - t_all, 1),
        "load_avg_1m": round(os.getloadavg()[0], 2), "torch_threads_per_task": 1,
    }))


if __name__ == "__main__":
    main()
