"""``workbench attention | swap | saliency | support | profile | depth-edit | deletion``: the diagnostics, headless.

Every command opens a policy (``--policy DIR``: a checkpoint folder; ``common.open_policy``) and
reaches it through the policy contract only (``workbench.diagnostics.contract``: a capability the
policy lacks is one line, ``policy X lacks <capability>: <why>``, and exit status 2), picks a frame
from an episode folder
(``--episodes DIR --episode NAME|INDEX --frame T``), prints a short text report, or with ``--json``
one JSON object (schemas in docs/diagnostics.md; the probes ``depth-edit`` and ``deletion`` run over
every episode unless ``--episode`` names one, and write ``--json OUT`` to a file, ``-`` for stdout). Bad input (unknown episode, frame out of range,
patch outside the grid, box outside the image, ...) prints one line on stderr and exits with 2.
Heavy imports (torch, the policy) happen inside the commands, so ``--help`` stays instant.

``attention``, ``saliency``, ``swap`` and ``support`` read the frames' frozen features from the
on-disk feature cache when ``stereopatch features`` (or training) stored them
(``stereopatch.training.features.CachedFeatures``: verified reads, nothing computed or written), so no
encoder runs on those frames; ``--cache-dir`` names the cache root, ``--no-feature-cache`` encodes
every frame.
"""

from __future__ import annotations

import json as _json
import math
from pathlib import Path
from typing import Any, Literal, Optional

from ..episodes import NamedEpisode
from .common import (DiagnosticsInputError, check_policy_frame, episodes_under, frame_of, frame_ref, guarded,
                     open_policy, parse_ref, print_json, select_episode, write_json)


def _serve_cached(pol: Any, frames: list[tuple[Any, int, Any]], cache_dir: Optional[str], enabled: bool) -> Any:
    """Put the stored features of ``frames`` (``(episode, t, observation)``) into a memo on the
    policy's encoders (module docstring; a StereoPatch policy only); the reader, or None."""
    from workbench.diagnostics.adapter import stored_features

    return stored_features(pol, frames, cache_dir) if enabled else None


def _policy_frame(policy: str, episodes: str, episode: str, frame: int, device: str, what: str) -> tuple[Any, Any, Any]:
    """``(opened policy, episode, observation)`` of a one-frame command: the device resolved first
    (an unavailable one is refused before any file is read), then the episode and its frame, checked
    against the policy's inputs (``what`` names the command in the refusal)."""
    op = open_policy(policy, device)
    ep = select_episode(episodes, episode)
    obs = frame_of(ep, frame)
    check_policy_frame(op.policy, obs, what)
    return op, ep, obs

# ----------------------------------------------------------------------------------------------
# attention


