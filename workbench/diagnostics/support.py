"""Patch-grid support of a target region (docs/diagnostics.md; the paper's RQ4 rho and N_eff).

Pixel convention (as in ``stereopatch.core.geometry``): integer pixel coordinates are pixel centres, so an
``H x W`` image spans ``[-0.5, W - 0.5] x [-0.5, H - 0.5]`` and pixel ``(u, v)`` is the unit square
around its centre. Cells tile that span evenly (``geometry.cell_box``).

- A region Omega is a box ``(u0, v0, u1, v1)`` in those continuous coordinates (edges: the box of
  pixels ``a..b`` inclusive is ``a - 0.5 .. b + 0.5``; ``geometry.cell_box`` gives a cell's box), or a
  boolean ``(H, W)`` mask of pixels. ``|Omega|`` is its area in pixels.
- Nominal footprint ``rho = |Omega| * H_p * W_p / (H * W)`` cells.
- Coverage of cell c: ``|Omega ∩ c| / |c|`` (exact area overlap); coverage summed over cells is rho.
- ``N_eff``: the number of target cells (coverage > 0) whose response exceeds the local-background
  threshold ``median(ring) + k * MAD(ring)``, where the ring is the cells within ``ring`` cells
  (Chebyshev distance) of a target cell that are not target cells, and ``MAD = median(|x - median|)``
  (unscaled). ``k``, ``ring`` and the threshold are reported with the result. The response is by
  default the action-response saliency of T_sp (``saliency.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence, Union

import numpy as np

Box = tuple[float, float, float, float]
Region = Union[Box, Sequence[float], np.ndarray]


def _overlap_1d(a0: float, a1: float, n_cells: int, extent: int) -> np.ndarray:
    """Length of ``[a0, a1]`` inside each of ``n_cells`` equal cells tiling ``[-0.5, extent - 0.5]``."""
    edges = np.arange(n_cells + 1) * (extent / n_cells) - 0.5
    return np.clip(np.minimum(a1, edges[1:]) - np.maximum(a0, edges[:-1]), 0.0, None)


def _pixel_cell_overlap(n_cells: int, extent: int) -> np.ndarray:
    """``(n_cells, extent)``: length of pixel i's unit interval inside cell c."""
    edges = np.arange(n_cells + 1) * (extent / n_cells) - 0.5
    lo = np.arange(extent) - 0.5
    hi = lo + 1.0
    return np.clip(np.minimum(hi[None, :], edges[1:, None]) - np.maximum(lo[None, :], edges[:-1, None]), 0.0, None)


@dataclass
class Footprint:
    """A region on a patch grid: ``coverage (H_p, W_p)`` fractions in [0, 1] summing to ``rho``."""

    grid: tuple[int, int]
    image_hw: tuple[int, int]
    area_px: float
    rho: float
    coverage: np.ndarray
    clipped: bool = False  # the box reached outside the image and was clipped to it

    @property
    def cells(self) -> np.ndarray:
        """Boolean ``(H_p, W_p)``: cells the region touches (coverage > 0)."""
        return self.coverage > 1e-9

    def to_dict(self) -> dict[str, Any]:
        return {"grid": list(self.grid), "image_hw": list(self.image_hw), "area_px": self.area_px,
                "rho": self.rho, "covered_cells": int(self.cells.sum()), "clipped": self.clipped,
                "coverage": np.round(self.coverage, 6).tolist()}


def footprint(region: Region, image_hw: tuple[int, int], grid: tuple[int, int]) -> Footprint:
    """Nominal footprint and per-cell coverage of ``region`` (a box or an ``(H, W)`` boolean mask).

    Boxes that reach past the image are clipped to it (``clipped`` is set); a box with no area, or
    entirely outside the image, and a mask of the wrong shape or with no pixel raise ``ValueError``.
    """
    H, W = int(image_hw[0]), int(image_hw[1])
    H_p, W_p = int(grid[0]), int(grid[1])
    arr = np.asarray(region)
    clipped = False
    if arr.dtype == bool or arr.ndim == 2:
        mask = arr.astype(bool)
        if mask.shape != (H, W):
            raise ValueError(f"target mask must be (H, W) = ({H}, {W}) like the image, got {mask.shape}")
        area = float(mask.sum())
        if area == 0:
            raise ValueError("target mask selects no pixel")
        # exact: each pixel's unit square split among the cells it overlaps
        cov = _pixel_cell_overlap(H_p, H) @ mask.astype(np.float64) @ _pixel_cell_overlap(W_p, W).T
    else:
        if arr.shape != (4,):
            raise ValueError(f"target box must be (u0, v0, u1, v1) pixels, got {arr.tolist()}")
        u0, v0, u1, v1 = (float(x) for x in arr)
        if not (u1 > u0 and v1 > v0):
            raise ValueError(f"target box ({u0}, {v0}, {u1}, {v1}) is empty: need u1 > u0 and v1 > v0")
        cu0, cv0 = max(u0, -0.5), max(v0, -0.5)
        cu1, cv1 = min(u1, W - 0.5), min(v1, H - 0.5)
        if not (cu1 > cu0 and cv1 > cv0):
            raise ValueError(f"target box ({u0}, {v0}, {u1}, {v1}) lies outside the {W}x{H} image "
                             f"(which spans u, v in [-0.5, {W - 0.5}] x [-0.5, {H - 0.5}])")
        clipped = (cu0, cv0, cu1, cv1) != (u0, v0, u1, v1)
        area = (cu1 - cu0) * (cv1 - cv0)
        cov = np.outer(_overlap_1d(cv0, cv1, H_p, H), _overlap_1d(cu0, cu1, W_p, W))
    cell_area = (H / H_p) * (W / W_p)
    return Footprint(grid=(H_p, W_p), image_hw=(H, W), area_px=area, rho=area * H_p * W_p / (H * W),
                     coverage=cov / cell_area, clipped=clipped)


