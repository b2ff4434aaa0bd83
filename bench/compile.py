"""Benchmark: ``torch.compile`` against eager on this machine, for the three places it could be used.

    .venv/bin/python bench/compile.py [--quick] [--preset compact|paper] [--device D] [--threads N]

- ``fusion``: the trainable perception (projections + the two fusion blocks) on frozen features,
  batch 1 (``Policy.perception_tokens``);
- ``inference``: batch-1 tokens -> actions, the part of ``Policy.infer`` after the frozen encoders
  (perception tokens, wrist tokens, head; ``actions_from_tokens``);
- ``train_step``: ``stereopatch.training.train.train`` with ``compile=True`` against ``compile=False`` (its
  ``--compile`` flag): steps/s over the steps after the first (the first one compiles), cached
  features, on the bundled ``stack_extract`` episodes.

Each is warmed up first (compilation is outside the timings and reported as ``*_compile_s``).
Prints ONE JSON line; ``*_speedup`` = eager time / compiled time (above 1: compile helps). With
``--preset paper`` the encoders are random-weight real architectures (built locally) and the
preset's full-size fusion and head are compiled.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
EPISODES = ROOT / "sample_data" / "episodes" / "stack_extract"


def _median_ms(fn, reps: int) -> float:
    xs = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        xs.append((time.perf_counter() - t) * 1e3)
    return float(np.median(xs))


def _pair(eager, compiled, reps: int, sync) -> dict:
    """Warm both (the compiled one compiles here), then time them in alternating rounds."""
    t0 = time.perf_counter()
    compiled()
    sync()
    compile_s = time.perf_counter() - t0
    for _ in range(2):
        eager()
        compiled()
    sync()
    e, c = [], []
    for _ in range(3):  # alternate, so a load change hits both
        e.append(_median_ms(lambda: (eager(), sync()), max(1, reps // 3)))
        c.append(_median_ms(lambda: (compiled(), sync()), max(1, reps // 3)))
    em, cm = float(np.median(e)), float(np.median(c))
    return {"eager_ms": round(em, 3), "compiled_ms": round(cm, 3), "speedup": round(em / cm, 3),
            "compile_s": round(compile_s, 1)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer repetitions and training steps")
    ap.add_argument("--preset", default="compact", choices=["compact", "paper"])
    ap.add_argument("--device", default="cpu", help="auto, cpu, cuda, cuda:N or mps")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    a = ap.parse_args()
    import torch

    from stereopatch.core.config import get_preset
    from stereopatch.core.device import DeviceError, resolve_device, sync
    from stereopatch.model.policy import build_policy
    from stereopatch.training.train import TrainConfig, train

    try:
        dev = resolve_device(a.device)
    except DeviceError as e:
        print(f"bench/compile.py: {e}", file=sys.stderr)
        return 2
    torch.set_num_threads(a.threads)
    reps, steps = (9, 6) if a.quick else (30, 16)
    out: dict = {"bench": "compile", "preset": a.preset, "device": str(dev), "quick": a.quick, "threads": a.threads,
                 "torch": torch.__version__, "load_avg_1m_at_start": round(os.getloadavg()[0], 2)}
    with tempfile.TemporaryDirectory(prefix="compile-bench-") as tmp_s:
        tmp = Path(tmp_s)
        cfg = get_preset(a.preset, head="act")
        if a.preset == "paper":
            from stereopatch.encoders.testing import paper_perception_with

            per, _ = paper_perception_with(tmp / "weights")
            cfg = dataclasses.replace(cfg, perception=per)
        pol = build_policy(cfg, seed=0).to(dev).eval()
        from stereopatch.data.store import list_episodes, open_episode

        obs = open_episode(list_episodes(EPISODES)[0]).observation(3)
        t, _ = pol.to_tensors(obs)
        with torch.inference_mode():
            feats = pol.features(t["rgb"], t["depth"])  # frozen: outside what is compiled
        wrist, state = t["wrist"], t["state"]  # as workbench.diagnostics.engine.frame_tokens hands them on

        def fusion(f=feats):
            return pol.perception_tokens(f)[0]

        def infer(f=feats, w=wrist, s=state):
            T, _ = pol.perception_tokens(f)
            return pol.actions_from_tokens(T, pol.wrist_tokens(w), s)

        torch._dynamo.reset()
        c_fusion = torch.compile(fusion)
        c_infer = torch.compile(infer)

        def run(fn):
            def go():
                with torch.inference_mode():
                    return fn()
            return go

        def synced() -> None:
            sync(dev)

        out["fusion"] = _pair(run(fusion), run(c_fusion), reps, synced)
        out["inference"] = _pair(run(infer), run(c_infer), reps, synced)
        del pol
        torch._dynamo.reset()

        tc = TrainConfig(steps=steps, batch_size=8, log_every=1, val_every=10**9, ckpt_every=10**9, val_fraction=0.0,
                         warmup=2)
        cache = str(tmp / "features")
        rates, wall = {}, {}
        for comp in (False, True):
            t0 = time.perf_counter()
            r = train(cfg, [str(EPISODES)], str(tmp / f"train_{comp}"), tc, cache_dir=cache, progress=False,
                      device=str(dev), compile=comp)
            wall[comp] = time.perf_counter() - t0
            later = [x["steps_per_s"] for x in r["log"][2:]]  # after compilation (and the cache fill)
            rates[comp] = float(np.median(later))
        out["train_step"] = {"eager_ms": round(1e3 / rates[False], 2), "compiled_ms": round(1e3 / rates[True], 2),
                             "speedup": round(rates[True] / rates[False], 3), "steps": steps, "batch_size": 8,
                             "wall_s": {"eager": round(wall[False], 1), "compiled": round(wall[True], 1)}}
    out["fusion_speedup"] = out["fusion"]["speedup"]
    out["inference_speedup"] = out["inference"]["speedup"]
    out["train_step_speedup"] = out["train_step"]["speedup"]
    out["load_avg_1m_at_end"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
