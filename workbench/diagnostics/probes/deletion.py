"""Deletion curves (attention faithfulness; definition: the package docstring, docs/diagnostics.md):
cell rankings (attention, saliency, random orders), neutral fills, the batched curves over frames
(:func:`deletion_curves`) and the curves of a policy on episodes (:func:`run_deletion`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from stereopatch.core.types import Observation

from ..swaps import PredictFn, rms
from .common import Variant, _f, cells_pixel_mask, evaluate_variants, mean_colour, probe_frames, table_depth


# ----------------------------------------------------------------------------------------------
# deletion curves


def rank_cells(weights: np.ndarray) -> np.ndarray:
    """Flat cell indices ordered by decreasing weight (ties: the lower index first)."""
    w = np.asarray(weights, np.float64).ravel()
    return np.lexsort((np.arange(w.size), -w))


@dataclass
class DeletionFrame:
    """One frame's deletion inputs: rankings (flat cell orders) and the neutral fills."""

    obs: Observation
    rankings: dict[str, np.ndarray]  # name -> (N_p,) order, e.g. "attention", "saliency"
    random: np.ndarray  # (n_random, N_p) orders
    fill_depth: np.ndarray  # (H, W) float32 depth written into deleted cells
    fill_rgb: np.ndarray  # (H, W, 3) uint8 RGB written into deleted cells
    ref: dict[str, Any] = field(default_factory=dict)


def neutral_fills(obs: Observation, donor: Observation | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(fill_depth, fill_rgb)``: the table plane (median valid depth) and the mean colour, or the
    donor frame's own images."""
    if donor is not None:
        if donor.rgb.shape != obs.rgb.shape or np.shape(donor.depth) != np.shape(obs.depth):
            raise ValueError(f"the donor frame's images {donor.rgb.shape} differ in size from the frame's "
                             f"{obs.rgb.shape}")
        return np.asarray(donor.depth, np.float32), np.asarray(donor.rgb, np.uint8)
    H, W = obs.depth.shape
    return (np.full((H, W), table_depth(obs.depth), np.float32),
            np.broadcast_to(mean_colour(obs.rgb), (H, W, 3)).copy())


@dataclass
class DeletionResult:
    """Curves ``delta(k)`` for ``k = 1..K`` per modality and ranking (means over frames), and areas."""

    k: list[int]
    curves: dict[str, dict[str, list[float]]]  # modality -> ranking -> (K,) mean over frames
    frame_curves: dict[str, dict[str, np.ndarray]]  # modality -> ranking -> (F, K)
    auc: dict[str, dict[str, float | None]]  # modality -> ranking -> area
    k_actions: int
    units: str
    n_random: int
    variants: int
    frames: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"k": self.k, "k_max": self.k[-1] if self.k else 0, "k_actions": self.k_actions,
                             "units": self.units, "n_random": self.n_random, "variants": self.variants,
                             "frames": self.frames}
        for mod in self.curves:
            pre = "" if mod == "depth" else f"{mod}_"
            for name in ("attention", "random", "saliency"):
                d[f"{pre}auc_{name}"] = _f(self.auc[mod].get(name))
            d[f"{pre}curves"] = {n: [_f(x) for x in c] for n, c in self.curves[mod].items()}
        return d


