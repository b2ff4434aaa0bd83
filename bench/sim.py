"""Benchmark: the built-in MuJoCo simulator, its experts, its depth sources and the episode store.

    python bench/sim.py [--quick] [--seeds N]

Prints one JSON line:

- ``steps_per_s_160x320`` / ``steps_per_s_320x640``: env steps per second with the full observation
  (left + right RGB, rendered depth, wrist view) under expert actions; ``physics_steps_per_s``
  without rendering;
- ``expert_success_rate``: per task over ``--seeds`` seeds (100 by default, 20 with ``--quick``),
  plus ``pick_place_heldout``; ``expert_mean_steps``;
- ``table_height_err_mm``: worst |z - table height| of the back-projected rendered table pixels;
- ``sgbm_ms_*``, ``sgbm_median_err_mm_objects_*``, ``sgbm_median_err_mm_table_*``: OpenCV SGBM cost
  and median absolute error against rendered depth on object / table pixels (``sgbm_ms_320x640`` and
  ``sgbm_median_err_mm_objects`` are the paper-resolution figures);
- ``store_write_mb_s`` / ``store_read_mb_s``: a few expert episodes (160x320, fsync on) written
  through the native store and read back frame by frame (uncompressed MB per second).
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from stereopatch.data.depth import StereoSGBMDepth
from stereopatch.envs import make_env, make_expert
from stereopatch.envs.experts import run_expert_episode
from stereopatch.envs.tabletop import TABLE_Z
from stereopatch.core.geometry import backproject


def steps_per_s(image_size: tuple[int, int], steps: int, render: bool = True) -> float:
    env = make_env("pick_place", image_size=image_size, render=render)
    expert = make_expert(env, seed=0)
    try:
        obs = env.reset(0)
        expert.reset()
        info = env.info
        env.step(expert.act(obs, info))  # warm up the renderers
        n, t = 0, time.perf_counter()
        while n < steps:
            obs, info = env.step(expert.act(obs, info))
            n += 1
            if info.done:
                obs = env.reset(n)
                expert.reset()
                info = env.info
        return n / (time.perf_counter() - t)
    finally:
        env.close()


def expert_rates(seeds: int) -> tuple[dict[str, float], dict[str, float], dict[str, dict[str, int]]]:
    rates, mean_steps, failures = {}, {}, {}
    for key, task, kw in (("stack_extract", "stack_extract", {}), ("pick_place", "pick_place", {}),
                          ("pick_place_heldout", "pick_place", {"split": "heldout"})):
        env = make_env(task, render=False, **kw)
        expert = make_expert(env)
        ok, steps, fails = 0, [], {}
        try:
            for s in range(seeds):
                info = run_expert_episode(env, expert, s)
                ok += int(info.success)
                steps.append(info.step)
                if info.failure:
                    fails[info.failure] = fails.get(info.failure, 0) + 1
        finally:
            env.close()
        rates[key], mean_steps[key], failures[key] = ok / seeds, float(np.mean(steps)), fails
    return rates, mean_steps, failures


def depth_figures(image_size: tuple[int, int], frames: int) -> dict[str, float]:
    H, W = image_size
    tag = f"{H}x{W}"
    src = StereoSGBMDepth()
    ms, err_obj, err_table, table_err = [], [], [], []
    for task in ("stack_extract", "pick_place"):
        env = make_env(task, image_size=image_size)
        try:
            for s in range(frames):
                obs = env.reset(s)
                seg = env.render_segmentation("left")
                table = seg == env.model.geom("table").id
                objects = (seg >= 0) & ~table
                src.compute(obs)  # warm
                t = time.perf_counter()
                d = src.compute(obs)
                ms.append((time.perf_counter() - t) * 1e3)
                ok = d > 0
                err_obj.append(np.median(np.abs(d - obs.depth)[objects & ok]))
                err_table.append(np.median(np.abs(d - obs.depth)[table & ok]))
                pts, mask = backproject(obs.depth, obs.camera)
                table_err.append(np.abs(pts[table & mask][:, 2] - TABLE_Z).max())
        finally:
            env.close()
    return {f"sgbm_ms_{tag}": float(np.median(ms)),
            f"sgbm_median_err_mm_objects_{tag}": float(np.median(err_obj) * 1e3),
            f"sgbm_median_err_mm_table_{tag}": float(np.median(err_table) * 1e3),
            f"table_height_err_mm_{tag}": float(np.max(table_err) * 1e3)}


def store_figures(episodes: int) -> dict[str, float]:
    from stereopatch.data.store import EpisodeWriter, open_episode
    from stereopatch.envs.collect import _frame, episode_meta

    env = make_env("stack_extract")
    expert = make_expert(env)
    tmp = Path(tempfile.mkdtemp(prefix="bench_sim_store_"))
    try:
        # render first, then time only the store
        eps = []
        for i in range(episodes):
            frames: list[dict] = []
            obs = env.reset(i)
            expert.reset(i)
            info = env.info
            while not info.done:
                a = expert.act(obs, info)
                frames.append(_frame(obs, a, obs.depth))
                obs, info = env.step(a)
            eps.append((episode_meta(env, i, {}, expert, "rendered"), frames, info))
        raw = sum(v.nbytes for _, fr, _ in eps for f in fr for v in f.values())
        t = time.perf_counter()
        for i, (meta, frames, info) in enumerate(eps):
            with EpisodeWriter(tmp / f"ep{i}", meta, flush_every=20) as w:
                for f in frames:
                    w.append(f)
                w.close({"success": bool(info.success), "failure_class": info.failure})
        t_write = time.perf_counter() - t
        t = time.perf_counter()
        nbytes = 0
        for i in range(len(eps)):
            ep = open_episode(tmp / f"ep{i}")
            for k in range(len(ep)):
                nbytes += sum(a.nbytes for a in ep.frame(k).values())
        t_read = time.perf_counter() - t
        disk = sum(p.stat().st_size for p in tmp.rglob("*") if p.is_file())
        return {"store_write_mb_s": raw / 1e6 / t_write, "store_read_mb_s": nbytes / 1e6 / t_read,
                "store_episodes": float(episodes), "store_mb": raw / 1e6, "store_compression": raw / max(disk, 1)}
    finally:
        env.close()
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer steps, seeds and frames (about a minute)")
    ap.add_argument("--seeds", type=int, default=None, help="expert seeds per task (default 100, quick 20)")
    args = ap.parse_args()
    q = args.quick
    seeds = args.seeds or (20 if q else 100)
    t0 = time.perf_counter()
    out: dict = {"quick": q}
    out["steps_per_s_160x320"] = steps_per_s((160, 320), 150 if q else 600)
    out["steps_per_s_320x640"] = steps_per_s((320, 640), 60 if q else 300)
    out["physics_steps_per_s"] = steps_per_s((160, 320), 300 if q else 2000, render=False)
    rates, mean_steps, failures = expert_rates(seeds)
    out["expert_success_rate"] = rates
    out["expert_mean_steps"] = mean_steps
    out["expert_failures"] = failures
    out["expert_seeds"] = seeds
    low = depth_figures((160, 320), 2 if q else 10)
    high = depth_figures((320, 640), 2 if q else 10)
    out.update(low)
    out.update(high)
    out["table_height_err_mm"] = max(low["table_height_err_mm_160x320"], high["table_height_err_mm_320x640"])
    out["sgbm_median_err_mm_objects"] = high["sgbm_median_err_mm_objects_320x640"]
    out.update(store_figures(2 if q else 5))
    out["seconds"] = time.perf_counter() - t0
    print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in out.items()}))


if __name__ == "__main__":
    main()
