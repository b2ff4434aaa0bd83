"""Benchmark: the diagnostics engine on the compact ACT policy.

    python bench/diagnostics.py [--quick] [--policy DIR] [--pairs N] [--threads N] [--device cpu|cuda]

Prints one JSON line:

- ``swap_batched_pairs_per_s``: input-swap pairs per second through ``swap_deltas`` (one batched
  pass per ``--chunk-pairs`` pairs; each distinct image encoded once, each distinct input row
  evaluated once) on the workload ``swap --auto`` produces: groups of 4 frames at one stack location
  with heights 1-4, every lower->higher pair of a group (6 pairs from 4 frames);
- ``swap_loop_pairs_per_s``: the per-pair reference (three batch-1 ``policy.infer`` calls per pair,
  nothing shared; its cost per pair does not depend on the workload);
- ``swap_speedup``: their ratio (target >= 5), both on the same thread count, timed in alternating
  rounds (``swap_speedup_rounds`` per round); ``swap_max_abs_diff``: batched vs loop deltas;
- ``swap_loop_1thread_pairs_per_s`` / ``swap_speedup_vs_best_loop``: with several threads, the loop
  also timed on one thread (batch-1 calls are often faster there) and the speedup over the faster
  of the two loops: the conservative figure;
- ``swap_disjoint_pairs_per_s`` / ``swap_speedup_disjoint``: the batched path on pairs that share no
  frame (two fresh frames per pair): what batching alone gives;
- ``frame_bundle_ms_p50`` / ``_p95``: one frame's forward with capture plus the saliency backward
  and the AttentionBundle (``engine.analyze_frame``; target p95 < 150 ms on a 2-core CPU);
- ``infer_ms_p50``: plain batch-1 ``infer`` for reference;
- ``depth_edit_frames_per_s``: frames per second through the batched depth-edit probe
  (``probes.depth_edit``: the default 7 edits on the target region and on its control region, 13
  inputs per frame; each frame's RGB image, wrist view and RGB-only fusion work once, each edited
  depth map re-encoded only where the edit reaches when the encoder is patch-local). The probes run
  on recorded frames (``--probe-episodes``, default with ``--policy``: the bundled stack_extract
  episodes, approach frames, the target each episode records; ``probe_frames_source``), or on
  synthetic frames of uniform random depth with a 2x2-cell target at the centre (``none``; there
  every edit moves the depth encoder's table reference, so every edited map is encoded whole);
  ``depth_edit_loop_frames_per_s``: the per-input reference (one batch-1 prediction per input);
  ``depth_edit_speedup``: their ratio (target >= 3), alternating rounds as for the swaps;
- ``deletion_curve_ms_p50`` / ``_p95``: one frame's deletion curves (``probes.deletion_curves``,
  K = 10, the attention, saliency and 3 random rankings, depth and RGB: up to 101 inputs, one batched
  pass; the rankings come from one frame analysis, not timed); ``deletion_loop_ms_p50`` the same
  inputs one batch-1 prediction each; ``deletion_speedup`` their ratio (target >= 3);
  ``probe_max_abs_diff``: batched vs looped readouts and curves;
- ``load_avg_1min``: the machine's 1-minute load average at the start and the end (on a shared
  2-core machine other processes' load changes every figure, the swap speedup included: with other
  busy processes, ``--threads 1`` gives the steadier and faster figures, while two torch threads
  fighting them slow batch-1 calls most and so inflate the speedup).

Without ``--policy`` it builds an untrained policy from the ``compact`` preset (same cost as a
trained one) and feeds it random frames of the preset's image size.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stereopatch.core.config import get_preset  # noqa: E402
from stereopatch.model.policy import build_policy  # noqa: E402
from stereopatch.core.types import CameraModel, Observation  # noqa: E402
from workbench.diagnostics.engine import analyze_frame, noise_fn, predict_fn  # noqa: E402
from workbench.diagnostics.swaps import SwapPair, swap_deltas, swap_deltas_loop  # noqa: E402


def _p(xs, q):
    return float(np.percentile(np.asarray(xs), q))


def _obs(rng, cfg) -> Observation:
    H, W = cfg.perception.image_size
    h, w = cfg.wrist.image_size
    K = np.array([[1.2 * W, 0, (W - 1) / 2], [0, 1.2 * W, (H - 1) / 2], [0, 0, 1]])
    cam = CameraModel(K=K, T_world_from_cam=np.eye(4), width=W, height=H)
    depth = (0.9 + 0.3 * rng.random((H, W))).astype(np.float32)
    depth[: H // 20] = 0.0  # some invalid pixels, as sensors give
    return Observation(rgb=rng.integers(0, 256, (H, W, 3), dtype=np.uint8), depth=depth,
                       wrist=rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
                       state=rng.standard_normal(cfg.state_dim).astype(np.float32), camera=cam)


def _probes(policy, pairs, args, rounds, sync) -> dict:
    """The counterfactual probes, batched vs looped, in alternating rounds (see the module docstring)."""
    from workbench.diagnostics import probes

    grid = tuple(policy.perception.grid)
    n_frames = args.probe_frames or (4 if args.quick else 8)
    eps = _probe_episodes(args)
    if eps:  # recorded frames, each probed on the target its episode records (as the commands do)
        picked = probes.probe_frames(eps, grid, region="auto", per_episode=-(-n_frames // len(eps)))[:n_frames]
        frames = [p.obs for p in picked]
        hw = frames[0].depth.shape
        masks = [probes.box_pixel_mask(p.target.box, grid, hw) for p in picked]
        cmasks = [probes.box_pixel_mask(p.control, grid, hw) for p in picked]
        query = tuple(int(x + 0.5) for x in picked[0].target.box.center)
    else:  # synthetic frames: uniform random depth, a 2x2-cell target at the centre
        distinct = list({id(o): o for p in pairs for o in (p.base, p.donor)}.values())
        frames = distinct[:n_frames]
        hw = frames[0].depth.shape
        r, c = grid[0] // 2 - 1, grid[1] // 2 - 1
        tgt = probes.CellBox(r, c, r + 1, c + 1)
        masks = [probes.box_pixel_mask(tgt, grid, hw)] * len(frames)
        cmasks = [probes.box_pixel_mask(probes.control_box(tgt, grid), grid, hw)] * len(frames)
        query = (grid[0] // 2, grid[1] // 2)
    dims = probes.ActionDims.from_names(["x", "y", "z", "gripper"] if policy.action_dim == 4 else None,
                                        policy.action_dim)
    if dims.z is None:
        dims.z = 0
    pred, nfn = predict_fn(policy), noise_fn(policy)
    nz = nfn(len(frames), 0)
    kw = dict(readout="z_mean", noise=nz, n_boot=100)
    N = grid[0] * grid[1]
    fa = analyze_frame(policy, frames[0], with_points=False)
    ranks = probes.analysis_rankings(fa, query, 0)
    fd, fc = probes.neutral_fills(frames[0])
    dfr = [probes.DeletionFrame(obs=frames[0], rankings=ranks, random=probes.random_orders(N, 3, 0), fill_depth=fd,
                                fill_rgb=fc)]
    nz1 = nfn(1, 0)
    probes.depth_edit(pred, frames[:2], masks[:2], cmasks[:2], dims, **kw)  # warm-up
    probes.deletion_curves(pred, dfr, grid, noise=nz1)
    t_b, t_l, d_b, d_l = [], [], [], []
    n_loop = max(1, len(frames) // 4)
    for _ in range(rounds):
        t = time.perf_counter()
        a = probes.depth_edit(pred, frames, masks, cmasks, dims, **kw)
        sync()
        t_b.append(time.perf_counter() - t)
        t = time.perf_counter()
        b = probes.depth_edit(pred, frames[:n_loop], masks[:n_loop], cmasks[:n_loop], dims, loop=True, **kw)
        sync()
        t_l.append(time.perf_counter() - t)
        t = time.perf_counter()
        x = probes.deletion_curves(pred, dfr, grid, noise=nz1)
        sync()
        d_b.append(time.perf_counter() - t)
        t = time.perf_counter()
        y = probes.deletion_curves(pred, dfr, grid, noise=nz1, loop=True)
        sync()
        d_l.append(time.perf_counter() - t)
    diff = float(max(np.abs(a.y[:n_loop] - b.y).max(), np.abs(a.y_control[:n_loop] - b.y_control).max(),
                     max(np.abs(np.subtract(x.curves[m][n], y.curves[m][n])).max()
                         for m in x.curves for n in x.curves[m])))
    fps_b = len(frames) / float(np.median(t_b))
    fps_l = n_loop / float(np.median(t_l))
    return {"probe_frames_source": "episodes: " + args.probe_episodes if eps else "synthetic (random depth)",
            "depth_edit_frames": len(frames), "depth_edit_inputs_per_frame": 1 + 2 * 6,
            "depth_edit_frames_per_s": round(fps_b, 3), "depth_edit_loop_frames_per_s": round(fps_l, 3),
            "depth_edit_speedup": round(fps_b / fps_l, 3),
            "deletion_inputs": x.variants,
            "deletion_curve_ms_p50": round(_p(d_b, 50) * 1e3, 2), "deletion_curve_ms_p95": round(_p(d_b, 95) * 1e3, 2),
            "deletion_loop_ms_p50": round(_p(d_l, 50) * 1e3, 2),
            "deletion_speedup": round(float(np.median(d_l)) / float(np.median(d_b)), 3),
            "probe_rounds": rounds, "probe_max_abs_diff": diff}


def _probe_episodes(args) -> list:
    """The episodes the probes run on (``--probe-episodes``): the bundled stack_extract episodes when
    a ``--policy`` is given and they exist; none (synthetic frames) for ``none`` or an untrained policy."""
    from workbench.episodes import NamedEpisode

    root = args.probe_episodes
    if root is None:
        default = Path(__file__).resolve().parents[1] / "sample_data" / "episodes" / "stack_extract"
        root = str(default) if args.policy and default.is_dir() else "none"
        args.probe_episodes = root
    if root == "none":
        return []
    from stereopatch.data.store import open_episode

    paths = sorted(p.parent for p in Path(root).glob("*/manifest.json")) or [Path(root)]
    return [NamedEpisode(open_episode(p), p.name) for p in paths]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer pairs and repetitions")
    ap.add_argument("--policy", default=None, help="a policy checkpoint folder (default: untrained compact ACT)")
    ap.add_argument("--pairs", type=int, default=None, help="swap pairs for the batched run")
    ap.add_argument("--loop-pairs", type=int, default=None, help="swap pairs for the per-pair loop")
    ap.add_argument("--chunk-pairs", type=int, default=32)
    ap.add_argument("--rounds", type=int, default=None, help="alternating batched / looped timing rounds")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--probe-frames", type=int, default=None, help="frames of the depth-edit run")
    ap.add_argument("--only-probes", action="store_true", help="time only the counterfactual probes")
    ap.add_argument("--probe-episodes", default=None,
                    help="episode folder the probes run on (default with --policy: the bundled stack_extract "
                         "episodes; 'none': synthetic random-depth frames)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    load_start = os.getloadavg()[0]  # other processes' load skews every figure: record it
    n_pairs = args.pairs or (36 if args.quick else 96)
    n_loop = args.loop_pairs or (6 if args.quick else 12)
    rounds = args.rounds or (3 if args.quick else 5)
    reps = 15 if args.quick else 40

    if args.policy:
        from stereopatch.checkpoint.store import load_policy

        policy = load_policy(args.policy)
        untrained = False
    else:
        policy = build_policy(get_preset("compact"), seed=0)
        untrained = True
    policy = policy.eval().to(args.device)
    cfg = policy.cfg
    rng = np.random.default_rng(0)
    # the --auto workload: per location 4 frames (heights 1..4), every lower -> higher pair
    pairs = []
    while len(pairs) < n_pairs:
        group = [_obs(rng, cfg) for _ in range(4)]
        pairs += [SwapPair(group[a], group[b], label=f"{len(pairs)}") for a in range(4) for b in range(a + 1, 4)]
    pairs = pairs[:n_pairs]
    disjoint = [SwapPair(_obs(rng, cfg), _obs(rng, cfg)) for _ in range(n_pairs)]
    pred, nfn = predict_fn(policy), noise_fn(policy)

    def sync():
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()

    if args.only_probes:
        pr = _probes(policy, pairs, args, rounds, sync)
        print(json.dumps({"bench": "diagnostics", "policy": args.policy or "compact preset (untrained)",
                          "untrained": untrained, "head": policy.head_kind, "grid": list(policy.perception.grid),
                          "device": args.device, "threads": torch.get_num_threads(), **pr,
                          "load_avg_1min": [round(load_start, 2), round(os.getloadavg()[0], 2)],
                          "cpu_count": os.cpu_count()}))
        return
    swap_deltas(pred, pairs, noise_fn=nfn, chunk_pairs=args.chunk_pairs)  # warm-up at the timed batch shapes
    swap_deltas_loop(pred, pairs[:1], noise_fn=nfn)
    sync()
    # the batched and the looped runs alternate, round after round, so that drifts in the machine's
    # speed (other tenants of a shared host) hit both alike; the speedup is the ratio of the medians
    t_batched, t_loop, t_disjoint, t_loop1 = [], [], [], []
    threads = torch.get_num_threads()
    for _ in range(rounds):
        t = time.perf_counter()
        batched = swap_deltas(pred, pairs, noise_fn=nfn, chunk_pairs=args.chunk_pairs)
        sync()
        t_batched.append(time.perf_counter() - t)
        t = time.perf_counter()
        loop = swap_deltas_loop(pred, pairs[:n_loop], noise_fn=nfn)
        sync()
        t_loop.append(time.perf_counter() - t)
        t = time.perf_counter()
        swap_deltas(pred, disjoint, noise_fn=nfn, chunk_pairs=args.chunk_pairs)
        sync()
        t_disjoint.append(time.perf_counter() - t)
        if threads > 1 and args.device == "cpu":  # batch-1 calls often run faster on one thread
            torch.set_num_threads(1)
            t = time.perf_counter()
            swap_deltas_loop(pred, pairs[:n_loop], noise_fn=nfn)
            t_loop1.append(time.perf_counter() - t)
            torch.set_num_threads(threads)
    # the loop's subset, batched the same way, for the equality check
    ref = swap_deltas(pred, pairs[:n_loop], noise_fn=nfn, chunk_pairs=args.chunk_pairs)
    diff = max(max(abs(a.d_depth - b.d_depth), abs(a.d_rgb - b.d_rgb)) for a, b in zip(ref, loop))
    batched_ps, loop_ps = n_pairs / float(np.median(t_batched)), n_loop / float(np.median(t_loop))
    round_speedups = [(n_pairs / b) / (n_loop / lp) for b, lp in zip(t_batched, t_loop)]
    disjoint_ps = n_pairs / float(np.median(t_disjoint))
    loop1_ps = n_loop / float(np.median(t_loop1)) if t_loop1 else loop_ps

    obs = pairs[0].base
    for _ in range(3):
        analyze_frame(policy, obs)
    bundle_ms = []
    for _ in range(reps):
        sync()
        t = time.perf_counter()
        fa = analyze_frame(policy, obs)
        sync()
        bundle_ms.append((time.perf_counter() - t) * 1e3)
    nz = None if policy.head_kind == "act" else policy.sample_noise(1, seed=0)[0]
    for _ in range(3):
        policy.infer(obs, noise=nz)
    infer_ms = []
    for _ in range(reps):
        sync()
        t = time.perf_counter()
        policy.infer(obs, noise=nz)
        sync()
        infer_ms.append((time.perf_counter() - t) * 1e3)

    probe_out = _probes(policy, pairs, args, rounds, sync)
    load_end = os.getloadavg()[0]
    out = {
        "bench": "diagnostics",
        "policy": args.policy or "compact preset (untrained)",
        "untrained": untrained,
        "head": policy.head_kind,
        "grid": list(policy.perception.grid),
        "image_hw": list(obs.rgb.shape[:2]),
        "device": args.device,
        "threads": torch.get_num_threads(),
        "swap_workload": "auto-pairing shape: groups of 4 frames, 6 lower->higher pairs per group",
        "swap_pairs": n_pairs,
        "swap_loop_pairs": n_loop,
        "swap_chunk_pairs": args.chunk_pairs,
        "swap_batched_pairs_per_s": round(batched_ps, 3),
        "swap_loop_pairs_per_s": round(loop_ps, 3),
        "swap_speedup": round(batched_ps / loop_ps, 3),
        "swap_loop_1thread_pairs_per_s": round(loop1_ps, 3),
        "swap_speedup_vs_best_loop": round(batched_ps / max(loop_ps, loop1_ps), 3),
        "swap_rounds": rounds,
        "swap_speedup_rounds": [round(x, 3) for x in round_speedups],
        "swap_max_abs_diff": diff,
        "swap_disjoint_pairs_per_s": round(disjoint_ps, 3),
        "swap_speedup_disjoint": round(disjoint_ps / loop_ps, 3),
        "swap_ratio_median": float(np.median([r.ratio for r in batched if np.isfinite(r.ratio)])),
        "frame_bundle_ms_p50": round(_p(bundle_ms, 50), 3),
        "frame_bundle_ms_p95": round(_p(bundle_ms, 95), 3),
        "frame_bundle_reps": reps,
        "infer_ms_p50": round(_p(infer_ms, 50), 3),
        "infer_ms_p95": round(_p(infer_ms, 95), 3),
        "saliency_peak_cell": fa.saliency.to_dict(include_maps=False)["peak_cell"],
        **probe_out,
        "load_avg_1min": [round(load_start, 2), round(load_end, 2)],
        "cpu_count": os.cpu_count(),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
