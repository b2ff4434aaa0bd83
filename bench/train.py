"""Benchmark: training with vs without the frozen-feature cache, and closed-loop evaluation rate.

    python bench/train.py [--quick] [--preset compact|paper] [--threads N]

Collects a few stack_extract demonstrations into a temporary folder, trains StereoPatch-ACT for a
few steps with cached features and again computing them on the fly (same seed, same batches), and
runs a short evaluation campaign with the bundled policy (or an untrained one when sample_data has
none). Prints one JSON line. With ``--preset paper`` the encoders are the real architectures
(DINOv3 ViT-S/16, DeFM ViT-S/14) with random weights: that is where the cache pays off, since the
compact stand-ins cost only a few milliseconds per image.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 is steadiest on a shared CPU)")
    ap.add_argument("--preset", default="compact", choices=["compact", "paper"])
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from stereopatch.core.config import get_preset
    from stereopatch.envs.collect import collect_episodes
    from stereopatch.evaluation.evaluate import evaluate
    from stereopatch.training.train import TrainConfig, train

    paper = a.preset == "paper"
    steps = (2 if a.quick else 4) if paper else (10 if a.quick else 40)
    batch = 4 if paper else 32
    n_eval = 0 if paper else (2 if a.quick else 6)
    cfg = get_preset(a.preset)
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        if paper:
            from stereopatch.encoders.testing import paper_perception_with

            per, _ = paper_perception_with(t)
            cfg = dataclasses.replace(cfg, perception=per)
        collect_episodes("stack_extract", 2 if paper else 4, str(t / "eps"), seed=0, progress=False,
                         preset=a.preset)
        tc = TrainConfig(steps=steps, batch_size=batch, log_every=steps, val_every=10**9, ckpt_every=10**9,
                         val_fraction=0.0, warmup=2)
        # warm the cache first: its one-off cost is reported separately, not inside the steps/s
        t0 = time.perf_counter()
        train(cfg, [str(t / "eps")], str(t / "warm"), dataclasses.replace(tc, steps=1), cache_dir=str(t / "cache"),
              progress=False)
        cache_build_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        r_c = train(cfg, [str(t / "eps")], str(t / "cached"), tc, cache_dir=str(t / "cache"), progress=False)
        cached_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        r_u = train(cfg, [str(t / "eps")], str(t / "uncached"), dataclasses.replace(tc, use_cache=False),
                    progress=False)
        uncached_s = time.perf_counter() - t0
        cached = r_c["log"][-1]["steps_per_s"]
        uncached = r_u["log"][-1]["steps_per_s"]
        bundled = ROOT / "sample_data" / "policies" / "stereopatch_act"
        policy = str(bundled) if (bundled / "model.safetensors").exists() else str(t / "cached")
        t0 = time.perf_counter()
        s = evaluate(policy, "stack_extract", n_eval, seed=100_000, progress=False) if n_eval else {"successes": None}
        eval_s = max(time.perf_counter() - t0, 1e-9)
    print(json.dumps({
        "bench": "train", "preset": a.preset, "threads": a.threads, "steps": steps, "batch_size": batch,
        "cached_steps_per_s": round(cached, 3), "uncached_steps_per_s": round(uncached, 3),
        "speedup": round(cached / uncached, 2),
        "cached_wall_s": round(cached_s, 2), "uncached_wall_s": round(uncached_s, 2),
        "cache_build_s": round(cache_build_s, 2),
        "same_final_loss": abs(r_c["loss"] - r_u["loss"]) < 1e-4 * max(1.0, abs(r_c["loss"])),
        "eval_policy": "bundled stereopatch_act" if policy == str(bundled) else "untrained",
        "eval_episodes": n_eval, "eval_successes": s["successes"],
        "eval_episodes_per_min": round(n_eval / eval_s * 60.0, 2),
    }))


if __name__ == "__main__":
    main()
