"""Benchmark: StereoPatch fusion and the ACT head at the ``paper`` preset's sizes, on both linear backends.

    OMP_NUM_THREADS=1 nice -n 5 python bench/fusion_head.py [--rounds N] [--quick]

Random weights (non-zero biases and bias tables, as after training) of the paper preset's fusion
(width 128, 4 heads, 2 blocks over a 20x40 grid: 800 RGB + 800 depth tokens) and ACT head (d_model
256, 4 heads, FFN 512, 4 encoder / 7 decoder layers, chunk 10, 805 observation tokens), batch 1. Each
round times every variant once, the order reversed every other round, so a change of machine load
hits all alike. Variants: the fusion's fast path (``fusion_fast``), its capture path with the
attention weights (``fusion_capture``) and the block pieces the viewer's frame forward chains
(``fusion_rows``: ``sa_r``, ``depth_stream``, ``query``, ``retrieve``), each on ``aten`` and
``onednn``; the head's fast path on ``aten`` and ``onednn`` and its plain forward (``head_plain``).
Prints one JSON line: ``<variant>_ms_p50`` / ``_p95`` (wall clock) and ``<variant>_cpu_ms_p50``
(this process's CPU time: less sensitive to other work on a shared machine), the largest difference
of every path from the plain formulas (``*_max_abs_err``; attention weights included), ``rounds``,
``threads``, ``load_before``, ``load_after``.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch

from stereopatch.core.config import ACTConfig, get_preset
from stereopatch.heads.act import ACTHead
from stereopatch.model.fusion import StereoPatchFusion


def _models(seed: int = 0) -> tuple[StereoPatchFusion, ACTHead, dict[str, torch.Tensor]]:
    cfg = get_preset("paper")
    torch.manual_seed(seed)
    fusion = StereoPatchFusion(cfg.perception.fusion, cfg.perception.grid).eval()
    act: ACTConfig = cfg.act
    head = ACTHead(act, cfg.state_dim, cfg.action_dim, cfg.chunk).eval()
    with torch.no_grad():
        for p in list(fusion.parameters()) + list(head.parameters()):
            if p.ndim == 1:
                p.normal_(0.0, 0.2)
    N = cfg.perception.grid[0] * cfg.perception.grid[1]
    g = torch.Generator().manual_seed(seed + 1)
    C = cfg.perception.fusion.width
    n_obs = N + 5  # the paper's 805 observation tokens (perception grid, wrist, state)
    data = {"R": torch.randn(1, N, C, generator=g), "D": torch.randn(1, N, C, generator=g),
            "O": torch.randn(1, n_obs, act.d_model, generator=g),
            "pos": 0.3 * torch.randn(n_obs, act.d_model, generator=g)}
    return fusion, head, data


def _rows(fusion: StereoPatchFusion, R: torch.Tensor, D: torch.Tensor) -> torch.Tensor:
    """The viewer's frame forward: the blocks' public pieces, keeping nothing."""
    for blk in fusion.blocks:
        Rbar = blk.sa_r(R, fusion.P)
        Dbar, k, v = blk.depth_stream(D, fusion.P)
        R, _ = blk.retrieve(Rbar, blk.query(Rbar, fusion.P), k, v)
        D = Dbar
    return R


def _variants(fusion, head, x):
    def on(backend, fn):
        def run():
            fusion.set_linear_backend(backend)
            head.set_linear_backend(backend)
            return fn()
        return run

    R, D, O, pos = x["R"], x["D"], x["O"], x["pos"]
    out = {}
    for b in ("aten", "onednn"):
        out[f"fusion_fast_{b}"] = on(b, lambda: fusion(R, D)[0])
        out[f"fusion_capture_{b}"] = on(b, lambda: fusion(R, D, capture=True))
        out[f"fusion_rows_{b}"] = on(b, lambda: _rows(fusion, R, D))
        out[f"head_{b}"] = on(b, lambda: head.predict(O, pos))
    out["head_plain"] = on("aten", lambda: head(O, pos, fast=False)[0])
    return out


def _errors(fusion, head, x, variants) -> dict[str, float]:
    with torch.enable_grad():  # the plain formulas: no cached bias, the explicit capture softmax
        T_ref, ex_ref = fusion(x["R"], x["D"], capture=True)
    T_ref = T_ref.detach()
    A_ref = variants["head_plain"]()
    err = {}
    for name, fn in variants.items():
        if name == "head_plain":
            continue
        got = fn()
        if name.startswith("fusion_capture"):
            T, ex = got
            e = max(float((a - r.detach()).abs().max()) for a, r in zip(ex["alpha"], ex_ref["alpha"]))
            err[name.replace("fusion_capture", "alpha") + "_max_abs_err"] = e
            got = T
        err[name + "_max_abs_err"] = float((got - (A_ref if name.startswith("head") else T_ref)).abs().max())
    return err


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--quick", action="store_true", help="5 rounds")
    args = ap.parse_args()
    rounds = 5 if args.quick else max(1, args.rounds)
    load_before = os.getloadavg()[0]
    fusion, head, x = _models()
    with torch.no_grad():
        variants = _variants(fusion, head, x)
        err = _errors(fusion, head, x, variants)  # also the warm-up: caches and packed weights built
        wall = {k: [] for k in variants}
        cpu = {k: [] for k in variants}
        names = list(variants)
        for r in range(rounds):
            for name in (names if r % 2 == 0 else names[::-1]):
                t, c = time.perf_counter(), time.process_time()
                variants[name]()
                wall[name].append((time.perf_counter() - t) * 1e3)
                cpu[name].append((time.process_time() - c) * 1e3)
    out: dict[str, object] = {"bench": "fusion_head", "preset": "paper", "threads": torch.get_num_threads(),
                              "rounds": rounds}
    for name in names:
        out[f"{name}_ms_p50"] = round(float(np.percentile(wall[name], 50)), 2)
        out[f"{name}_ms_p95"] = round(float(np.percentile(wall[name], 95)), 2)
        out[f"{name}_cpu_ms_p50"] = round(float(np.percentile(cpu[name], 50)), 2)
    out.update({k: float(f"{v:.3g}") for k, v in err.items()})
    out["max_abs_err"] = float(f"{max(err.values()):.3g}")
    out["load_before"], out["load_after"] = round(load_before, 2), round(os.getloadavg()[0], 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
