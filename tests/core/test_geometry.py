import numpy as np
import pytest

from stereopatch.core import geometry as G
from stereopatch.core.types import CameraModel, Observation, ShapeError


def _camera(W=320, H=160, fovy=45.0):
    K = G.intrinsics_from_fovy(fovy, W, H)
    # camera 1 m above the origin looking straight down (OpenCV: z forward = world -z)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.1, -0.05, 1.0]
    return CameraModel(K=K, T_world_from_cam=T, width=W, height=H)


def test_intrinsics_from_fovy_matches_definition():
    K = G.intrinsics_from_fovy(60.0, 640, 320)
    assert K[1, 1] == pytest.approx(160.0 / np.tan(np.radians(30.0)))
    assert K[0, 0] == K[1, 1]
    assert (K[0, 2], K[1, 2]) == (319.5, 159.5)


def test_project_backproject_round_trip(rng):
    cam = _camera()
    pts = np.column_stack([rng.uniform(-0.2, 0.3, 50), rng.uniform(-0.2, 0.1, 50), rng.uniform(0.0, 0.3, 50)])
    uv, z = G.project(pts, cam)
    back = G.transform_points(cam.T_world_from_cam, G.backproject_pixels(uv[:, 0], uv[:, 1], z, cam.K))
    np.testing.assert_allclose(back, pts, atol=1e-9)


def test_backproject_plane_and_invalid_pixels():
    cam = _camera()
    depth = np.full((160, 320), 1.0, np.float32)  # the world plane z = 0 is 1 m below the camera
    depth[0, 0], depth[1, 1], depth[2, 2] = 0.0, np.nan, np.inf
    pts, mask = G.backproject(depth, cam)
    assert pts.shape == (160, 320, 3)
    assert not mask[0, 0] and not mask[1, 1] and not mask[2, 2]
    assert np.isnan(pts[~mask]).all()
    np.testing.assert_allclose(pts[mask][:, 2], 0.0, atol=1e-9)
    # centre pixel lies straight below the camera
    u, v = cam.K[0, 2], cam.K[1, 2]
    p = G.transform_points(cam.T_world_from_cam, G.backproject_pixels(u, v, 1.0, cam.K))
    np.testing.assert_allclose(p, [0.1, -0.05, 0.0], atol=1e-12)


def test_scale_intrinsics_keeps_projection_consistent(rng):
    cam = _camera(640, 320)
    small = cam.resized(320, 160)
    pts = np.column_stack([rng.uniform(-0.2, 0.3, 20), rng.uniform(-0.2, 0.1, 20), np.zeros(20)])
    uv_big, _ = G.project(pts, cam)
    uv_small, _ = G.project(pts, small)
    # pixel-centre convention: u_small = (u_big + 0.5) / 2 - 0.5
    np.testing.assert_allclose(uv_small, (uv_big + 0.5) / 2 - 0.5, atol=1e-9)


@pytest.mark.parametrize("grid", [(10, 20), (20, 40), (30, 60)])
def test_pixel_cell_mapping(grid):
    H, W = 160, 320
    H_p, W_p = grid
    centers = G.cell_centers((H, W), grid)
    rows, cols = G.pixel_to_cell(centers[..., 0], centers[..., 1], (H, W), grid)
    np.testing.assert_array_equal(rows, np.arange(H_p)[:, None].repeat(W_p, 1))
    np.testing.assert_array_equal(cols, np.arange(W_p)[None].repeat(H_p, 0))
    # cell boxes tile the image edge to edge
    u0, v0, _, _ = G.cell_box(0, 0, (H, W), grid)
    _, _, u1, v1 = G.cell_box(H_p - 1, W_p - 1, (H, W), grid)
    assert (u0, v0, u1, v1) == (-0.5, -0.5, W - 0.5, H - 0.5)
    # a pixel just inside a cell's lower-right edge is still in that cell
    bu0, bv0, bu1, bv1 = G.cell_box(3, 5, (H, W), grid)
    r, c = G.pixel_to_cell(bu1 - 0.51, bv1 - 0.51, (H, W), grid)
    assert (int(r), int(c)) == (3, 5)
    assert G.cell_index(3, 5, grid) == 3 * W_p + 5
    with pytest.raises(IndexError, match="outside"):
        G.cell_index(H_p, 0, grid)


def test_cell_world_points_on_plane():
    cam = _camera()
    depth = np.full((160, 320), 1.0, np.float32)
    pts = G.cell_world_points(depth, cam, (10, 20))
    assert pts.shape == (10, 20, 3)
    np.testing.assert_allclose(pts[..., 2], 0.0, atol=1e-9)


def test_mujoco_pose_conversion():
    # a MuJoCo camera with identity orientation looks along world -z with image-up = world +y
    T = G.opencv_pose_from_mujoco(np.array([0, 0, 2.0]), np.eye(3))
    np.testing.assert_allclose(T[:3, 2], [0, 0, -1])  # OpenCV z (forward) = world -z
    np.testing.assert_allclose(T[:3, 1], [0, -1, 0])  # OpenCV y (down) = world -y


def test_observation_validation_names_the_field():
    cam = _camera()
    ok = Observation(rgb=np.zeros((160, 320, 3), np.uint8), depth=np.zeros((160, 320), np.float32),
                     wrist=np.zeros((64, 64, 3), np.uint8), state=np.zeros(4, np.float32), camera=cam)
    ok.validate()
    with pytest.raises(ShapeError, match="depth"):
        ok.replace(depth=np.zeros((80, 320), np.float32)).validate()
    with pytest.raises(ShapeError, match="uint8"):
        ok.replace(rgb=np.zeros((160, 320, 3), np.float32)).validate()
    with pytest.raises(ShapeError, match="camera"):
        ok.replace(camera=cam.resized(160, 80)).validate()
    with pytest.raises(ShapeError, match=r"\(3, 3\)"):
        CameraModel(K=np.eye(4), T_world_from_cam=np.eye(4), width=1, height=1)
    assert CameraModel.from_dict(cam.to_dict()).K.tolist() == cam.K.tolist()


def test_cell_depths_is_each_cells_median_of_its_valid_pixels():
    """Whole-pixel cells (computed all at once) and uneven ones (cell by cell): the median of the
    cell's finite, positive depths, NaN where it has none."""
    import numpy as np

    from stereopatch.core.geometry import cell_depths

    rng = np.random.default_rng(0)
    for hw, grid in (((40, 80), (5, 10)), ((37, 61), (5, 10))):
        for dt in (np.float32, np.float64):
            d = rng.random(hw).astype(dt)
            d[rng.random(hw) < 0.3] = np.nan
            d[:8, :8] = 0.0  # the first cell: nothing valid
            d[9, :] = -1.0
            d[10, :] = np.inf
            got = cell_depths(d, grid)
            r_e = np.round(np.linspace(0, hw[0], grid[0] + 1)).astype(int)
            c_e = np.round(np.linspace(0, hw[1], grid[1] + 1)).astype(int)
            for r in range(grid[0]):
                for c in range(grid[1]):
                    blk = d[r_e[r]:r_e[r + 1], c_e[c]:c_e[c + 1]]
                    ok = blk[np.isfinite(blk) & (blk > 0)]
                    want = float(np.median(ok)) if ok.size else np.nan
                    np.testing.assert_equal(got[r, c], want)
            assert got.dtype == np.float64 and np.isnan(got[0, 0])
