"""Live rollout benchmark: control rate, jitter, inference latency and e-stop latency of the
embedded simulator driven by an (untrained) compact StereoPatch-ACT policy at the task's rate
(stack_extract, 20 Hz), with a viewer attached, and again with a deliberately slow viewer
(keys suffixed ``_slow_viewer``). Without ``--quick`` also through a bridge subprocess
(``_bridge``). Prints ONE JSON line.

Each configuration runs with synchronous inference (the chunk executor's semantics: the action
for observation t must be ready by the next tick, else the robot is held; the main keys) and with
asynchronous inference (keys suffixed ``_async``: continuous inference on the newest
observation, each step uses the chunks that have arrived).

The viewer does what the viewer panel does per frame (JPEG-encode the reference image,
back-project a subsampled point cloud); the slow viewer additionally stalls 0.5 s per frame, as a
browser on a bad link would. During each run the e-stop is triggered a few times at random moments
and cleared again; its latency is trigger -> hold command.

    .venv/bin/python bench/rollout.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stereopatch.data.pointcloud import depth_to_points  # noqa: E402
from workbench.rollout.controllers import AsyncPolicyController, PolicyController  # noqa: E402
from workbench.rollout.drivers import make_sim_env  # noqa: E402
from workbench.rollout.recorder import RolloutRecorder  # noqa: E402
from workbench.rollout.runner import RunConfig, Runner  # noqa: E402


def compact_policy():
    from stereopatch.core.config import get_preset
    from stereopatch.core.normalize import NormStats
    from stereopatch.model.policy import build_policy

    rng = np.random.default_rng(0)
    lo, hi = np.array([-0.1, -0.1, 0.05, 0.0]), np.array([0.1, 0.1, 0.2, 1.0])
    stats = NormStats.from_arrays(rng.uniform(lo, hi, (256, 4)), rng.uniform(lo, hi, (256, 4)))
    return build_policy(get_preset("compact"), stats, seed=0).eval()


def viewer(sub, stop: threading.Event, stall_s: float, out: dict) -> None:
    import cv2

    while not stop.is_set():
        f = sub.get(timeout=0.1)
        if f is None:
            continue
        cv2.imencode(".jpg", f.obs.rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 80])
        if f.obs.camera is not None:
            depth_to_points(f.obs.depth, f.obs.camera, f.obs.rgb, stride=4)
        out["frames"] += 1
        if stall_s:
            time.sleep(stall_s)


def one_run(env, policy, *, steps: int, episodes: int, stall_s: float, estops: int, seed: int, record: str,
            inference: str = "sync") -> dict:
    ctrl = PolicyController(policy) if inference == "sync" else AsyncPolicyController(policy)
    rec = RolloutRecorder(record, flush_every=5)
    r = Runner(env, ctrl, RunConfig(episodes=episodes, seed=seed, realtime=True, max_steps=steps), recorder=rec)
    sub = r.subscribe()
    stop = threading.Event()
    seen = {"frames": 0}
    th = threading.Thread(target=viewer, args=(sub, stop, stall_s, seen), daemon=True)
    th.start()
    rng = np.random.default_rng(seed)
    r.start()
    total = steps * episodes
    marks = sorted(rng.uniform(0.15, 0.85, estops) * total)
    states: list[str] = []
    for m in marks:
        while len(r.run_stats.env_ms) < m:  # executed steps so far (cheap; snapshot() computes statistics)
            if r.wait(0.005):
                break
        if r.state in ("finished", "error", "stopped"):
            break
        states.append(r.state)  # an e-stop during a reset waits for the (uninterruptible) sim reset
        r.estop("bench")
        t0 = time.monotonic()
        while r.state != "estopped" and time.monotonic() - t0 < 5:
            time.sleep(0.002)
        time.sleep(0.05)
        r.clear_estop()
        while r.state != "paused" and time.monotonic() - t0 < 5:
            time.sleep(0.002)
        r.resume()
    r.wait(600)
    stop.set()
    th.join(5)
    rec.close()
    getattr(ctrl, "close", lambda: None)()
    st = r.stats()
    lat = st["estop_latency_ms"]
    return {"control_hz_p50": st["control_hz_p50"], "jitter_ms_p50": st["jitter_ms_p50"],
            "jitter_ms_p99": st["jitter_ms_p99"], "inference_ms_p50": st["inference_ms_p50"],
            "inference_ms_p95": st["inference_ms_p95"], "env_ms_p50": st["env_ms_p50"],
            "estop_latency_ms_p95": float(np.percentile(lat, 95)) if lat else None,
            "estop_latency_ms_max": float(max(lat)) if lat else None, "estops": len(lat),
            "estops_during_reset": states.count("resetting"),
            "overruns": st["overruns"], "steps": st["steps"], "viewer_frames": seen["frames"],
            "viewer_dropped": sub.dropped, "recorder_wait_s": st["recorder_wait_s"],
            "watchdog_holds": st["interventions_by_kind"].get("watchdog", 0),
            "deadline_misses": st["watchdog_by_reason"].get("inference_deadline", 0), "error": r.error}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one short episode per configuration, no bridge run")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads for inference")
    args = ap.parse_args()
    steps, episodes, estops = (60, 1, 3) if args.quick else (100, 3, 8)
    policy = compact_policy()
    out: dict = {"bench": "rollout", "quick": bool(args.quick), "task": "stack_extract", "policy": "compact act (untrained)",
                 "mode": "ensemble", "cpus": os.cpu_count(), "loadavg_start": os.getloadavg()[0]}
    import torch

    torch.set_num_threads(args.threads)  # what `workbench rollout` uses by default
    out["torch_threads"] = torch.get_num_threads()
    with tempfile.TemporaryDirectory() as tmp:
        env = make_sim_env("stack_extract")
        try:
            env.reset(seed=0)  # warm the renderer and the model before timing
            for _ in range(3):
                policy.infer(env.reset(seed=0))
            fast = one_run(env, policy, steps=steps, episodes=episodes, stall_s=0.0, estops=estops, seed=100,
                           record=f"{tmp}/a")
            slow = one_run(env, policy, steps=steps, episodes=episodes, stall_s=0.5, estops=estops, seed=100,
                           record=f"{tmp}/b")
            fast_a = one_run(env, policy, steps=steps, episodes=episodes, stall_s=0.0, estops=estops, seed=100,
                             record=f"{tmp}/d", inference="async")
            slow_a = one_run(env, policy, steps=steps, episodes=episodes, stall_s=0.5, estops=estops, seed=100,
                             record=f"{tmp}/e", inference="async")
        finally:
            env.close()
        out.update(fast)
        out.update({f"{k}_slow_viewer": v for k, v in slow.items()})
        out.update({f"{k}_async": v for k, v in fast_a.items()})
        out.update({f"{k}_async_slow_viewer": v for k, v in slow_a.items()})
        if not args.quick:
            out.update({f"{k}_bridge": v for k, v in bridge_run(policy, steps, episodes, estops, tmp).items()})
    out["loadavg_end"] = os.getloadavg()[0]
    print(json.dumps(out))


def bridge_run(policy, steps: int, episodes: int, estops: int, tmp: str) -> dict:
    import subprocess

    from workbench.rollout.bridge import BridgeEnv

    root = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen([sys.executable, "-m", "workbench.cli", "bridge", "--driver", "sim:stack_extract",
                             "--port", "0", "--quiet"], cwd=root, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    try:
        line = proc.stdout.readline().decode()
        url = line.split(" on ", 1)[1].split()[0]
        env = BridgeEnv(url, timeout_s=30)
        try:
            env.reset(seed=0)
            res = one_run(env, policy, steps=steps, episodes=episodes, stall_s=0.0, estops=estops, seed=100,
                          record=f"{tmp}/c")
        finally:
            env.close()
    finally:
        proc.terminate()
        proc.wait(10)
    return res


if __name__ == "__main__":
    main()
