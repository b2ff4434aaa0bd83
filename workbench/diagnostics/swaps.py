"""RGB / depth input swaps between frames (docs/diagnostics.md, paper RQ3).

For a base frame ``(I, Z, W, s)`` and a donor frame ``(I', Z')``, with the wrist view ``W`` and the
state ``s`` of the base kept fixed:

    d_depth = RMS( A(I, Z') - A(I, Z) )        d_rgb = RMS( A(I', Z) - A(I, Z) )

over the first ``k = 10`` predicted actions and all action dimensions (normalised action units by
default, robot units with ``units="raw"``), plus ``ratio = d_depth / d_rgb``. The three predictions
of a pair share one sampler noise (common random numbers; ACT is deterministic anyway): one draw per
distinct base frame, used by every prediction made for that base. An RGB swap
replaces the reference image and, when both frames have one, the right stereo image; a depth swap
replaces the depth map only; the camera stays the base frame's.

``swap_deltas`` evaluates many pairs in batched policy calls (at most 3 inputs per pair, each
distinct input once); ``swap_deltas_loop`` is the per-pair reference. ``summarize`` gives medians and a seeded
bootstrap 95% interval of the median ratio. Automatic pairing for ``stack_extract`` lives in
``pairing.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from stereopatch.core.types import Observation, ShapeError

# predict(observations, noise (B, H_chunk, A) or None) -> (normalised (B, H_chunk, A), raw (B, H_chunk, A))
PredictFn = Callable[[list[Observation], "np.ndarray | None"], tuple[np.ndarray, np.ndarray]]
# noise_fn(n, seed) -> (n, H_chunk, A) sampler noise, or None for deterministic heads
NoiseFn = Callable[[int, int], "np.ndarray | None"]


@dataclass
class SwapPair:
    """A base and a donor frame; ``base_ref`` / ``donor_ref`` say where they came from (for reports)."""

    base: Observation
    donor: Observation
    label: str = ""
    base_ref: dict[str, Any] = field(default_factory=dict)
    donor_ref: dict[str, Any] = field(default_factory=dict)


def swapped(pair: SwapPair) -> tuple[Observation, Observation, Observation]:
    """``(base, depth-swapped (I, Z'), rgb-swapped (I', Z))`` with the base's wrist, state, camera."""
    b, d = pair.base, pair.donor
    if b.rgb.shape != d.rgb.shape or np.shape(b.depth) != np.shape(d.depth):
        raise ShapeError(f"swap pair {pair.label!r}: base images {b.rgb.shape}/{np.shape(b.depth)} and donor "
                         f"images {d.rgb.shape}/{np.shape(d.depth)} differ in size")
    depth_sw = b.replace(depth=d.depth)
    right = d.rgb_right if (b.rgb_right is not None and d.rgb_right is not None) else b.rgb_right
    rgb_sw = b.replace(rgb=d.rgb, rgb_right=right)
    return b, depth_sw, rgb_sw


def rms(x: np.ndarray) -> float:
    """Root mean square over all entries."""
    x = np.asarray(x, dtype=np.float64)
    return float(np.sqrt(np.mean(x * x))) if x.size else 0.0


def _ratio(d_depth: float, d_rgb: float) -> float:
    if d_rgb > 0:
        return d_depth / d_rgb
    return math.inf if d_depth > 0 else math.nan


@dataclass
class SwapResult:
    """Deltas of one pair: RMS over the first ``k`` actions of the chunk, in ``units``."""

    d_depth: float
    d_rgb: float
    ratio: float  # d_depth / d_rgb (inf when only d_rgb is 0, NaN when both are)
    k: int
    units: str
    label: str = ""
    base_ref: dict[str, Any] = field(default_factory=dict)
    donor_ref: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        def f(x: float) -> float | str | None:
            return None if math.isnan(x) else ("inf" if math.isinf(x) else x)

        return {"label": self.label, "base": self.base_ref, "donor": self.donor_ref, "d_depth": self.d_depth,
                "d_rgb": self.d_rgb, "ratio": f(self.ratio), "k": self.k, "units": self.units}


def _deltas(a_base: np.ndarray, a_depth: np.ndarray, a_rgb: np.ndarray, k: int) -> tuple[float, float]:
    return rms(a_depth[:k] - a_base[:k]), rms(a_rgb[:k] - a_base[:k])