def deletion_curves(predict: PredictFn, frames: Sequence[DeletionFrame], grid: tuple[int, int], *, k_max: int = 10,
                    modalities: Sequence[str] = ("depth", "rgb"), k_actions: int = 10, units: str = "normalized",
                    noise: np.ndarray | None = None, loop: bool = False, max_batch: int = 96) -> DeletionResult:
    """Deletion curves of every ranking of every frame (module docstring), one batched pass over all
    (frame, modality, deleted set) variants; a set that occurs twice in one frame is evaluated once."""
    if k_max < 1:
        raise ValueError(f"k_max must be at least 1, got {k_max}")
    if units not in ("normalized", "raw"):
        raise ValueError(f"units must be 'normalized' or 'raw', got {units!r}")
    bad = [m for m in modalities if m not in ("depth", "rgb")]
    if bad or not modalities:
        raise ValueError(f"modalities must be among depth, rgb; got {list(modalities)}")
    if not frames:
        raise ValueError("no frames to probe")
    variants: list[Variant] = []
    base_rows: list[int] = []
    plan: list[dict[str, dict[str, list[list[int]]]]] = []  # frame -> modality -> ranking -> [draw][k] rows
    for i, fr in enumerate(frames):
        o = fr.obs
        grid_n = int(grid[0]) * int(grid[1])
        orders = {n: np.asarray(r)[None] for n, r in fr.rankings.items()}
        if np.asarray(fr.random).shape[0]:
            orders["random"] = np.asarray(fr.random)
        for n, r in orders.items():
            r = np.asarray(r)
            if r.ndim != 2 or r.shape[1] != grid_n:
                raise ValueError(f"ranking {n!r} of frame {i} has shape {r.shape[1:]}, expected ({grid_n},) "
                                 f"cell orders for the {grid[0]}x{grid[1]} grid")
            if k_max > grid_n:
                raise ValueError(f"k_max {k_max} exceeds the {grid_n} cells of the grid")
        H, W = o.depth.shape
        seen: dict[tuple[str, bytes], int] = {}  # (modality, deleted cells) -> variant row
        base_rows.append(len(variants))
        variants.append(Variant(o, o, o, i))
        fp: dict[str, dict[str, list[list[int]]]] = {}
        for mod in modalities:
            fp[mod] = {}
            for n, r in orders.items():
                fp[mod][n] = []
                for order in np.asarray(r):
                    rows_k = []
                    prev = base_rows[-1]  # the set of k - 1 cells: its image is the parent of k's
                    for kk in range(1, k_max + 1):
                        cells = np.sort(order[:kk])
                        key = (mod, cells.tobytes())
                        if key not in seen:
                            mask = cells_pixel_mask(cells, grid, (H, W))
                            seen[key] = len(variants)
                            pv = variants[prev]
                            if mod == "depth":
                                d = np.array(o.depth, np.float32, copy=True)
                                d[mask] = fr.fill_depth[mask]
                                variants.append(Variant(o, o.replace(depth=d), o, i, depth_parent=pv.depth.depth))
                            else:
                                c = np.array(o.rgb, np.uint8, copy=True)
                                c[mask] = fr.fill_rgb[mask]
                                variants.append(Variant(o.replace(rgb=c), o, o, i, rgb_parent=pv.rgb.rgb))
                        prev = seen[key]
                        rows_k.append(prev)
                    fp[mod][n].append(rows_k)
        plan.append(fp)
    a_n, a_raw = evaluate_variants(predict, variants, noise, loop=loop, max_batch=max_batch)
    a = a_n if units == "normalized" else a_raw
    ka = min(int(k_actions), a.shape[1])
    frame_curves: dict[str, dict[str, np.ndarray]] = {}
    for mod in modalities:
        frame_curves[mod] = {}
        names = list(plan[0][mod])
        for n in names:
            per = []
            for i, fp in enumerate(plan):
                if n not in fp[mod]:
                    raise ValueError(f"frame {i} lacks the {n!r} ranking the first frame has")
                base = a[base_rows[i], :ka]
                draws = [[rms(a[r, :ka] - base) for r in rows_k] for rows_k in fp[mod][n]]
                per.append(np.mean(np.asarray(draws, np.float64), 0))
            frame_curves[mod][n] = np.stack(per)
    curves = {m: {n: c.mean(0).tolist() for n, c in fc.items()} for m, fc in frame_curves.items()}
    auc: dict[str, dict[str, float | None]] = {
        m: {n: float(np.mean(c)) for n, c in cs.items()} for m, cs in curves.items()}
    for m in auc:
        for n in ("attention", "random", "saliency"):
            auc[m].setdefault(n, None)
    return DeletionResult(k=list(range(1, k_max + 1)), curves=curves, frame_curves=frame_curves, auc=auc,
                          k_actions=ka, units=units, n_random=int(np.asarray(frames[0].random).shape[0]), variants=len(variants),
                          frames=[dict(f.ref) for f in frames])


def random_orders(n_cells: int, n_random: int, seed: int) -> np.ndarray:
    """``(n_random, n_cells)`` seeded random cell orders."""
    rng = np.random.default_rng(seed)
    return np.stack([rng.permutation(n_cells) for _ in range(int(n_random))]) if n_random > 0 else \
        np.zeros((0, n_cells), np.int64)

# ----------------------------------------------------------------------------------------------
# with a Policy (rankings from one frame analysis; frames of an episode)