@guarded("attention")
def attention(policy: str, episodes: str, episode: str = "0", frame: int = 0, row: Optional[int] = None,
              col: Optional[int] = None, u: Optional[float] = None, v: Optional[float] = None,
              maps: bool = False, points: bool = False, block: int = 0, head: Optional[int] = None,
              cache_dir: Optional[str] = None, feature_cache: bool = True,
              device: str = "auto", json: bool = False) -> int:  # noqa: A002 - the flag is --json
    """Cross-attention of one RGB patch of a frame: per block and head, the map over depth cells and
    its statistics (normalised entropy, mean distance in cells, mass on the same cell and on its 3x3
    neighbourhood).

    Args:
        policy: policy checkpoint folder.
        episodes: folder of recorded episodes (or one episode folder).
        episode: episode name (path under --episodes) or index in the sorted listing.
        frame: frame index in the episode (negative counts from the end).
        row: query patch row (0 = top); default: the grid's centre row.
        col: query patch column (0 = left); default: the grid's centre column.
        u: pick the patch under this pixel column instead of --row/--col (with --v).
        v: pixel row of the query pixel (with --u).
        maps: include the (blocks, heads, H_p, W_p) maps, the bias maps and the bias tables in the JSON.
        points: include the attended depth cells as world points with weights (block --block, head --head or the head mean).
        block: fusion block for --points.
        head: head for --points (default: mean over heads).
        cache_dir: feature-cache root to read stored frozen features from (default: $STEREOPATCH_FEATURE_CACHE or ~/.cache/stereopatch/features).
        feature_cache: read stored frozen features (--no-feature-cache: run the encoders on every frame).
        device: auto, cpu, cuda, cuda:N or mps (auto: the first GPU when torch sees one).
        json: print one JSON object.
    """
    from stereopatch.core.geometry import pixel_to_cell

    from workbench.diagnostics.attention import check_patch
    from workbench.diagnostics.contract import Capability, require
    from workbench.diagnostics.engine import frame_attention

    op, ep, obs = _policy_frame(policy, episodes, episode, frame, device, "attention")
    pol = op.policy
    require(pol, Capability.ATTENTION, Capability.SUPPORT)
    H, W = obs.rgb.shape[:2]
    grid = tuple(pol.observation_spec().grid)
    if (u is None) != (v is None):
        raise DiagnosticsInputError("give both --u and --v (a pixel), or neither")
    if u is not None:
        if not (-0.5 <= u <= W - 0.5 and -0.5 <= v <= H - 0.5):
            raise DiagnosticsInputError(f"pixel ({u}, {v}) is outside the {W}x{H} image")
        r_, c_ = pixel_to_cell(u, v, (H, W), grid)
        row, col = int(r_), int(c_)
    row = grid[0] // 2 if row is None else row
    col = grid[1] // 2 if col is None else col
    check_patch(row, col, grid)
    _serve_cached(pol, [(ep, frame, obs)], cache_dir, feature_cache)
    bundle = frame_attention(pol, obs)  # with the attended cells' world points (calibrated episodes)
    pa = bundle.patch(row, col)
    out: dict[str, Any] = {"command": "attention", "policy": op.label, **frame_ref(ep, frame),
                           "image_hw": [H, W], "blocks": bundle.blocks, "heads_per_block": bundle.heads,
                           **pa.to_dict(include_maps=maps)}
    if maps:
        out["b_row"] = bundle.b_row.tolist()
        out["b_col"] = bundle.b_col.tolist()
    if points:
        if obs.camera is None:
            raise DiagnosticsInputError(f"episode {ep.name!r} is uncalibrated: no 3-D points")
        out["points"] = {"block": block, "head": head, **bundle.points(row, col, block, head).to_dict()}
    if json:
        print_json(out)
        return 0
    print(f"attention of RGB patch ({row}, {col}) on the {grid[0]}x{grid[1]} grid, episode {ep.name} frame "
          f"{out['frame']}")
    print(f"  {'block':>5} {'head':>4} {'entropy':>8} {'dist':>7} {'self':>7} {'3x3':>7}  peak")
    for s in pa.stats:
        print(f"  {s.block:>5} {s.head:>4} {s.entropy:8.4f} {s.mean_distance:7.3f} {s.self_mass:7.4f} "
              f"{s.neighbourhood_mass:7.4f}  {s.peak_cell} ({s.peak_weight:.4f})")
    print("  entropy: normalised (1 = uniform); dist: mean attention distance in cells")
    return 0


# ----------------------------------------------------------------------------------------------
# saliency