def _check_units(units: str) -> None:
    if units not in ("normalized", "raw"):
        raise ValueError(f"units must be 'normalized' or 'raw', got {units!r}")


def _base_index(pairs: Sequence[SwapPair]) -> tuple[np.ndarray, int]:
    """Index of each pair's base frame among the distinct base frames (by identity), and their count."""
    seen: dict[int, int] = {}
    idx = [seen.setdefault(id(p.base), len(seen)) for p in pairs]
    return np.asarray(idx, dtype=np.int64), len(seen)


def _pair_noise(noise_fn: NoiseFn | None, pairs: Sequence[SwapPair], seed: int) -> np.ndarray | None:
    """Sampler noise per pair, ``(len(pairs), ...)``: one draw per distinct base frame, shared by every
    prediction made for that base (its own and all swaps into it: common random numbers)."""
    if noise_fn is None or not pairs:
        return None
    idx, n = _base_index(pairs)
    noise = noise_fn(n, seed)
    return None if noise is None else np.asarray(noise)[idx]


def swap_deltas(predict: PredictFn, pairs: Sequence[SwapPair], *, k: int = 10, units: str = "normalized",
                noise_fn: NoiseFn | None = None, seed: int = 0, chunk_pairs: int = 32) -> list[SwapResult]:
    """Deltas of every pair, batched: each batched ``predict`` call covers at most the inputs of
    ``chunk_pairs`` pairs (``3 * chunk_pairs`` rows; this bounds memory).

    Noise: ``noise_fn(n_bases, seed)`` gives one draw per distinct base frame; all predictions for a
    base use its draw. Inputs that occur more than once among the pairs are evaluated once: a base
    frame shared by several pairs (as automatic pairing produces), and a swapped input identical to its
    base (a frame swapped with itself: its delta is then exactly 0). With a predictor that has a
    ``swaps`` method (``stereopatch_paths.PolicyPredictor``) the frozen features of each distinct image, and the
    fusion's single-modality work, are also computed once. Results do not depend on ``chunk_pairs``
    and equal :func:`swap_deltas_loop` up to float rounding.
    """
    _check_units(units)
    if k < 1:
        raise ValueError(f"k must be at least 1, got {k}")
    if chunk_pairs < 1:
        raise ValueError(f"chunk_pairs must be at least 1, got {chunk_pairs}")
    if not pairs:
        return []
    noise = _pair_noise(noise_fn, pairs, seed)
    split = getattr(predict, "swaps", None)  # feature-sharing path of stereopatch_paths.PolicyPredictor
    if split is not None and not getattr(predict, "can_split_features", True):
        split = None
    obs: list[Any] = []
    nz_idx: list[int] = []
    row_of: dict[tuple[int, int, int], int] = {}  # (rgb source, depth source, base) identities -> row
    slots: list[tuple[int, int, int]] = []  # per pair: rows of base, depth-swapped, rgb-swapped
    for i, p in enumerate(pairs):
        b, dz, di = swapped(p)
        # split rows: (rgb source, depth source, base); plain rows: the swapped observations
        cand = ((b, (p.base, p.base, p.base), False),
                (dz, (p.base, p.donor, p.base), _same(p.base.depth, p.donor.depth)),
                (di, (p.donor, p.base, p.base),
                 _same(p.base.rgb, p.donor.rgb) and _same(p.base.rgb_right, di.rgb_right)))
        rows = []
        for o, (r_src, d_src, base), same in cand:
            if same:  # identical input to the base: reuse its row (a zero delta by definition)
                rows.append(rows[0])
                continue
            key = (id(r_src.rgb), id(d_src.depth), id(base))
            if key not in row_of:
                row_of[key] = len(obs)
                obs.append((r_src, d_src, base) if split is not None else o)
                nz_idx.append(i)
            rows.append(row_of[key])
        slots.append((rows[0], rows[1], rows[2]))
    nz = None if noise is None else noise[np.asarray(nz_idx)]
    max_rows = 3 * chunk_pairs
    if split is not None:
        a_norm, a_raw = split(obs, nz, max_batch=max_rows)
    else:
        parts = [predict(obs[s:s + max_rows], None if nz is None else nz[s:s + max_rows])
                 for s in range(0, len(obs), max_rows)]
        a_norm = np.concatenate([np.asarray(n) for n, _ in parts])
        a_raw = np.concatenate([np.asarray(r) for _, r in parts])
    a = np.asarray(a_norm if units == "normalized" else a_raw)
    kk = min(k, a.shape[1])
    out: list[SwapResult] = []
    for p, (r0, r1, r2) in zip(pairs, slots):
        dd, dr = _deltas(a[r0], a[r1], a[r2], kk)
        out.append(SwapResult(d_depth=dd, d_rgb=dr, ratio=_ratio(dd, dr), k=kk, units=units, label=p.label,
                              base_ref=dict(p.base_ref), donor_ref=dict(p.donor_ref)))
    return out


