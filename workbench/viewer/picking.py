"""Geometry of the clickable image plane (pure numpy; no viser).

The reference RGB image is shown in the 3-D scene on a plane in front of the reference camera, at
``plane_depth`` metres along its optical axis (camera frame, OpenCV: x right, y down, z forward),
placed so that the plane is exactly the image the camera sees at that depth: pixel ``(u, v)``
(pixel centres are integers) lies at ``((u - c_x) / f_x * d, (v - c_y) / f_y * d, d)``. A click in
the viewer gives a world ray; intersecting it with that plane and projecting the hit through ``K``
gives the clicked pixel. GUI images have no click events, which is why the picking happens here.
"""

from __future__ import annotations

import math

import numpy as np

from stereopatch.core.types import CameraModel


def quat_wxyz_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` of a rotation matrix ``R (3, 3)``."""
    R = np.asarray(R, dtype=np.float64)
    tr = float(np.trace(R))
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q = q / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def image_plane(camera: CameraModel, plane_depth: float) -> dict[str, object]:
    """Where the image quad sits in the camera frame: ``center (3,)`` (the image centre, edges
    ``[-0.5, W - 0.5]``), ``width``/``height`` in metres, and its four corners ``(4, 3)``
    (top-left, top-right, bottom-right, bottom-left)."""
    K, d = camera.K, float(plane_depth)
    W, H = camera.width, camera.height
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    uc, vc = (W - 1) / 2.0, (H - 1) / 2.0
    center = np.array([(uc - cx) / fx * d, (vc - cy) / fy * d, d])
    w, h = W / fx * d, H / fy * d
    corners = np.array([[center[0] + sx * w / 2, center[1] + sy * h / 2, d]
                        for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    return {"center": center, "width": float(w), "height": float(h), "corners": corners}


def pixel_from_ray(origin: np.ndarray, direction: np.ndarray, camera: CameraModel,
                   plane_depth: float) -> tuple[float, float] | None:
    """The pixel ``(u, v)`` where the world ray ``origin + s * direction`` (s > 0) meets the image
    plane at ``plane_depth``, or None when it misses (parallel, behind, or outside the image)."""
    T = camera.T_cam_from_world
    o = T[:3, :3] @ np.asarray(origin, np.float64) + T[:3, 3]
    r = T[:3, :3] @ np.asarray(direction, np.float64)
    if abs(r[2]) < 1e-12:
        return None
    s = (float(plane_depth) - o[2]) / r[2]
    if s <= 0:
        return None
    p = o + s * r
    K = camera.K
    u = K[0, 0] * p[0] / p[2] + K[0, 1] * p[1] / p[2] + K[0, 2]
    v = K[1, 1] * p[1] / p[2] + K[1, 2]
    if not (-0.5 <= u <= camera.width - 0.5 and -0.5 <= v <= camera.height - 0.5):
        return None
    return float(u), float(v)


def camera_view(camera: CameraModel, look_distance: float = 1.0) -> dict[str, object]:
    """A viewer camera that looks through ``camera``: ``position``, ``look_at``, ``up`` (world) and
    the vertical field of view ``fov`` in radians."""
    T = camera.T_world_from_cam
    R, t = T[:3, :3], T[:3, 3]
    fov = 2.0 * math.atan((camera.height / 2.0) / camera.K[1, 1])
    return {"position": t.copy(), "look_at": t + R[:, 2] * look_distance, "up": -R[:, 1], "fov": fov}
