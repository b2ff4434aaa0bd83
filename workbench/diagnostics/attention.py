"""Cross-attention maps and head statistics for any RGB patch of one frame (docs/diagnostics.md).

An :class:`AttentionBundle` is built once per frame from the captured :class:`~stereopatch.core.types.Trace`
(one forward pass); every patch's maps, head statistics, bias maps and attended 3-D points are then
slices of arrays it already holds, so clicking around a frame never re-runs the model.

Definitions, for fusion block ``l``, head ``h`` and query (RGB) patch ``p`` with attention row
``a = alpha[l][h, p, :]`` over the ``N_p`` depth cells (``sum_j a_j = 1``):

- map: ``a`` reshaped to ``(H_p, W_p)`` (row-major, as the encoders emit tokens);
- normalised entropy: ``-sum_j a_j log a_j / log N_p`` (uniform -> 1, one-hot -> 0);
- mean attention distance: ``sum_j a_j * ||c_p - c_j||_2`` in cell units, ``c = (row, col)``;
- self mass: ``a_p`` (the depth cell under the query patch);
- neighbourhood mass: ``sum`` of ``a_j`` over the 3x3 cells around ``p`` (clipped at the border);
- attended points: the depth cells' back-projected centres at their median valid depth
  (``geometry.cell_world_points``), weighted by ``a``; cells without valid depth are dropped.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from stereopatch.core.geometry import backproject_pixels, cell_centers, cell_world_points, transform_points, valid_depth
from stereopatch.core.types import CameraModel, Trace


def _np(x: Any) -> np.ndarray:
    """A torch tensor or array-like as a float32 numpy array (no grad, on the CPU)."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().float().numpy()
    return np.asarray(x, dtype=np.float32)