@guarded("saliency")
def saliency(policy: str, episodes: str, episode: str = "0", frame: int = 0,
             units: Literal["normalized", "raw"] = "normalized", seed: int = 0, steps: Optional[int] = None,
             top: int = 5, maps: bool = False, save: Optional[str] = None,
             upsample: Literal["bilinear", "nearest"] = "bilinear", cache_dir: Optional[str] = None,
             feature_cache: bool = True, device: str = "auto", json: bool = False) -> int:  # noqa: A002
    """Action-response saliency s_i = || u_i * grad_u_i (0.5 ||A_hat||_F^2) ||_1 of every T_sp and wrist
    token of a frame (one backward pass; DP through the fixed-noise DDIM chain).

    Args:
        policy: policy checkpoint folder.
        episodes: folder of recorded episodes (or one episode folder).
        episode: episode name (path under --episodes) or index in the sorted listing.
        frame: frame index in the episode (negative counts from the end).
        units: score A_hat in normalised action units or in robot units.
        seed: seed of the DP sampler noise (ignored by ACT).
        steps: DDIM step count (DP; default: the policy's).
        top: how many of the most salient cells to list.
        maps: include the grid maps (raw and independently normalised) in the JSON.
        save: write the maps to this .npz file (grid maps, wrist scores, image-size overlays).
        upsample: how --save brings grid maps to image size.
        cache_dir: feature-cache root to read stored frozen features from (default: $STEREOPATCH_FEATURE_CACHE or ~/.cache/stereopatch/features).
        feature_cache: read stored frozen features (--no-feature-cache: run the encoders on every frame).
        device: auto, cpu, cuda, cuda:N or mps (auto: the first GPU when torch sees one).
        json: print one JSON object.
    """
    import numpy as np

    from workbench.diagnostics.adapter import head_kind
    from workbench.diagnostics.engine import frame_saliency

    op, ep, obs = _policy_frame(policy, episodes, episode, frame, device, "saliency")
    pol = op.policy
    _serve_cached(pol, [(ep, frame, obs)], cache_dir, feature_cache)
    sal, _ = frame_saliency(pol, obs, seed=seed, steps=steps, units=units)
    m = sal.map
    order = np.argsort(m.ravel())[::-1][:max(0, top)]
    top_cells = [{"cell": [int(i // m.shape[1]), int(i % m.shape[1])], "score": float(m.ravel()[i])} for i in order]
    sampled = pol.sample_noise(1, seed, steps) is not None  # the seed matters (DP): its sampler noise
    out = {"command": "saliency", "policy": op.label, **frame_ref(ep, frame), "head": head_kind(pol),
           "seed": seed if sampled else None, "steps": steps,
           **sal.to_dict(include_maps=maps), "top_cells": top_cells}
    if save:
        np.savez_compressed(save, perception=sal.perception, wrist=sal.wrist,
                            overlay=sal.overlay(mode=upsample, normalized=True), grid=np.array(sal.grid))
        out["saved"] = save
    if json:
        print_json(out)
        return 0
    print(f"action-response saliency, episode {ep.name} frame {out['frame']} ({units} units), grid "
          f"{sal.grid[0]}x{sal.grid[1]}")
    print(f"  objective 0.5||A||^2 = {sal.objective:.5g}; perception total {out['perception_total']:.5g}, "
          f"wrist total {out['wrist_total']:.5g} ({100 * out['wrist_fraction']:.1f}% wrist)")
    for c in top_cells:
        print(f"  cell {tuple(c['cell'])}: {c['score']:.5g}")
    return 0


# ----------------------------------------------------------------------------------------------
# support


@guarded("support")
def support(policy: tuple[str, ...], episodes: str, episode: str = "0", frame: int = 0,
            box: Optional[tuple[float, float, float, float]] = None, mask: Optional[str] = None,
            k: float = 3.0, ring: int = 1, seed: int = 0, maps: bool = False, cache_dir: Optional[str] = None,
            feature_cache: bool = True, device: str = "auto", json: bool = False) -> int:  # noqa: A002
    """Patch-grid support of a target region: nominal footprint rho = |Omega| H_p W_p / (H W) cells,
    per-cell coverage, and N_eff = target cells whose saliency exceeds median + k * MAD of a ring of
    background cells. Several --policy folders (e.g. grids 10x20, 20x40, 30x60) compare on one frame.

    Args:
        policy: one or more policy checkpoint folders.
        episodes: folder of recorded episodes (or one episode folder).
        episode: episode name (path under --episodes) or index in the sorted listing.
        frame: frame index in the episode (negative counts from the end).
        box: target box U0 V0 U1 V1 in image pixels (pixel centres are integers; the box of pixels a..b is a-0.5..b+0.5).
        mask: target mask instead of a box: a .npy boolean (H, W) array.
        k: threshold = median + k * MAD of the ring cells.
        ring: ring width in cells around the target.
        seed: DP sampler seed for the saliency.
        maps: include coverage, response and hot-cell maps in the JSON.
        cache_dir: feature-cache root to read stored frozen features from (default: $STEREOPATCH_FEATURE_CACHE or ~/.cache/stereopatch/features).
        feature_cache: read stored frozen features (--no-feature-cache: run the encoders on every frame).
        device: auto, cpu, cuda, cuda:N or mps (auto: the first GPU when torch sees one).
        json: print one JSON object.
    """
    import numpy as np

    from workbench.diagnostics.support import compare_support

    from stereopatch.core.device import resolve_device

    resolve_device(device)  # an unavailable device is refused before any file is read
    if (box is None) == (mask is None):
        raise DiagnosticsInputError("give the target as --box U0 V0 U1 V1 or as --mask FILE.npy (exactly one)")
    ep = select_episode(episodes, episode)
    obs = frame_of(ep, frame)
    H, W = obs.rgb.shape[:2]
    if box is not None:
        u0, v0, u1, v1 = box
        if not (u1 > u0 and v1 > v0):
            raise DiagnosticsInputError(f"box {box} is empty: need U1 > U0 and V1 > V0")
        if u1 <= -0.5 or v1 <= -0.5 or u0 >= W - 0.5 or v0 >= H - 0.5:
            raise DiagnosticsInputError(f"box {box} lies outside the {W}x{H} image (u in [-0.5, {W - 0.5}], "
                                        f"v in [-0.5, {H - 0.5}])")
        region: Any = tuple(box)
    else:
        mp = Path(mask)
        if not mp.exists():
            raise DiagnosticsInputError(f"mask file {mask!r} does not exist")
        region = np.load(mp, allow_pickle=False)
        if region.shape != (H, W):
            raise DiagnosticsInputError(f"mask is {region.shape} but the frame is ({H}, {W})")
        region = region.astype(bool)
    pols = {}
    for i, p in enumerate(policy):
        op = open_policy(p, device)
        check_policy_frame(op.policy, obs, f"support ({op.label})")
        _serve_cached(op.policy, [(ep, frame, obs)], cache_dir, feature_cache)
        pols[op.label if op.label not in pols else f"{op.label}#{i + 1}"] = op.policy
    results = compare_support(pols, obs, region, k=k, ring=ring, seed=seed)
    out = {"command": "support", **frame_ref(ep, frame), "image_hw": [H, W],
           "region": {"box": list(box)} if box is not None else {"mask": mask, "pixels": int(region.sum())},
           "k": k, "ring": ring, "results": [r.to_dict(include_maps=maps) for r in results]}
    if json:
        print_json(out)
        return 0
    print(f"patch-grid support, episode {ep.name} frame {out['frame']}, k = {k}, ring = {ring} cells")
    for r in results:
        g = r.footprint.grid
        print(f"  {g[0]}x{g[1]}  rho {r.footprint.rho:7.2f} cells  covered {int(r.footprint.cells.sum()):4d}  "
              f"N_eff {r.n_eff:4d}  threshold {r.threshold:.4g}  ({r.label})")
    return 0


# ----------------------------------------------------------------------------------------------
# swap


@guarded("swap")
def swap(policy: str, episodes: str, episode: str = "0", frame: int = 0, donor_episode: Optional[str] = None,
         donor_frame: int = 0, pairs: Optional[str] = None, auto: bool = False,
         phase: Literal["time", "gripper"] = "time", phases: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75),
         max_pairs: int = 256, k: int = 10, units: Literal["normalized", "raw"] = "normalized",
         seed: int = 0, steps: Optional[int] = None, chunk_pairs: int = 32, n_boot: int = 2000,
         per_pair: bool = False, cache_dir: Optional[str] = None, feature_cache: bool = True,
         device: str = "auto", json: bool = False) -> int:  # noqa: A002
    """RGB / depth input swaps: d_depth = RMS(A(I, Z') - A(I, Z)), d_rgb = RMS(A(I', Z) - A(I, Z)) over the
    first k actions with wrist view and state fixed, and d_depth / d_rgb; one batched pass over all pairs.

    Pairs: the base frame (--episode/--frame) with a donor (--donor-episode/--donor-frame); or a JSON
    file (--pairs) of [{"base": "EP@T", "donor": "EP@T"}, ...]; or --auto: the pairs of the episodes' task
    over every episode in --episodes (pairing.plan_pairs: stack_extract frames at the same stack location
    and phase with different stack heights; pick_place episodes with the object elsewhere).

    Args:
        policy: policy checkpoint folder.
        episodes: folder of recorded episodes.
        episode: base episode (name or index) for a single pair.
        frame: base frame for a single pair.
        donor_episode: donor episode (name or index) for a single pair.
        donor_frame: donor frame for a single pair.
        pairs: JSON file listing pairs as {"base": "EP@T", "donor": "EP@T"}.
        auto: pair frames automatically by the episodes' task (stack_extract: same location and phase, different heights; pick_place: the object elsewhere).
        phase: --auto phase matching: normalised episode time, or time along the approach up to the first gripper closing.
        phases: --auto normalised phases tau in [0, 1] to sample in each episode pair.
        max_pairs: --auto: keep at most this many pairs, spread evenly over locations and heights (0 = all).
        k: number of leading actions of the chunk the RMS runs over.
        units: normalised action units (default) or robot units.
        seed: seed of the shared DP sampler noise (ignored by ACT).
        steps: DDIM step count (DP; default: the policy's).
        chunk_pairs: pairs per batched policy call (bounds memory).
        n_boot: bootstrap resamples for the ratio's 95% interval.
        per_pair: include every pair's deltas in the output.
        cache_dir: feature-cache root to read stored frozen features from (default: $STEREOPATCH_FEATURE_CACHE or ~/.cache/stereopatch/features).
        feature_cache: read stored frozen features (--no-feature-cache: run the encoders on every frame).
        device: auto, cpu, cuda, cuda:N or mps (auto: the first GPU when torch sees one).
        json: print one JSON object.
    """
    from workbench.diagnostics.engine import noise_fn, predict_fn
    from workbench.diagnostics.pairing import PAIRS_NEED, PLANNERS, episode_task, load_pairs, plan_pairs
    from workbench.diagnostics.swaps import SwapPair, summarize, swap_deltas

    from stereopatch.core.device import resolve_device

    resolve_device(device)  # an unavailable device is refused before the arguments' files are checked
    modes = sum([auto, pairs is not None, donor_episode is not None])
    if modes != 1:
        raise DiagnosticsInputError("choose the pairs: --auto, --pairs FILE, or --donor-episode (with --episode, "
                                    "--frame, --donor-frame) — exactly one")
    op = open_policy(policy, device)
    pol = op.policy
    swap_pairs: list[SwapPair] = []
    served: list[tuple[Any, int, Any]] = []  # (episode, frame, observation) of every pair, for the feature cache
    planned: list[dict[str, Any]] = []
    if auto:
        from stereopatch.data.store import open_episode

        eps = [NamedEpisode(open_episode(p), n) for n, p in episodes_under(episodes)]
        tasks = [episode_task(e) for e in eps if episode_task(e) in PLANNERS]
        task = max(sorted(set(tasks)), key=tasks.count) if tasks else ""  # the pairs of most episodes' task
        refs = plan_pairs(task, eps, phases=phases, phase=phase, max_pairs=max_pairs) if task else []
        if not refs:
            raise DiagnosticsInputError(f"--auto found no pairs under {episodes!r}: it needs "
                                        + (PAIRS_NEED[task] if task else " or ".join(PAIRS_NEED.values())))
        by_name = {e.name: e for e in eps}
        swap_pairs = load_pairs(refs, by_name)
        planned = [r.to_dict() for r in refs]
        for r, sp in zip(refs, swap_pairs):
            served += [(by_name[r.base_episode], r.base_frame, sp.base), (by_name[r.donor_episode], r.donor_frame, sp.donor)]
    else:
        if pairs is not None:
            pp = Path(pairs)
            if not pp.exists():
                raise DiagnosticsInputError(f"pairs file {pairs!r} does not exist")
            spec = _json.loads(pp.read_text())
            if not isinstance(spec, list) or not spec:
                raise DiagnosticsInputError(f"{pairs}: expected a non-empty JSON list of {{'base', 'donor'}} objects")
            items = []
            for i, it in enumerate(spec):
                if not isinstance(it, dict) or "base" not in it or "donor" not in it:
                    raise DiagnosticsInputError(f"{pairs}: item {i} needs 'base' and 'donor' (\"EPISODE@FRAME\")")
                items.append((parse_ref(str(it["base"])), parse_ref(str(it["donor"]))))
        else:
            items = [((episode, frame), (donor_episode, donor_frame))]
        cache: dict[str, Any] = {}
        for (be, bt), (de, dt) in items:
            for e in (be, de):
                if e not in cache:
                    cache[e] = select_episode(episodes, e)
            b_obs, d_obs = frame_of(cache[be], bt), frame_of(cache[de], dt)
            served += [(cache[be], bt, b_obs), (cache[de], dt, d_obs)]
            br, dr = frame_ref(cache[be], bt), frame_ref(cache[de], dt)
            swap_pairs.append(SwapPair(b_obs, d_obs, label=f"{br['episode']}@{br['frame']} <- "
                                       f"{dr['episode']}@{dr['frame']}", base_ref=br, donor_ref=dr))
    check_policy_frame(pol, swap_pairs[0].base, "swap")
    _serve_cached(pol, served, cache_dir, feature_cache)
    results = swap_deltas(predict_fn(pol, steps), swap_pairs, k=k, units=units, noise_fn=noise_fn(pol, steps),
                          seed=seed, chunk_pairs=chunk_pairs)
    summ = summarize(results, n_boot=n_boot, seed=seed)
    out = {"command": "swap", "policy": op.label, "mode": "auto" if auto else ("file" if pairs else "single"),
           **summ.to_dict(include_pairs=per_pair)}
    if auto:
        out["phase"] = phase
        out["phases"] = list(phases)
    if json:
        print_json(out)
        return 0
    ci = summ.ratio_ci95
    print(f"input swaps over {summ.pairs} pairs (first {summ.k} actions, {units} units)")
    print(f"  d_depth median {summ.d_depth_median:.5g}   d_rgb median {summ.d_rgb_median:.5g}")
    if math.isfinite(summ.ratio_median):
        print(f"  ratio d_depth/d_rgb median {summ.ratio_median:.3f}   95% CI [{ci[0]:.3f}, {ci[1]:.3f}] "
              f"({summ.finite_ratios} finite ratios, {summ.n_boot} bootstrap resamples)")
    else:
        print("  ratio undefined: every pair has d_rgb = 0")
    if per_pair:
        for r in results:
            print(f"  {r.label}: d_depth {r.d_depth:.5g}  d_rgb {r.d_rgb:.5g}  ratio {r.ratio:.3f}")
    return 0


# ----------------------------------------------------------------------------------------------
# profile


@guarded("profile")
def profile(policy: str, episodes: Optional[str] = None, episode: str = "0", frame: int = 0, reps: int = 30,
            warmup: int = 5, hz: float = 30.0, dp_steps: tuple[int, ...] = (), stereo: bool = True,
            stereo_baseline: Optional[float] = None, threads: Optional[int] = None,
            device: str = "auto", json: bool = False) -> int:  # noqa: A002
    """Warm batch-1 latency per stage (stereo depth, RGB encoder, depth encoder, fusion, wrist, head; DP
    per DDIM step count), p50/p95, serial sums and the headroom against a control rate.

    Args:
        policy: policy checkpoint folder.
        episodes: folder of recorded episodes to take the input frame from (default: a synthetic frame of the policy's image size).
        episode: episode name (path under --episodes) or index in the sorted listing.
        frame: frame index in the episode.
        reps: timed repetitions per stage.
        warmup: untimed warm-up runs per stage.
        hz: control rate the budget is for.
        dp_steps: DDIM step counts to profile (DP; default: the policy's, 4, 8 and 16).
        stereo: time OpenCV stereo depth on the frame's stereo pair when it has one.
        stereo_baseline: stereo baseline in metres (default: the frame's, else 0.06).
        threads: torch CPU threads (default: torch's choice).
        device: auto, cpu, cuda, cuda:N or mps (auto: the first GPU when torch sees one).
        json: print one JSON object.
    """
    import numpy as np
    import torch

    from stereopatch.core.types import Observation

    from workbench.diagnostics.engine import profile_policy

    if reps < 1:
        raise DiagnosticsInputError(f"--reps must be at least 1, got {reps}")
    if not hz > 0:
        raise DiagnosticsInputError(f"--hz must be positive, got {hz}")
    if threads:
        torch.set_num_threads(int(threads))
    op = open_policy(policy, device)
    pol = op.policy
    if episodes is not None:
        ep = select_episode(episodes, episode)
        obs = frame_of(ep, frame)
        src: dict[str, Any] = frame_ref(ep, frame)
    else:
        spec = pol.observation_spec()
        scene = next((c for c in spec.cameras if c.has_depth), spec.cameras[0])
        wrist = next((c for c in spec.cameras if c.name == "wrist"), scene)
        (H, W), (h, w) = scene.image_shape[:2], wrist.image_shape[:2]
        rng = np.random.default_rng(0)
        obs = Observation(rgb=rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
                          depth=(0.8 + 0.4 * rng.random((H, W))).astype(np.float32),
                          wrist=rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
                          state=np.zeros(spec.state_dim, np.float32))
        src = {"episode": None, "frame": None, "synthetic": True}
    check_policy_frame(pol, obs, "profile")
    budgets = profile_policy(pol, obs, reps=reps, warmup=warmup, control_hz=hz, dp_steps=dp_steps or None,
                             stereo=stereo, stereo_baseline=stereo_baseline)
    out = {"command": "profile", "policy": op.label, **src, "image_hw": list(obs.rgb.shape[:2]),
           "budgets": [b.to_dict() for b in budgets]}
    if json:
        print_json(out)
        return 0
    for b in budgets:
        print(f"{b.label}: serial p50 {b.serial_p50_ms:.2f} ms, p95 {b.serial_p95_ms:.2f} ms against "
              f"{b.budget_ms:.2f} ms ({b.control_hz:g} Hz): headroom {b.headroom_ms:+.2f} ms, "
              f"{'fits' if b.fits else 'does NOT fit'}")
        for s in b.stages:
            print(f"  {s.name:<14} p50 {s.p50_ms:8.3f}  p95 {s.p95_ms:8.3f}  {s.source}")
        if "infer_p50_ms" in b.extras:
            print(f"  {'(infer)':<14} p50 {b.extras['infer_p50_ms']:8.3f}  p95 {b.extras['infer_p95_ms']:8.3f}  "
                  "measured end to end")
    return 0


# ----------------------------------------------------------------------------------------------
# counterfactual probes: depth edit, deletion curves


def _probe_setup(policy: str, episodes: str, episode: Optional[str], device: str):
    """Resolve the device first (an unavailable one is refused before any file is read), then open
    the policy and the episodes (all under --episodes, or the one --episode names)."""
    from stereopatch.data.store import open_episode

    op = open_policy(policy, device)
    if episode is not None:
        ep = select_episode(episodes, episode)
        eps = [NamedEpisode(ep, ep.name)]
    else:
        eps = [NamedEpisode(open_episode(p), n) for n, p in episodes_under(episodes)]
    check_policy_frame(op.policy, eps[0].observation(0), "probe")
    return op, eps


@guarded("depth-edit")
def depth_edit(policy: str, episodes: str, episode: Optional[str] = None, frames: tuple[int, ...] = (),
               region: str = "auto", h_mm: tuple[float, ...] = (-30.0, -20.0, -10.0, 0.0, 10.0, 20.0, 30.0),
               readout: Literal["auto", "grasp_z", "z_mean"] = "auto", k: int = 10, per_episode: int = 4,
               seed: int = 0, steps: Optional[int] = None, n_boot: int = 2000, device: str = "auto",
               json: Optional[str] = None) -> int:  # noqa: A002 - the flag is --json
    """Depth-edit probe (metric sensitivity): add h mm to the metric depth of a region of patch cells,
    re-encode, and read the predicted grasp height (z of the first chunk action that closes the
    gripper); slope = mm of action per mm of depth (least squares per frame, mean over frames, bootstrap
    95% interval over frames), and the same for a far-away control region. One batched pass.

    Args:
        policy: policy checkpoint folder.
        episodes: folder of recorded episodes (or one episode folder).
        episode: only this episode (name or index in the sorted listing); default: every episode.
        frames: frame indices to probe in each episode (default: approach frames whose predicted chunk closes the gripper).
        region: 'auto' (the target the episode records: the stack's top block, the object) or R0,C0,R1,C1 in patch cells (inclusive).
        h_mm: depth edits in millimetres (positive = farther from the camera).
        readout: grasp_z (z at the first closing step), z_mean (mean z of the first k actions), or auto (grasp_z when every probed chunk closes).
        k: leading chunk actions the per-dimension means (and z_mean) run over.
        per_episode: frames per episode when --frames is not given.
        seed: seed of the DP sampler noise (one draw per frame) and of the bootstrap.
        steps: DDIM step count (DP; default: the policy's).
        n_boot: bootstrap resamples for the 95% intervals.
        device: auto, cpu, cuda, cuda:N or mps (auto: the first GPU when torch sees one).
        json: write one JSON object to this file ('-': print it).
    """
    from workbench.diagnostics.probes import run_depth_edit

    if len(set(h_mm)) < 2:
        raise DiagnosticsInputError(f"--h-mm needs at least two different values, got {list(h_mm)}")
    if not all(math.isfinite(h) for h in h_mm):
        raise DiagnosticsInputError(f"--h-mm values must be finite, got {list(h_mm)}")
    if per_episode < 1:
        raise DiagnosticsInputError(f"--per-episode must be at least 1, got {per_episode}")
    op, eps = _probe_setup(policy, episodes, episode, device)
    res = run_depth_edit(op.policy, eps, frames=list(frames) or None, region=region, h_mm=h_mm, readout=readout, k=k,
                         seed=seed, n_boot=n_boot, per_episode=per_episode, steps=steps)
    out = {"command": "depth-edit", "policy": op.label, "episodes": episodes, "device": op.device,
           **res.to_dict()}
    if json is not None:
        write_json(out, json)
        if json == "-":
            return 0
    ci, cci = out["slope_ci95"], out["control_slope_ci95"]

    def f(x: Any) -> str:
        return "n/a" if x is None else f"{x:+.3f}"

    print(f"depth edit over {len(out['frames'])} frames, h = {', '.join(f'{h:g}' for h in res.h_mm)} mm, "
          f"readout {res.readout}")
    print(f"  slope          {f(out['slope'])} mm/mm  95% CI [{f(ci[0])}, {f(ci[1])}]")
    print(f"  control slope  {f(out['control_slope'])} mm/mm  95% CI [{f(cci[0])}, {f(cci[1])}]")
    if out["geometric_slope"] is not None:
        print(f"  geometric      {f(out['geometric_slope'])} mm/mm (a policy that reads metric height)")
    return 0


@guarded("deletion")
def deletion(policy: str, episodes: str, episode: Optional[str] = None, frames: tuple[int, ...] = (),
             block: int = 0, k_max: int = 10, query: Optional[tuple[int, int]] = None, n_random: int = 3,
             fill: Literal["table", "donor"] = "table", donor: Optional[str] = None, k: int = 10,
             units: Literal["normalized", "raw"] = "normalized", seed: int = 0, steps: Optional[int] = None,
             device: str = "auto", json: Optional[str] = None) -> int:  # noqa: A002
    """Deletion curves (attention faithfulness): delete the k cells a query patch attends to most in
    fusion block --block (mean over heads), for k = 1..K, and measure the action delta (RMS over the
    first --k actions); compare with k random cells and k cells ranked by saliency, for depth (table
    plane fill) and RGB (mean colour fill). auc_X = mean of delta_X(k) over k = 1..K. One batched pass.

    Args:
        policy: policy checkpoint folder.
        episodes: folder of recorded episodes (or one episode folder).
        episode: only this episode (name or index in the sorted listing); default: every episode.
        frames: frame indices in each episode (default: the frame halfway through the approach).
        block: fusion block whose attention ranks the cells.
        k_max: largest number of deleted cells K.
        query: query patch ROW COL (default: the centre cell of the episode's target region).
        n_random: random cell orders averaged into the random curve.
        fill: table (table-plane depth, mean colour) or donor (the --donor frame's pixels).
        donor: donor frame EPISODE@FRAME for --fill donor.
        k: leading chunk actions the RMS runs over.
        units: normalised action units (default) or robot units.
        seed: seed of the random orders and the DP sampler noise.
        steps: DDIM step count (DP; default: the policy's).
        device: auto, cpu, cuda, cuda:N or mps (auto: the first GPU when torch sees one).
        json: write one JSON object to this file ('-': print it).
    """
    from workbench.diagnostics.probes import run_deletion

    if k_max < 1:
        raise DiagnosticsInputError(f"--k-max must be at least 1, got {k_max}")
    if n_random < 0:
        raise DiagnosticsInputError(f"--n-random must be at least 0, got {n_random}")
    if (fill == "donor") != (donor is not None):
        raise DiagnosticsInputError("--fill donor needs --donor EPISODE@FRAME (and --donor needs --fill donor)")
    op, eps = _probe_setup(policy, episodes, episode, device)
    donor_obs = None
    if donor is not None:
        de, dt = parse_ref(donor)
        donor_obs = frame_of(select_episode(episodes, de), dt)
    res = run_deletion(op.policy, eps, frames=list(frames) or None, query="auto" if query is None else tuple(query),
                       block=block, k_max=k_max, n_random=n_random, fill=fill, donor=donor_obs, k_actions=k,
                       seed=seed, steps=steps, units=units)
    out = {"command": "deletion", "policy": op.label, "episodes": episodes, "device": op.device,
           "block": block, "fill": fill, **res.to_dict()}
    if json is not None:
        write_json(out, json)
        if json == "-":
            return 0

    def f(x: Any) -> str:
        return "n/a" if x is None else f"{x:.4f}"

    print(f"deletion curves over {len(res.frames)} frames, k = 1..{k_max}, block {block}, {units} units")
    for pre, label in (("", "depth"), ("rgb_", "rgb")):
        print(f"  {label:<5} auc attention {f(out[pre + 'auc_attention'])}  random {f(out[pre + 'auc_random'])}  "
              f"saliency {f(out[pre + 'auc_saliency'])}")
    return 0