def analysis_rankings(analysis: Any, query: tuple[int, int], block: int) -> dict[str, np.ndarray]:
    """Cell orders of one frame from its ``engine.FrameAnalysis``: ``attention`` (block ``block``'s
    attention row of patch ``query``, mean over heads; absent for policies without cross-attention)
    and ``saliency`` (the action-response saliency map)."""
    grid = tuple(analysis.saliency.grid)
    out = {"saliency": rank_cells(analysis.saliency.map)}
    att = analysis.attention
    if att is not None:
        if not 0 <= int(block) < att.blocks:
            raise ValueError(f"block {block} does not exist: the policy has fusion blocks 0..{att.blocks - 1}")
        r, c = query
        if not (0 <= r < grid[0] and 0 <= c < grid[1]):
            raise ValueError(f"query patch ({r}, {c}) is outside the {grid[0]}x{grid[1]} patch grid")
        out["attention"] = rank_cells(att.rows(r * grid[1] + c)[int(block)].mean(0))
    return out


def policy_rankings(policy: Any, obs: Observation, query: tuple[int, int], block: int, *, seed: int = 0,
                    steps: int | None = None) -> dict[str, np.ndarray]:
    """:func:`analysis_rankings` of ``obs`` under ``policy`` (one forward with capture + one backward)."""
    from ..engine import analyze_frame

    return analysis_rankings(analyze_frame(policy, obs, seed=seed, steps=steps, with_points=False), query, block)


def run_deletion(policy: Any, episodes: Sequence[Any], *, frames: Sequence[int] | None = None,
                 query: str | tuple[int, int] = "auto", block: int = 0, k_max: int = 10, n_random: int = 3,
                 fill: str = "table", donor: Observation | None = None, k_actions: int = 10, seed: int = 0,
                 modalities: Sequence[str] = ("depth", "rgb"), units: str = "normalized", steps: int | None = None,
                 hold: Any = None, loop: bool = False) -> DeletionResult:
    """Deletion curves of ``policy`` on ``episodes``. Without ``frames``, each episode's frame halfway
    through the approach; ``query`` ``auto``: the centre cell of the episode's target region (else
    ``(row, col)``); ``fill`` ``table`` (table plane, mean colour) or ``donor`` (``donor``'s images)."""
    from contextlib import nullcontext

    from ..adapter import as_diagnosable
    from ..contract import Capability, require
    from ..engine import analyze_frame, noise_fn, predict_fn

    policy = as_diagnosable(policy)
    # attention rankings join when the policy captures attention (saliency and random orders always)
    require(policy, Capability.SALIENCY, Capability.BATCHED, Capability.SUPPORT)
    if fill not in ("table", "donor"):
        raise ValueError(f"fill must be 'table' or 'donor', got {fill!r}")
    if fill == "donor" and donor is None:
        raise ValueError("fill 'donor' needs a donor frame")
    if not episodes:
        raise ValueError("no episodes to probe")
    grid = tuple(policy.observation_spec().grid)
    N = grid[0] * grid[1]
    if not 1 <= k_max <= N:
        raise ValueError(f"k_max must be in 1..{N} (the cells of the {grid[0]}x{grid[1]} grid), got {k_max}")
    if frames:
        picked = probe_frames(episodes, grid, frames=frames)
    else:
        picked = []
        for ep in episodes:
            from ..pairing import approach_end

            picked += probe_frames([ep], grid, frames=[int(round(0.5 * approach_end(ep)))])
    hold = hold if hold is not None else nullcontext()
    dfr = []
    for i, p in enumerate(picked):
        if isinstance(query, str):
            if query.strip().lower() != "auto":
                raise ValueError(f"query must be 'auto' or (row, col), got {query!r}")
            q = tuple(int(math.floor(x + 0.5)) for x in p.target.box.center)
        else:
            q = (int(query[0]), int(query[1]))
        with hold:
            an = analyze_frame(policy, p.obs, seed=seed, steps=steps, with_points=False)
        ranks = analysis_rankings(an, q, block)
        fd, fc = neutral_fills(p.obs, donor if fill == "donor" else None)
        dfr.append(DeletionFrame(obs=p.obs, rankings=ranks, random=random_orders(N, n_random, seed + i),
                                 fill_depth=fd, fill_rgb=fc,
                                 ref={"episode": p.episode, "frame": p.frame, "query": list(q), "block": int(block),
                                      "region": p.target.to_dict()}))
    return deletion_curves(predict_fn(policy, steps, hold), dfr, grid, k_max=k_max, modalities=modalities,
                           k_actions=k_actions, units=units, noise=noise_fn(policy, steps)(len(dfr), seed), loop=loop)
