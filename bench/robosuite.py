"""Benchmark: robosuite 1.5.2 as a simulator of this project (docs/simulator.md, "robosuite").

    python bench/robosuite.py [--quick] [--seeds N]

Runs in ``.venv-robosuite`` (robosuite needs MuJoCo 3.3; ``scripts/robosuite_env.sh`` builds it): this
script, started with the project's python, re-runs itself there. Prints one JSON line:

- ``env_steps_per_s``: control steps per second with the full observation (the reference camera's RGB
  and metric depth at 160x320, the 64x64 wrist view, the state) under the Lift expert's actions;
  ``physics_steps_per_s`` the same without rendering;
- ``render_ms_p50``: the rendering share of one step (a rendered step minus an unrendered one, p50
  over the steps timed);
- ``env_steps_per_s_render_samples_0`` / ``render_samples_0_speedup``: the same rendered steps with the
  renderer's anti-aliasing off (``render_samples=0``) against robosuite's default (4 samples), two
  environments, each in its own child process (one process cannot hold two robosuite renderers: their
  GL contexts are not made current per render), stepped in alternating blocks of 5 steps in one run;
  the speedup is the ratio of their median step times;
- ``expert_success``: per task, the scripted expert's success rate over ``--seeds`` reset seeds (100 by
  default, 5 with ``--quick``), rolled without rendering; ``expert_mean_steps`` per task;
- ``expert_success_measured``: the 100-seed rates measured once (``MEASURED_EXPERT_SUCCESS``: seeds
  0..99 per task, no rendering, niced, interleaved across tasks; docs/simulator.md), printed beside
  the live figure so that ``--quick`` (5 seeds) can be read against them;
- ``threads`` (1), ``load_before`` / ``load_after`` (1-minute load average).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
# this file is named robosuite.py: run as a script, its folder would shadow the robosuite package
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
RS_PY = ROOT / ".venv-robosuite" / "bin" / "python"
# the scripted experts over reset seeds 0..99 (render=False), measured on the shared 2-core CPU
MEASURED_EXPERT_SUCCESS: dict[str, dict] = {  # 2026-12-24, 1-minute load 6.6-17, about 51 min for the 300 episodes
    "robosuite/Lift": {"successes": 100, "episodes": 100, "failed_seeds": [], "steps_mean": 47.8},
    "robosuite/PickPlaceCan": {"successes": 100, "episodes": 100, "failed_seeds": [], "steps_mean": 164.9},
    "robosuite/Stack": {"successes": 94, "episodes": 100, "failed_seeds": [14, 34, 45, 70, 80, 88], "steps_mean": 124.3},
}


def _in_robosuite_venv() -> bool:
    try:
        import robosuite  # noqa: F401
    except ImportError:
        return False
    return True


def _steps_per_s(task: str, render: bool, steps: int) -> tuple[float, list[float]]:
    from stereopatch.envs.robosuite_env import RobosuiteEnv
    from stereopatch.envs.robosuite_experts import make_robosuite_expert

    env = RobosuiteEnv(task, render=render, max_steps=10**6)
    try:
        expert = make_robosuite_expert(env, noise=1.0)
        env.reset(seed=0)
        expert.reset(seed=0)
        info = env.info
        env.step(expert.act(None, info))  # warm the renderer
        times = []
        for _ in range(steps):
            t = time.perf_counter()
            _, info = env.step(expert.act(None, info))
            times.append(time.perf_counter() - t)
        return len(times) / sum(times), times
    finally:
        env.close()


def _paired_render_samples(task: str, steps: int) -> dict[str, float]:
    """Rendered steps of ``task`` with robosuite's default anti-aliasing and with it off, interleaved."""
    import numpy as np

    from stereopatch.envs.robosuite_experts import make_robosuite_expert
    from stereopatch.envs.robosuite_proc import RobosuiteProcessEnv

    envs = {n: RobosuiteProcessEnv(task, max_steps=10**6, **({} if n is None else {"render_samples": n}))
            for n in (None, 0)}
    try:
        state = {}
        for n, env in envs.items():
            expert = make_robosuite_expert(env, noise=1.0)
            env.reset(seed=0)
            expert.reset(seed=0)
            _, info = env.step(expert.act(None, env.info))  # warm the renderer
            state[n] = [expert, info]
        times: dict[Any, list[float]] = {n: [] for n in envs}
        for block in range(max(1, steps // 5)):
            for n in (list(envs) if block % 2 == 0 else list(envs)[::-1]):
                expert, info = state[n]
                for _ in range(5):
                    t = time.perf_counter()
                    _, info = envs[n].step(expert.act(None, info))
                    times[n].append(time.perf_counter() - t)
                state[n][1] = info
        med = {n: float(np.median(v)) for n, v in times.items()}
        return {"env_steps_per_s_render_samples_0": round(1.0 / med[0], 2),
                "env_steps_per_s_render_samples_default": round(1.0 / med[None], 2),
                "render_samples_0_speedup": round(med[None] / med[0], 2)}
    finally:
        for env in envs.values():
            env.close()


def run(quick: bool, seeds: int | None) -> dict:
    import numpy as np

    from stereopatch.envs.robosuite_experts import EXPERTS, expert_success

    load_before = os.getloadavg()[0]
    steps = 20 if quick else 100
    r_sps, r_t = _steps_per_s("Lift", True, steps)
    p_sps, p_t = _steps_per_s("Lift", False, steps)
    paired = _paired_render_samples("Lift", steps)
    n = seeds if seeds is not None else (5 if quick else 100)
    success, mean_steps = {}, {}
    for task in sorted(EXPERTS):
        r = expert_success(task, list(range(n)))
        success[f"robosuite/{task}"] = r["rate"]
        mean_steps[f"robosuite/{task}"] = r["steps_mean"]
    return {"env_steps_per_s": round(r_sps, 2), "physics_steps_per_s": round(p_sps, 2),
            "render_ms_p50": round(1000 * (float(np.median(r_t)) - float(np.median(p_t))), 1),
            **paired, "expert_success": success, "expert_mean_steps": mean_steps, "expert_seeds": n,
            "expert_success_measured": {t: {"rate": m["successes"] / m["episodes"], "seeds": m["episodes"]}
                                        for t, m in MEASURED_EXPERT_SUCCESS.items()},
            "image_size": [160, 320], "wrist_size": [64, 64], "threads": 1,
            "load_before": round(load_before, 2), "load_after": round(os.getloadavg()[0], 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="20 timed steps and 5 expert seeds per task")
    ap.add_argument("--seeds", type=int, default=None, help="expert seeds per task (default 100, 5 with --quick)")
    a = ap.parse_args()
    if not _in_robosuite_venv():
        if not RS_PY.exists():
            print(json.dumps({"skipped": "no .venv-robosuite: build it with `bash scripts/robosuite_env.sh`"}))
            return
        env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "OMP_NUM_THREADS": "1"}
        sys.exit(subprocess.run([str(RS_PY), __file__, *sys.argv[1:]], env=env).returncode)
    os.environ.setdefault("MUJOCO_GL", "egl")
    import logging

    logging.disable(logging.WARNING)  # robosuite's controller-config notes
    try:
        import torch  # noqa: F401  (absent in .venv-robosuite; set threads where it is)
        torch.set_num_threads(1)
    except ImportError:
        pass
    print(json.dumps(run(a.quick, a.seeds)))


if __name__ == "__main__":
    main()
