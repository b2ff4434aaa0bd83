"""Camera geometry: intrinsics, extrinsics, back-projection, pixel <-> patch-cell mapping.

Pixel convention: integer pixel coordinates are pixel centres; the image spans
``[-0.5, W - 0.5] x [-0.5, H - 0.5]``. Camera frame: OpenCV (x right, y down, z forward).
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from stereopatch.core.types import CameraModel, ShapeError, scale_intrinsics  # noqa: F401 - re-exported


def intrinsics_from_fovy(fovy_deg: float, width: int, height: int) -> np.ndarray:
    """``K (3, 3)`` of a square-pixel pinhole with vertical field of view ``fovy_deg`` degrees
    (MuJoCo's convention): ``fy = (H/2) / tan(fovy/2)``, ``fx = fy``, principal point at the centre."""
    fy = (height / 2.0) / math.tan(math.radians(fovy_deg) / 2.0)
    return np.array([[fy, 0.0, (width - 1) / 2.0], [0.0, fy, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def opencv_pose_from_mujoco(cam_xpos: np.ndarray, cam_xmat: np.ndarray) -> np.ndarray:
    """``T_world_from_cam (4, 4)`` in OpenCV convention from MuJoCo's camera pose (MuJoCo cameras look
    along -z with y up): ``R = cam_xmat @ diag(1, -1, -1)``, ``t = cam_xpos``."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(cam_xmat, dtype=np.float64).reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = np.asarray(cam_xpos, dtype=np.float64).reshape(3)
    return T


def valid_depth(depth: np.ndarray) -> np.ndarray:
    """Boolean mask of usable depth pixels: finite and strictly positive."""
    d = np.asarray(depth)
    with np.errstate(invalid="ignore"):
        return np.isfinite(d) & (d > 0)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a ``(4, 4)`` rigid transform to ``points (..., 3)``."""
    p = np.asarray(points, dtype=np.float64)
    return p @ T[:3, :3].T + T[:3, 3]


def backproject_pixels(u: np.ndarray, v: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points ``(..., 3)`` of pixels ``(u, v)`` at z-depth ``z`` metres."""
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    x = (u - K[0, 2] - K[0, 1] * (v - K[1, 2]) / K[1, 1]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=-1)


def backproject(depth: np.ndarray, camera: CameraModel, stride: int = 1,
                frame: str = "world") -> tuple[np.ndarray, np.ndarray]:
    """Back-project a depth map ``(H, W)`` metres to 3-D points.

    Returns ``points (H', W', 3)`` float64 in the world (or ``frame="camera"``) frame and the validity
    mask ``(H', W')``; invalid pixels (0, NaN, inf) give NaN points. ``stride`` subsamples pixels.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ShapeError(f"backproject: depth must be (H, W), got {depth.shape}")
    if depth.shape != (camera.height, camera.width):
        raise ShapeError(f"backproject: depth is {depth.shape} but camera is {(camera.height, camera.width)}")
    vs, us = np.mgrid[0:depth.shape[0]:stride, 0:depth.shape[1]:stride]
    z = depth[::stride, ::stride].astype(np.float64)
    mask = valid_depth(z)
    z = np.where(mask, z, np.nan)
    pts = backproject_pixels(us, vs, z, camera.K)
    if frame == "world":
        pts = transform_points(camera.T_world_from_cam, pts)
    elif frame != "camera":
        raise ValueError(f"backproject: frame must be 'world' or 'camera', got {frame!r}")
    return pts, mask


def project(points_world: np.ndarray, camera: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """Project world points ``(..., 3)`` to pixels: returns ``uv (..., 2)`` and camera z-depth ``(...)``."""
    pc = transform_points(camera.T_cam_from_world, points_world)
    z = pc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = pc[..., 0] / z
        y = pc[..., 1] / z
    K = camera.K
    u = K[0, 0] * x + K[0, 1] * y + K[0, 2]
    v = K[1, 1] * y + K[1, 2]
    return np.stack([u, v], axis=-1), z


# ----------------------------------------------------------------------------------------------
# patch grid


def pixel_to_cell(u: np.ndarray | float, v: np.ndarray | float, image_hw: tuple[int, int],
                  grid: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Patch cell ``(row, col)`` containing pixel ``(u, v)`` for an ``image_hw`` image on a
    ``grid = (H_p, W_p)`` lattice. Pixels outside the image are clipped to the border cells."""
    H, W = image_hw
    H_p, W_p = grid
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    col = np.floor((u + 0.5) * W_p / W).astype(np.int64)
    row = np.floor((v + 0.5) * H_p / H).astype(np.int64)
    return np.clip(row, 0, H_p - 1), np.clip(col, 0, W_p - 1)


def cell_index(row: int, col: int, grid: tuple[int, int]) -> int:
    """Flat token index of cell ``(row, col)`` (row-major, as the encoders emit tokens)."""
    H_p, W_p = grid
    if not (0 <= row < H_p and 0 <= col < W_p):
        raise IndexError(f"cell ({row}, {col}) is outside the {H_p}x{W_p} grid")
    return int(row) * W_p + int(col)


def cell_box(row: int, col: int, image_hw: tuple[int, int], grid: tuple[int, int]) -> tuple[float, float, float, float]:
    """Pixel-edge box ``(u0, v0, u1, v1)`` of cell ``(row, col)`` (edges, not centres)."""
    H, W = image_hw
    H_p, W_p = grid
    cw, ch = W / W_p, H / H_p
    return (col * cw - 0.5, row * ch - 0.5, (col + 1) * cw - 0.5, (row + 1) * ch - 0.5)


def cell_centers(image_hw: tuple[int, int], grid: tuple[int, int]) -> np.ndarray:
    """Pixel centres ``(H_p, W_p, 2)`` (u, v) of every patch cell."""
    H, W = image_hw
    H_p, W_p = grid
    rows, cols = np.mgrid[0:H_p, 0:W_p]
    u = (cols + 0.5) * W / W_p - 0.5
    v = (rows + 0.5) * H / H_p - 0.5
    return np.stack([u, v], axis=-1)


def grid_coords(grid: tuple[int, int]) -> np.ndarray:
    """Integer ``(row, col)`` of every token, ``(N_p, 2)``, row-major."""
    H_p, W_p = grid
    rows, cols = np.mgrid[0:H_p, 0:W_p]
    return np.stack([rows.ravel(), cols.ravel()], axis=-1)


def cell_depths(depth: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """Median valid depth of each patch cell ``(H_p, W_p)``; NaN where a cell has no valid pixel."""
    H, W = depth.shape
    H_p, W_p = grid
    mask = valid_depth(depth)
    if H % H_p == 0 and W % W_p == 0 and np.issubdtype(np.asarray(depth).dtype, np.floating):
        # cells of whole pixels: every cell's median at once (the same medians as the loop below)
        d = np.asarray(depth)
        blocks = np.where(mask, d, np.nan).reshape(H_p, H // H_p, W_p, W // W_p).transpose(0, 2, 1, 3)
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-invalid cells: NaN
            return np.nanmedian(blocks.reshape(H_p, W_p, -1), axis=-1).astype(np.float64)
    out = np.full((H_p, W_p), np.nan)
    r_edges = np.round(np.linspace(0, H, H_p + 1)).astype(int)
    c_edges = np.round(np.linspace(0, W, W_p + 1)).astype(int)
    for r in range(H_p):
        for c in range(W_p):
            blk = depth[r_edges[r]:r_edges[r + 1], c_edges[c]:c_edges[c + 1]]
            m = mask[r_edges[r]:r_edges[r + 1], c_edges[c]:c_edges[c + 1]]
            if m.any():
                out[r, c] = float(np.median(blk[m]))
    return out


def cell_world_points(depth: np.ndarray, camera: CameraModel, grid: tuple[int, int]) -> np.ndarray:
    """World-frame back-projected centre of each patch cell ``(H_p, W_p, 3)`` at its median depth
    (NaN where the cell has no valid depth)."""
    z = cell_depths(depth, grid)
    uv = cell_centers((camera.height, camera.width), grid)
    pc = backproject_pixels(uv[..., 0], uv[..., 1], z, camera.K)
    return transform_points(camera.T_world_from_cam, pc)
