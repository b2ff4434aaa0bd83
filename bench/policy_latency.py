"""Benchmark: whole-policy inference latency (Observation in, robot-unit chunk out) at batch 1.

    python bench/policy_latency.py [--preset compact|paper] [--quick] [--device D] [--dinov3 DIR] [--defm FILE]

Prints ONE JSON line: ``act_ms_p50`` / ``act_ms_p95`` (ACT), ``dp_ms_p50`` / ``dp_ms_p95`` per DDIM
step count ({"4", "10", "100"}), per-stage medians, batched throughput, ``roundtrip_max_abs_diff``
(save_policy -> load_policy, same inputs and noise), ``capture_vs_fast_action_max_abs_diff``,
parameter counts and checkpoint sizes. Weights are random (untrained): latency does not depend on
them. Without real weights the ``paper`` preset uses randomly initialised models of the real encoder
architectures (DINOv3 ViT-S/16, DeFM ViT-S/14) written to a temporary folder: same cost,
meaningless features.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stereopatch.checkpoint.store import load_policy, save_policy  # noqa: E402
from stereopatch.core.config import get_preset  # noqa: E402
from stereopatch.model.policy import build_policy  # noqa: E402
from stereopatch.core.types import CameraModel, Observation  # noqa: E402

STAGES = ("rgb_encoder", "depth_encoder", "fusion", "wrist", "head", "total")


def _pct(xs, q):
    return round(float(np.percentile(np.asarray(xs), q)), 3)


def _obs(cfg, seed=0) -> Observation:
    rng = np.random.default_rng(seed)
    H, W = cfg.perception.image_size
    depth = (0.6 + 0.4 * rng.random((H, W))).astype(np.float32)
    depth[:4] = 0.0  # a few invalid pixels, as real sensors give
    K = np.array([[W * 0.8, 0, (W - 1) / 2], [0, W * 0.8, (H - 1) / 2], [0, 0, 1]])
    return Observation(rgb=rng.integers(0, 256, (H, W, 3), dtype=np.uint8), depth=depth,
                       wrist=rng.integers(0, 256, (96, 128, 3), dtype=np.uint8),
                       state=rng.standard_normal(cfg.state_dim).astype(np.float32),
                       camera=CameraModel(K=K, T_world_from_cam=np.eye(4), width=W, height=H))


def _time_infer(policy, obs, reps, warmup=3, **kw):
    """Wall-clock ms of ``policy.infer`` (and each stage's ms) over ``reps`` warm calls."""
    for _ in range(warmup):
        policy.infer(obs, **kw)
    total, stages = [], {k: [] for k in STAGES}
    for _ in range(reps):
        t = time.perf_counter()
        out = policy.infer(obs, **kw)
        total.append((time.perf_counter() - t) * 1e3)
        for k in STAGES:
            stages[k].append(out.timing.get(k, 0.0))
    return total, {k: _pct(v, 50) for k, v in stages.items()}


def _ckpt_checks(policy, obs_list, tmp: Path, name: str):
    """(round-trip max |diff|, capture-vs-fast max |diff|, checkpoint MB) with shared noise."""
    noise = policy.sample_noise(len(obs_list), seed=0)
    d = save_policy(policy, tmp / name)
    loaded = load_policy(d, device=policy.device)
    a = policy.infer(obs_list, noise=noise)
    b = loaded.infer(obs_list, noise=noise)
    c = policy.infer(obs_list, noise=noise, capture=True)
    size = sum(f.stat().st_size for f in d.iterdir()) / 1e6
    return (float(np.abs(a.actions - b.actions).max()),
            float(np.abs(a.actions_normalized - c.actions_normalized).max()), round(size, 3))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="compact", choices=["compact", "paper"])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    ap.add_argument("--dinov3", default=None, help="paper preset: local DINOv3 model directory")
    ap.add_argument("--defm", default=None, help="paper preset: local DeFM .pth file")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--reps", type=int, default=None, help="every repetition count set to N (e.g. 1 for a smoke run)")
    ap.add_argument("--device", default="cpu", help="auto, cpu, cuda, cuda:N or mps (encoders in bf16 autocast on CUDA)")
    args = ap.parse_args()
    from stereopatch.core.device import describe, resolve_device

    dev = resolve_device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    reps = {"act": 20, "4": 20, "10": 10, "100": 3, "batch": 3} if args.quick else \
        {"act": 100, "4": 60, "10": 30, "100": 10, "batch": 10}
    if args.reps:
        reps = {k: int(args.reps) for k in reps}
    out: dict = {"bench": "policy_latency", "preset": args.preset, "quick": bool(args.quick),
                 "torch": torch.__version__, "threads": torch.get_num_threads(), "cpus": os.cpu_count(),
                 "machine": platform.machine(), "device": describe(dev),
                 "load_avg_1m_at_start": round(os.getloadavg()[0], 2)}  # other work on the CPU skews timings
    base = get_preset(args.preset)
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        if args.preset == "paper":
            from stereopatch.encoders.testing import paper_perception_with

            perc, random_w = paper_perception_with(tmp, args.dinov3, args.defm)
            base = dataclasses.replace(base, perception=perc)
            out["encoders"] = ("random-weight DINOv3 ViT-S/16 + DeFM ViT-S/14 (real architectures, meaningless "
                               "features)" if random_w else {"dinov3": perc.rgb.path, "defm": perc.depth.path})
            for k in reps:
                reps[k] = args.reps or max(3, reps[k] // 5)
        else:
            out["encoders"] = "compact seeded conv stems"
        H, W = base.perception.image_size
        out["image"] = f"{W}x{H}"
        out["grid"] = list(base.perception.grid)
        obs = _obs(base)
        obs_b = [_obs(base, seed=i) for i in range(4)]

        # -- ACT -------------------------------------------------------------------------------------
        act = build_policy(dataclasses.replace(base, head="act"), seed=0).to(dev).eval()
        ms, stages = _time_infer(act, obs, reps["act"], warmup=1 if args.reps else 3)
        out.update(act_ms_p50=_pct(ms, 50), act_ms_p95=_pct(ms, 95), act_stage_ms_p50=stages,
                   act_hz_p95=round(1e3 / _pct(ms, 95), 1))
        rt_act, cap_act, size_act = _ckpt_checks(act, obs_b, tmp, "act")
        out["act_params"] = act.parameter_counts()
        out["act_checkpoint_mb"] = size_act
        t = time.perf_counter()
        for _ in range(reps["batch"]):
            act.infer([obs] * 16)
        out["act_batch16_ms_per_obs"] = round((time.perf_counter() - t) * 1e3 / reps["batch"] / 16, 3)
        del act

        # -- DP --------------------------------------------------------------------------------------
        dp = build_policy(dataclasses.replace(base, head="dp", temporal_ensemble=None), seed=0).to(dev).eval()
        noise = dp.sample_noise(1, seed=0)[0]
        p50, p95, step_ms, dp_stages = {}, {}, {}, {}
        for steps in (4, 10, 100):
            ms, st = _time_infer(dp, obs, reps[str(steps)], warmup=1 if args.reps else 2, noise=noise, steps=steps)
            p50[str(steps)], p95[str(steps)] = _pct(ms, 50), _pct(ms, 95)
            step_ms[str(steps)] = round(st["head"] / steps, 3)
            dp_stages[str(steps)] = st
        out.update(dp_ms_p50=p50, dp_ms_p95=p95, dp_head_ms_per_step_p50=step_ms, dp_stage_ms_p50=dp_stages["4"])
        rt_dp, cap_dp, size_dp = _ckpt_checks(dp, obs_b, tmp, "dp")
        out["dp_params"] = dp.parameter_counts()
        out["dp_checkpoint_mb"] = size_dp
        small = save_policy(dp, tmp / "dp_small", training_state=False)
        out["dp_inference_checkpoint_mb"] = round(sum(f.stat().st_size for f in small.iterdir()) / 1e6, 3)

    out["roundtrip_max_abs_diff"] = max(rt_act, rt_dp)
    out["capture_vs_fast_action_max_abs_diff"] = max(cap_act, cap_dp)
    out["roundtrip_max_abs_diff_by_head"] = {"act": rt_act, "dp": rt_dp}
    out["capture_vs_fast_by_head"] = {"act": cap_act, "dp": cap_dp}
    out["act_meets_10hz_p95"] = bool(out["act_ms_p95"] < 100.0)
    out["load_avg_1m_at_end"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
