import numpy as np
import pytest

from stereopatch.core import geometry as G
from stereopatch.data.store import EpisodeMeta, EpisodeWriter, open_episode
from stereopatch.data.pointcloud import UncalibratedError, depth_to_points, load_ply, observation_points, save_ply
from stereopatch.core.types import CameraModel, Observation

H, W = 24, 32


def _camera():
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking straight down from 1 m
    T[:3, 3] = [0.1, 0.0, 1.0]
    return CameraModel(K=G.intrinsics_from_fovy(50.0, W, H), T_world_from_cam=T, width=W, height=H)


def _obs(rng, camera):
    depth = np.full((H, W), 0.8, np.float32)  # a table 0.2 m above the world origin
    depth[2, 3] = np.nan
    depth[5, 7] = 0.0
    depth[6, 8] = np.inf
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    return Observation(rgb=rgb, depth=depth, wrist=np.zeros((8, 8, 3), np.uint8),
                       state=np.zeros(2, np.float32), camera=camera)


def test_points_skip_invalid_depth_and_carry_pixel_colours(rng):
    obs = _obs(rng, _camera())
    pts, cols = observation_points(obs)
    assert pts.shape == (H * W - 3, 3) and pts.dtype == np.float32 and cols.dtype == np.uint8
    np.testing.assert_allclose(pts[:, 2], 0.2, atol=1e-6)  # every point on the table plane
    valid = G.valid_depth(obs.depth)
    np.testing.assert_array_equal(cols, obs.rgb[valid])
    # the first pixel's point is the geometry module's back-projection
    ref, _ = G.backproject(obs.depth, obs.camera)
    np.testing.assert_allclose(pts[0], ref[0, 0], atol=1e-6)
    cam_pts, _ = observation_points(obs, frame="camera")
    np.testing.assert_allclose(cam_pts[:, 2], 0.8, atol=1e-6)


def test_stride_max_points_and_range(rng):
    obs = _obs(rng, _camera())
    pts, cols = observation_points(obs, stride=2)
    assert len(pts) == (H // 2) * (W // 2) - 1  # (2, 3) etc.: only (6, 8) falls on the grid
    a, ca = observation_points(obs, max_points=50, seed=1)
    b, cb = observation_points(obs, max_points=50, seed=1)
    assert len(a) == 50
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ca, cb)
    none, _ = observation_points(obs, depth_range=(0.1, 0.5))
    assert len(none) == 0


def test_uncalibrated_observation_has_no_point_cloud(rng):
    obs = _obs(rng, None)
    with pytest.raises(UncalibratedError, match="no camera calibration"):
        observation_points(obs)


def test_ply_round_trip(tmp_path, rng):
    pts, cols = observation_points(_obs(rng, _camera()))
    path = save_ply(tmp_path / "sub" / "cloud.ply", pts, cols)
    back, back_cols = load_ply(path)
    np.testing.assert_array_equal(back, pts.astype(np.float64))
    np.testing.assert_array_equal(back_cols, cols)
    save_ply(tmp_path / "plain.ply", pts)
    back, back_cols = load_ply(tmp_path / "plain.ply")
    np.testing.assert_array_equal(back, pts.astype(np.float64))
    save_ply(tmp_path / "empty.ply", np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    assert load_ply(tmp_path / "empty.ply")[0].shape == (0, 3)
    with pytest.raises(ValueError, match="finite"):
        save_ply(tmp_path / "bad.ply", np.full((2, 3), np.nan))
    with pytest.raises(ValueError, match="uint8"):
        save_ply(tmp_path / "bad.ply", pts, cols.astype(np.float32))
    with pytest.raises(FileNotFoundError):
        load_ply(tmp_path / "missing.ply")


def test_point_cloud_from_a_stored_episode(tmp_path, rng):
    obs = _obs(rng, _camera())
    with EpisodeWriter(tmp_path / "ep", EpisodeMeta(fps=10, cameras={"rgb": obs.camera})) as w:
        w.append({"rgb": obs.rgb, "depth": obs.depth, "wrist": obs.wrist, "state": obs.state})
    stored = open_episode(tmp_path / "ep").observation(0)
    a, ca = observation_points(stored)
    b, cb = depth_to_points(obs.depth, obs.camera, obs.rgb)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ca, cb)
