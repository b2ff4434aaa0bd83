"""Benchmark: frozen encoders + StereoPatch fusion at batch 1 (fast vs capture path).

    python bench/encode_fuse.py [--preset compact|paper] [--quick] [--device D] [--dinov3 DIR] [--defm FILE]

Prints one JSON line. Without real weights the ``paper`` preset uses randomly initialised models of
the real architectures (DINOv3 ViT-S/16, DeFM ViT-S/14): same cost, meaningless features.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time

import numpy as np
import torch

from stereopatch.core.config import get_preset
from stereopatch.model.perception import Perception


def _p(xs, q):
    return float(np.percentile(np.asarray(xs), q))


def _timeit(fn, reps, warmup=2, dev=None):
    from stereopatch.core.device import sync

    for _ in range(warmup):
        fn()
    out = []
    for _ in range(reps):
        if dev is not None:
            sync(dev)
        t = time.perf_counter()
        fn()
        if dev is not None:
            sync(dev)  # GPU work is asynchronous: the call ends when it has run
        out.append((time.perf_counter() - t) * 1e3)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="compact", choices=["compact", "paper"])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    ap.add_argument("--dinov3", default=None, help="paper preset: local DINOv3 model directory")
    ap.add_argument("--defm", default=None, help="paper preset: local DeFM .pth file")
    ap.add_argument("--device", default="cpu", help="auto, cpu, cuda, cuda:N or mps (encoders in bf16 autocast on CUDA)")
    args = ap.parse_args()
    from stereopatch.core.device import describe, resolve_device

    dev = resolve_device(args.device)
    reps = 10 if args.quick else 50
    torch.manual_seed(0)
    cfg = get_preset(args.preset).perception
    random_weights = False
    with tempfile.TemporaryDirectory() as tmp:
        if args.preset == "paper":
            from stereopatch.encoders.testing import paper_perception_with

            cfg, random_weights = paper_perception_with(tmp, args.dinov3, args.defm)
            reps = 3 if args.quick else 10
        model = Perception(cfg).eval().to(dev)
    H, W = cfg.image_size
    rgb = torch.randint(0, 256, (1, H, W, 3), dtype=torch.uint8)
    depth = 0.6 + 0.4 * torch.rand(1, H, W)
    depth[0, :4] = 0.0  # a few invalid pixels, as real sensors give
    rgb, depth = rgb.to(dev), depth.to(dev)

    with torch.inference_mode():
        rgb_ms = _timeit(lambda: model.rgb_encoder(rgb), reps, dev=dev)
        depth_ms = _timeit(lambda: model.depth_encoder(depth), reps, dev=dev)
        feats = model.features(rgb, depth)
        fast_ms = _timeit(lambda: model.tokens(feats, capture=False), reps * 2, dev=dev)
        cap_ms = _timeit(lambda: model.tokens(feats, capture=True), reps * 2, dev=dev)
        total_ms = _timeit(lambda: model(rgb, depth), reps, dev=dev)
        T_fast, _ = model.tokens(feats, capture=False)
        T_cap, trace = model.tokens(feats, capture=True)
        row_err = max(float((a.sum(-1) - 1).abs().max()) for a in trace.alpha)
        # depth invariance: run the blocks with a perturbed RGB field and compare the depth stream
        R0 = model.proj_rgb(feats["rgb"])
        D0 = model.proj_depth(feats["depth"])
        P = model.fusion.P
        R_a, D_a, R_b, D_b = R0, D0, R0 + torch.randn_like(R0), D0
        for blk in model.fusion.blocks:
            R_a, D_a, _ = blk(R_a, D_a, P)
            R_b, D_b, _ = blk(R_b, D_b, P)
        inv = float((D_a - D_b).abs().max())

    fast50, cap50 = _p(fast_ms, 50), _p(cap_ms, 50)
    out = {
        "bench": "encode_fuse",
        "preset": args.preset,
        "device": describe(dev),
        "precision": {b: e.precision_used() for b, e in (("rgb", model.rgb_encoder), ("depth", model.depth_encoder))
                      if e is not None},
        "random_weights": random_weights,
        "image_hw": [H, W],
        "grid": list(cfg.grid),
        "tokens": int(model.n_tokens),
        "width": int(model.out_dim),
        "threads": torch.get_num_threads(),
        "rgb_encoder_ms_p50": round(_p(rgb_ms, 50), 3),
        "rgb_encoder_ms_p95": round(_p(rgb_ms, 95), 3),
        "depth_encoder_ms_p50": round(_p(depth_ms, 50), 3),
        "depth_encoder_ms_p95": round(_p(depth_ms, 95), 3),
        "fusion_fast_ms_p50": round(fast50, 3),
        "fusion_capture_ms_p50": round(cap50, 3),
        "capture_over_fast": round(cap50 / fast50, 3),
        "encode_fuse_ms_p50": round(_p(total_ms, 50), 3),
        "encode_fuse_ms_p95": round(_p(total_ms, 95), 3),
        "capture_max_abs_diff": float((T_fast - T_cap).abs().max()),
        "attn_row_sum_max_err": row_err,
        "depth_invariance_max_abs_diff": inv,
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