def world_cell_points(depth: np.ndarray, camera: CameraModel, grid: tuple[int, int]) -> np.ndarray:
    """World-frame centre of every cell at its median valid depth ``(H_p, W_p, 3)`` (NaN: no valid
    depth): ``geometry.cell_world_points``, vectorised when the cells tile the image in whole pixels."""
    d = np.asarray(depth, dtype=np.float32)
    H, W = d.shape
    H_p, W_p = grid
    if H % H_p or W % W_p:
        return cell_world_points(d, camera, grid)
    blocks = np.where(valid_depth(d), d, np.nan).reshape(H_p, H // H_p, W_p, W // W_p)
    blocks = blocks.transpose(0, 2, 1, 3).reshape(H_p, W_p, -1)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN cells stay NaN
        z = np.nanmedian(blocks.astype(np.float64), axis=-1)
    uv = cell_centers((camera.height, camera.width), grid)
    return transform_points(camera.T_world_from_cam, backproject_pixels(uv[..., 0], uv[..., 1], z, camera.K))


def check_patch(row: int, col: int, grid: tuple[int, int]) -> int:
    """Flat index of patch ``(row, col)``; ``IndexError`` naming the grid when it is outside."""
    H_p, W_p = grid
    if not (0 <= int(row) < H_p and 0 <= int(col) < W_p):
        raise IndexError(f"patch ({row}, {col}) is outside the {H_p}x{W_p} patch grid "
                         f"(rows 0..{H_p - 1}, cols 0..{W_p - 1})")
    return int(row) * W_p + int(col)


def cell_distance_matrix(grid: tuple[int, int]) -> np.ndarray:
    """Euclidean distance between every pair of cells in cell units, ``(N_p, N_p)`` float32."""
    H_p, W_p = grid
    rows, cols = np.divmod(np.arange(H_p * W_p), W_p)
    dy = rows[:, None] - rows[None, :]
    dx = cols[:, None] - cols[None, :]
    return np.sqrt(dy * dy + dx * dx).astype(np.float32)


def neighbourhood_matrix(grid: tuple[int, int], radius: int = 1) -> np.ndarray:
    """Boolean ``(N_p, N_p)``: cell j lies in the ``(2 radius + 1)^2`` neighbourhood of cell p."""
    H_p, W_p = grid
    rows, cols = np.divmod(np.arange(H_p * W_p), W_p)
    return ((np.abs(rows[:, None] - rows[None, :]) <= radius)
            & (np.abs(cols[:, None] - cols[None, :]) <= radius))


def head_statistics_arrays(alpha: np.ndarray, grid: tuple[int, int]) -> dict[str, np.ndarray]:
    """Statistics of attention rows for every query patch.

    ``alpha (..., N_p, N_p)``: rows = query patches p, columns = key cells j, rows summing to 1.
    Returns arrays of shape ``(..., N_p)``: ``entropy`` (normalised, in [0, 1]), ``mean_distance``
    (cells), ``self_mass``, ``neighbourhood_mass`` (3x3), ``peak`` (flat index of the argmax cell),
    ``peak_weight``.
    """
    a = np.asarray(alpha, dtype=np.float32)
    N = grid[0] * grid[1]
    if a.ndim < 2 or a.shape[-1] != N or a.shape[-2] != N:
        raise ValueError(f"attention must be (..., {N}, {N}) for a {grid[0]}x{grid[1]} grid, got {a.shape}")
    lead = a.shape[:-2]
    flat = a.reshape(-1, N, N)
    dist_m = cell_distance_matrix(grid)
    neigh_m = neighbourhood_matrix(grid).astype(np.float32)
    keys = ("entropy", "mean_distance", "self_mass", "neighbourhood_mass", "peak_weight", "peak")
    out = {k: np.empty((len(flat), N), np.int64 if k == "peak" else np.float64) for k in keys}
    queries = np.arange(N)
    # one (N_p, N_p) slab at a time: a 30x60 grid has 1800^2 weights per head
    for i, s in enumerate(flat):
        for k, v in _row_statistics(s, queries, dist_m, neigh_m).items():
            out[k][i] = v
    return {k: v.reshape(*lead, N) for k, v in out.items()}


def head_statistics_rows(rows: np.ndarray, query: int, grid: tuple[int, int]) -> dict[str, np.ndarray]:
    """The statistics of :func:`head_statistics_arrays` for one query patch (flat index ``query``) only:
    ``rows (..., N_p)`` its attention rows (e.g. every block and head) -> arrays of shape ``(...)``."""
    a = np.asarray(rows, dtype=np.float32)
    N = grid[0] * grid[1]
    if a.shape[-1] != N or not 0 <= int(query) < N:
        raise ValueError(f"attention rows must be (..., {N}) with a query in 0..{N - 1}, got {a.shape}, {query}")
    H_p, W_p = grid
    rows, cols = np.divmod(np.arange(N), W_p)
    dy, dx = rows - int(query) // W_p, cols - int(query) % W_p
    dist_row = np.sqrt(dy * dy + dx * dx).astype(np.float32)[None]  # row `query` of cell_distance_matrix
    neigh_row = ((np.abs(dy) <= 1) & (np.abs(dx) <= 1)).astype(np.float32)[None]  # of neighbourhood_matrix
    flat = a.reshape(-1, N)
    out = _row_statistics(flat, np.full(len(flat), int(query)), dist_row, neigh_row)
    return {k: v.reshape(a.shape[:-1]) for k, v in out.items()}


def _row_statistics(s: np.ndarray, queries: np.ndarray, dist: np.ndarray, neigh: np.ndarray) -> dict[str, np.ndarray]:
    """Statistics of attention rows ``s (M, N_p)`` whose query cells are ``queries (M,)``; ``dist`` and
    ``neigh`` hold (or broadcast to) the rows of the distance and 3x3-neighbourhood matrices of
    those queries. The one definition both functions above use."""
    N = s.shape[-1]
    safe = np.where(s > 0, s, 1.0)
    entropy = -(s * np.log(safe)).sum(-1, dtype=np.float64) / (math.log(N) if N > 1 else 1.0)
    return {"entropy": np.clip(entropy, 0.0, 1.0),
            "mean_distance": (s * dist).sum(-1, dtype=np.float64),
            "self_mass": s[np.arange(len(s)), queries].astype(np.float64),
            "neighbourhood_mass": (s * neigh).sum(-1, dtype=np.float64),
            "peak": s.argmax(-1).astype(np.int64),
            "peak_weight": s.max(-1).astype(np.float64)}


@dataclass
class HeadStats:
    """Statistics of one head's attention row for one query patch (see module docstring)."""

    block: int
    head: int
    entropy: float  # normalised: 1 = uniform over N_p cells, 0 = one-hot
    mean_distance: float  # cells
    self_mass: float
    neighbourhood_mass: float  # 3x3 cells around the query patch
    peak_cell: tuple[int, int]  # (row, col) of the most attended depth cell
    peak_weight: float

    def to_dict(self) -> dict[str, Any]:
        return {"block": self.block, "head": self.head, "entropy": self.entropy,
                "mean_distance": self.mean_distance, "self_mass": self.self_mass,
                "neighbourhood_mass": self.neighbourhood_mass, "peak_cell": list(self.peak_cell),
                "peak_weight": self.peak_weight}


@dataclass
class AttendedPoints:
    """Depth cells as world points with attention weights, for the 3-D view.

    points (M, 3) float32 metres, world frame; weights (M,) float32 alpha; cells (M, 2) int (row, col).
    M <= N_p: cells without valid depth are dropped.
    """

    points: np.ndarray
    weights: np.ndarray
    cells: np.ndarray

    def to_dict(self) -> dict[str, Any]:
        return {"points": self.points.tolist(), "weights": self.weights.tolist(), "cells": self.cells.tolist()}


@dataclass
class PatchAttention:
    """Everything the attention panel shows for one query patch.

    maps (L, heads, H_p, W_p) float32 attention over depth cells; stats one HeadStats per (block, head);
    bias (L, H_p, W_p) float32 relative-bias logits B[p, :] seen from this patch.
    """

    row: int
    col: int
    grid: tuple[int, int]
    maps: np.ndarray
    stats: list[HeadStats]
    bias: np.ndarray

    def to_dict(self, include_maps: bool = True) -> dict[str, Any]:
        d: dict[str, Any] = {"patch": [self.row, self.col], "grid": list(self.grid),
                             "heads": [s.to_dict() for s in self.stats]}
        if include_maps:
            d["maps"] = np.round(self.maps, 6).tolist()
            d["bias"] = np.round(self.bias, 6).tolist()
        return d


@dataclass
class AttentionBundle:
    """All cross-attention of one frame, built once from its Trace (no further forward passes).

    alpha      (L, heads, N_p, N_p) float32, rows = RGB query patches, columns = depth cells
    b_row      (L, 2 H_p - 1) float32, index dy + H_p - 1 with dy = y_j - y_p
    b_col      (L, 2 W_p - 1) float32, index dx + W_p - 1
    grid       (H_p, W_p)
    depth, camera  the frame's depth (H, W) metres and reference camera (None: no 3-D points); the
                depth cells' world points are computed on the first :meth:`points` call and kept
    """

    alpha: np.ndarray
    b_row: np.ndarray
    b_col: np.ndarray
    grid: tuple[int, int]
    depth: np.ndarray | None = field(default=None, repr=False)
    camera: CameraModel | None = None
    _stats: dict[str, np.ndarray] | None = field(default=None, repr=False)
    _points: np.ndarray | None = field(default=None, repr=False)

    @classmethod
    def from_trace(cls, trace: Trace, index: int = 0, depth: np.ndarray | None = None,
                   camera: CameraModel | None = None) -> "AttentionBundle":
        """Bundle batch item ``index`` of ``trace``; ``depth (H, W)`` metres and ``camera`` (the
        frame's reference camera) enable :meth:`points`."""
        grid = (int(trace.grid[0]), int(trace.grid[1]))
        if not trace.alpha:
            raise ValueError("this trace holds no cross-attention: the policy's perception is not StereoPatch "
                             "fusion (a control variant), so there are no attention maps to show")
        alpha = np.stack([_np(a)[index] for a in trace.alpha])  # (L, heads, N_p, N_p)
        b_row = np.stack([_np(b) for b in trace.b_row]) if trace.b_row else np.zeros((len(alpha), 2 * grid[0] - 1),
                                                                                       np.float32)
        b_col = np.stack([_np(b) for b in trace.b_col]) if trace.b_col else np.zeros((len(alpha), 2 * grid[1] - 1),
                                                                                       np.float32)
        ok = depth is not None and camera is not None
        return cls(alpha=alpha, b_row=b_row, b_col=b_col, grid=grid, depth=depth if ok else None,
                   camera=camera if ok else None)

    @property
    def has_points(self) -> bool:
        return self.depth is not None and self.camera is not None

    @property
    def cell_points(self) -> np.ndarray | None:
        """``(H_p, W_p, 3)`` world points of the depth cells (NaN without valid depth), or None."""
        if self._points is None and self.has_points:
            self._points = world_cell_points(self.depth, self.camera, self.grid)
        return self._points

    @property
    def blocks(self) -> int:
        return int(self.alpha.shape[0])

    @property
    def heads(self) -> int:
        return int(self.alpha.shape[1])

    def rows(self, p: int) -> np.ndarray:
        """``(L, heads, N_p)``: the attention rows of RGB patch ``p`` (flat index), every block and head."""
        return self.alpha[:, :, int(p), :]

    def maps(self, row: int, col: int) -> np.ndarray:
        """``(L, heads, H_p, W_p)`` attention of RGB patch ``(row, col)`` over the depth cells."""
        p = check_patch(row, col, self.grid)
        return self.rows(p).reshape(self.blocks, self.heads, *self.grid)

    def statistics(self) -> dict[str, np.ndarray]:
        """Head statistics of every patch, ``(L, heads, N_p)`` arrays (computed once, then cached)."""
        if self._stats is None:
            self._stats = head_statistics_arrays(self.alpha, self.grid)
        return self._stats

    def head_stats(self, row: int, col: int) -> list[HeadStats]:
        """One :class:`HeadStats` per (block, head) for patch ``(row, col)``."""
        p = check_patch(row, col, self.grid)
        if self._stats is not None:
            st = {k: v[:, :, p] for k, v in self._stats.items()}
        else:  # this patch's rows only (every patch's are computed once by :meth:`statistics`)
            st = head_statistics_rows(self.rows(p), p, self.grid)
        W_p = self.grid[1]
        out = []
        for l in range(self.blocks):
            for h in range(self.heads):
                pk = int(st["peak"][l, h])
                out.append(HeadStats(block=l, head=h, entropy=float(st["entropy"][l, h]),
                                     mean_distance=float(st["mean_distance"][l, h]),
                                     self_mass=float(st["self_mass"][l, h]),
                                     neighbourhood_mass=float(st["neighbourhood_mass"][l, h]),
                                     peak_cell=(pk // W_p, pk % W_p), peak_weight=float(st["peak_weight"][l, h])))
        return out

    def bias_map(self, row: int, col: int) -> np.ndarray:
        """``(L, H_p, W_p)`` relative-bias logits ``B[p, j] = b_row[y_j - y_p] + b_col[x_j - x_p]``."""
        check_patch(row, col, self.grid)
        H_p, W_p = self.grid
        ry = np.arange(H_p) - row + H_p - 1  # (H_p,)
        rx = np.arange(W_p) - col + W_p - 1
        return self.b_row[:, ry][:, :, None] + self.b_col[:, rx][:, None, :]

    def patch(self, row: int, col: int) -> PatchAttention:
        """Maps, statistics and bias for one query patch."""
        return PatchAttention(row=int(row), col=int(col), grid=self.grid, maps=self.maps(row, col),
                              stats=self.head_stats(row, col), bias=self.bias_map(row, col))

    def points(self, row: int, col: int, block: int, head: int | None = None,
               min_weight: float = 0.0) -> AttendedPoints:
        """Attended depth cells of patch ``(row, col)`` as world points with weights alpha.

        ``head=None`` averages the heads of ``block``. Cells with NaN (no valid depth) are dropped, and
        so are cells whose weight is below ``min_weight``.
        """
        if self.cell_points is None:
            raise ValueError("no 3-D points: the bundle was built without depth and a calibrated camera")
        if not 0 <= block < self.blocks:
            raise IndexError(f"block {block} does not exist (the policy has {self.blocks} fusion blocks)")
        if head is not None and not 0 <= head < self.heads:
            raise IndexError(f"head {head} does not exist (blocks have {self.heads} heads)")
        p = check_patch(row, col, self.grid)
        a = self.rows(p)[block]  # (heads, N_p)
        w = a.mean(0) if head is None else a[head]  # (N_p,)
        pts = self.cell_points.reshape(-1, 3)
        keep = np.isfinite(pts).all(-1) & (w >= min_weight)
        idx = np.nonzero(keep)[0]
        cells = np.stack(np.divmod(idx, self.grid[1]), axis=-1).astype(np.int64)
        return AttendedPoints(points=pts[idx].astype(np.float32), weights=w[idx].astype(np.float32), cells=cells)

    def to_dict(self) -> dict[str, Any]:
        """A JSON summary of the frame's attention: shapes and bias tables (maps are per patch)."""
        return {"grid": list(self.grid), "blocks": self.blocks, "heads": self.heads,
                "b_row": np.round(self.b_row, 6).tolist(), "b_col": np.round(self.b_col, 6).tolist(),
                "has_points": self.has_points}