def ring_cells(target: np.ndarray, ring: int) -> np.ndarray:
    """Boolean ``(H_p, W_p)``: cells within Chebyshev distance ``ring`` of a ``target`` cell, not in it."""
    t = np.asarray(target, dtype=bool)
    if ring < 1:
        raise ValueError(f"ring width must be at least 1 cell, got {ring}")
    grown = t.copy()
    H_p, W_p = t.shape
    rows, cols = np.nonzero(t)
    for r, c in zip(rows, cols):
        grown[max(r - ring, 0):r + ring + 1, max(c - ring, 0):c + ring + 1] = True
    return grown & ~t


@dataclass
class SupportResult:
    """Support of a target on one grid: footprint, background statistics and N_eff.

    response (H_p, W_p) the map the cells were scored on; hot (H_p, W_p) bool cells above threshold.
    """

    footprint: Footprint
    response: np.ndarray
    hot: np.ndarray
    n_eff: int
    n_hot_ring: int
    n_hot_grid: int
    threshold: float
    background_median: float
    background_mad: float
    ring: int
    k: float
    ring_size: int
    response_kind: str = "saliency"
    label: str = ""

    def to_dict(self, include_maps: bool = True) -> dict[str, Any]:
        d = {"label": self.label, "grid": list(self.footprint.grid), "rho": self.footprint.rho,
             "area_px": self.footprint.area_px, "covered_cells": int(self.footprint.cells.sum()),
             "clipped": self.footprint.clipped, "n_eff": self.n_eff, "n_hot_ring": self.n_hot_ring,
             "n_hot_grid": self.n_hot_grid, "threshold": self.threshold,
             "background_median": self.background_median, "background_mad": self.background_mad,
             "k": self.k, "ring": self.ring, "ring_cells": self.ring_size, "response": self.response_kind}
        if include_maps:
            d["coverage"] = np.round(self.footprint.coverage, 6).tolist()
            d["response_map"] = np.round(self.response, 8).tolist()
            d["hot"] = self.hot.astype(int).tolist()
        return d


def grid_support(response: np.ndarray, region: Region, image_hw: tuple[int, int], *, k: float = 3.0,
                 ring: int = 1, response_kind: str = "saliency", label: str = "") -> SupportResult:
    """N_eff of ``region`` on the grid of ``response (H_p, W_p)`` (see module docstring)."""
    resp = np.asarray(response, dtype=np.float64)
    if resp.ndim != 2:
        raise ValueError(f"response must be a (H_p, W_p) map, got shape {resp.shape}")
    fp = footprint(region, image_hw, resp.shape)  # type: ignore[arg-type]
    target = fp.cells
    bg_mask = ring_cells(target, ring)
    if not bg_mask.any():
        raise ValueError("the target covers the whole grid: there is no ring of background cells")
    bg = resp[bg_mask]
    med = float(np.median(bg))
    mad = float(np.median(np.abs(bg - med)))
    thr = med + k * mad
    hot = resp > thr
    return SupportResult(footprint=fp, response=resp, hot=hot, n_eff=int((hot & target).sum()),
                         n_hot_ring=int((hot & bg_mask).sum()), n_hot_grid=int(hot.sum()), threshold=thr,
                         background_median=med, background_mad=mad, ring=int(ring), k=float(k),
                         ring_size=int(bg_mask.sum()), response_kind=response_kind, label=label)


def scale_region(region: Region, src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> Region:
    """The same physical region for an image resized from ``src_hw`` to ``dst_hw`` (boxes only;
    masks are resampled nearest)."""
    arr = np.asarray(region)
    if arr.dtype == bool or arr.ndim == 2:
        if tuple(src_hw) == tuple(dst_hw):
            return arr
        ys = np.clip(((np.arange(dst_hw[0]) + 0.5) * src_hw[0] / dst_hw[0] - 0.5).round().astype(int), 0, src_hw[0] - 1)
        xs = np.clip(((np.arange(dst_hw[1]) + 0.5) * src_hw[1] / dst_hw[1] - 0.5).round().astype(int), 0, src_hw[1] - 1)
        return arr[np.ix_(ys, xs)]
    sy, sx = dst_hw[0] / src_hw[0], dst_hw[1] / src_hw[1]
    u0, v0, u1, v1 = (float(x) for x in arr)
    return ((u0 + 0.5) * sx - 0.5, (v0 + 0.5) * sy - 0.5, (u1 + 0.5) * sx - 0.5, (v1 + 0.5) * sy - 0.5)


def compare_support(policies: dict[str, Any], obs: Any, region: Region, *, k: float = 3.0, ring: int = 1,
                    seed: int = 0, units: str = "normalized") -> list[SupportResult]:
    """The same frame and region on several policies (e.g. grids 10x20, 20x40, 30x60): each policy's
    saliency map of the frame, scored by :func:`grid_support` on its own grid. ``region`` is in the
    frame's pixels; every policy sees the same frame (its encoders resize to their own grid)."""
    from .engine import frame_saliency  # torch only when policies are involved

    image_hw = (int(obs.rgb.shape[0]), int(obs.rgb.shape[1]))
    out = []
    from .adapter import as_diagnosable
    from .contract import Capability, require

    for label, pol in policies.items():
        d = as_diagnosable(pol)
        require(d, Capability.SALIENCY, Capability.SUPPORT)
        sal, _ = frame_saliency(d, obs, seed=seed, units=units)
        out.append(grid_support(sal.map, region, image_hw, k=k, ring=ring, response_kind="saliency", label=label))
    return out
