"""RGB-coloured point clouds from registered depth, and .ply files (written and read with trimesh).

Points are metres in the world frame (or the camera's OpenCV frame with ``frame="camera"``);
colours are ``uint8`` RGB. Only valid depth pixels (finite, > 0) become points.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from stereopatch.core.geometry import backproject
from stereopatch.core.types import CameraModel, Observation, ShapeError


class UncalibratedError(ValueError):
    """The observation has no camera model, so its depth cannot be placed in 3-D."""


def depth_to_points(depth: np.ndarray, camera: CameraModel, rgb: np.ndarray | None = None, *,
                    stride: int = 1, max_points: int | None = None, frame: str = "world",
                    depth_range: tuple[float, float] | None = None,
                    seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Back-project ``depth (H, W)`` metres through ``camera``.

    Returns ``points (N, 3) float32`` metres and ``colors (N, 3) uint8`` (from ``rgb (H, W, 3)``,
    grey when ``rgb`` is None), one row per valid pixel of the ``stride``-subsampled grid, in
    row-major pixel order. ``depth_range=(near, far)`` keeps only depths inside it;
    ``max_points`` keeps a seeded uniform random subset (order preserved)."""
    if int(stride) < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    pts, mask = backproject(depth, camera, stride=int(stride), frame=frame)
    if depth_range is not None:
        z = np.asarray(depth)[::stride, ::stride]
        near, far = depth_range
        with np.errstate(invalid="ignore"):
            mask = mask & (z >= near) & (z <= far)
    points = pts[mask].astype(np.float32)
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.shape[:2] != np.asarray(depth).shape or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ShapeError(f"depth_to_points: rgb {rgb.shape} is not (H, W, 3) registered to depth "
                             f"{np.asarray(depth).shape}")
        colors = np.ascontiguousarray(rgb[::stride, ::stride][mask], dtype=np.uint8)
    else:
        colors = np.full((len(points), 3), 200, np.uint8)
    if max_points is not None and len(points) > int(max_points):
        keep = np.sort(np.random.default_rng(seed).choice(len(points), int(max_points), replace=False))
        points, colors = points[keep], colors[keep]
    return points, colors


def observation_points(obs: Observation, *, stride: int = 1, max_points: int | None = None,
                       frame: str = "world", depth_range: tuple[float, float] | None = None,
                       seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The RGB-coloured point cloud of an Observation: ``points (N, 3) float32`` metres and
    ``colors (N, 3) uint8``. Raises UncalibratedError when ``obs.camera`` is None."""
    if obs.camera is None:
        raise UncalibratedError("this observation has no camera calibration (camera is None), so "
                                "no point cloud can be made; everything else works without one")
    return depth_to_points(obs.depth, obs.camera, obs.rgb, stride=stride, max_points=max_points,
                           frame=frame, depth_range=depth_range, seed=seed)


def save_ply(path: str | os.PathLike, points: np.ndarray, colors: np.ndarray | None = None) -> Path:
    """Write ``points (N, 3)`` (and ``colors (N, 3) uint8``) to a binary .ply; returns the path."""
    import trimesh

    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ShapeError(f"save_ply: points must be (N, 3), got {points.shape}")
    if len(points) and not np.isfinite(points).all():
        raise ValueError("save_ply: points must be finite (drop invalid depth first)")
    rgba = None
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != points.shape:
            raise ShapeError(f"save_ply: colors must be (N, 3) like points {points.shape}, got {colors.shape}")
        if colors.dtype != np.uint8:
            raise ShapeError(f"save_ply: colors must be uint8, got {colors.dtype}")
        rgba = np.concatenate([colors, np.full((len(colors), 1), 255, np.uint8)], axis=1)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if len(points) == 0:  # trimesh cannot export an empty cloud; an empty .ply is still valid
        props = "".join(f"property double {a}\n" for a in "xyz")
        if rgba is not None:
            props += "".join(f"property uchar {a}\n" for a in ("red", "green", "blue", "alpha"))
        path.write_bytes(f"ply\nformat binary_little_endian 1.0\nelement vertex 0\n{props}end_header\n".encode())
        return path
    cloud = trimesh.PointCloud(points, colors=rgba)
    path.write_bytes(cloud.export(file_type="ply", encoding="binary"))
    return path


def load_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a .ply point cloud: ``points (N, 3) float64`` and ``colors (N, 3) uint8`` (None when
    the file has no vertex colours)."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such .ply file: {path}")
    geom = trimesh.load(path, file_type="ply", process=False)
    if isinstance(geom, trimesh.Scene):
        if not geom.geometry:  # an empty cloud loads as an empty scene
            return np.zeros((0, 3)), (np.zeros((0, 3), np.uint8) if b"red" in path.read_bytes()[:512] else None)
        geom = next(iter(geom.geometry.values()))
    vertices = getattr(geom, "vertices", None)
    if vertices is None:
        raise ValueError(f"{path}: not a point cloud or mesh .ply")
    points = np.asarray(vertices, dtype=np.float64)
    colors = None
    raw = getattr(geom, "colors", None)
    if raw is None and hasattr(geom, "visual"):
        raw = getattr(geom.visual, "vertex_colors", None)
    if raw is not None and len(raw) == len(points):
        colors = np.asarray(raw)[:, :3].astype(np.uint8)
    return points, colors