def _same(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    if a is None or b is None:
        return a is b
    return a is b or (a.shape == b.shape and np.array_equal(a, b, equal_nan=a.dtype.kind == "f"))


def swap_deltas_loop(predict: PredictFn, pairs: Sequence[SwapPair], *, k: int = 10, units: str = "normalized",
                     noise_fn: NoiseFn | None = None, seed: int = 0) -> list[SwapResult]:
    """The per-pair reference of :func:`swap_deltas`: three batch-1 ``predict`` calls per pair, nothing
    shared between calls (same noise assignment as :func:`swap_deltas`)."""
    _check_units(units)
    noise = _pair_noise(noise_fn, pairs, seed)
    out = []
    for i, p in enumerate(pairs):
        acts = []
        for o in swapped(p):
            nz = None if noise is None else noise[i:i + 1]
            a_norm, a_raw = predict([o], nz)
            acts.append(np.asarray(a_norm if units == "normalized" else a_raw)[0])
        kk = min(k, acts[0].shape[0])
        dd, dr = _deltas(acts[0], acts[1], acts[2], kk)
        out.append(SwapResult(d_depth=dd, d_rgb=dr, ratio=_ratio(dd, dr), k=kk, units=units, label=p.label,
                              base_ref=dict(p.base_ref), donor_ref=dict(p.donor_ref)))
    return out


@dataclass
class SwapSummary:
    """Medians over pairs and a bootstrap 95% interval of the median ratio (pairs resampled)."""

    pairs: int
    d_depth_median: float
    d_rgb_median: float
    ratio_median: float
    ratio_ci95: tuple[float, float]
    k: int
    units: str
    n_boot: int
    seed: int
    finite_ratios: int
    results: list[SwapResult] = field(default_factory=list)

    def to_dict(self, include_pairs: bool = True) -> dict[str, Any]:
        def f(x: float) -> float | None:
            return None if not math.isfinite(x) else x

        d: dict[str, Any] = {"pairs": self.pairs, "d_depth_median": f(self.d_depth_median),
                             "d_rgb_median": f(self.d_rgb_median), "ratio_median": f(self.ratio_median),
                             "ratio_ci95": [f(self.ratio_ci95[0]), f(self.ratio_ci95[1])], "k": self.k,
                             "units": self.units, "n_boot": self.n_boot, "seed": self.seed,
                             "finite_ratios": self.finite_ratios}
        if include_pairs:
            d["results"] = [r.to_dict() for r in self.results]
        return d


def summarize(results: Sequence[SwapResult], *, n_boot: int = 2000, seed: int = 0) -> SwapSummary:
    """Median deltas, median ratio over pairs with a finite ratio, and a seeded percentile-bootstrap
    95% interval of that median (NaN when there is no finite ratio)."""
    dd = np.array([r.d_depth for r in results], dtype=np.float64)
    dr = np.array([r.d_rgb for r in results], dtype=np.float64)
    ratios = np.array([r.ratio for r in results], dtype=np.float64)
    fin = ratios[np.isfinite(ratios)]
    nan = float("nan")
    med = float(np.median(fin)) if fin.size else nan
    ci = (nan, nan)
    if fin.size:
        rng = np.random.default_rng(seed)
        idx = rng.integers(0, fin.size, size=(n_boot, fin.size))
        boots = np.median(fin[idx], axis=1)
        ci = (float(np.percentile(boots, 2.5)), float(np.percentile(boots, 97.5)))
    return SwapSummary(pairs=len(results), d_depth_median=float(np.median(dd)) if dd.size else nan,
                       d_rgb_median=float(np.median(dr)) if dr.size else nan, ratio_median=med, ratio_ci95=ci,
                       k=results[0].k if results else 0, units=results[0].units if results else "normalized",
                       n_boot=int(n_boot), seed=int(seed), finite_ratios=int(fin.size), results=list(results))
