"""Image-plane picking and the drawing helpers (no viser, no server)."""

from __future__ import annotations

import numpy as np
import pytest
from app_toys import camera

from workbench import imaging
from workbench.viewer.picking import camera_view, image_plane, pixel_from_ray, quat_wxyz_from_matrix


def _rot(q):
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def test_quaternion_round_trip(rng):
    for _ in range(20):
        A = np.linalg.qr(rng.standard_normal((3, 3)))[0]
        A *= np.sign(np.linalg.det(A))
        assert np.allclose(_rot(quat_wxyz_from_matrix(A)), A, atol=1e-9)


@pytest.mark.parametrize("uv", [(0.0, 0.0), (63.5, 31.5), (127.0, 63.0), (10.2, 50.7)])
def test_ray_through_pixel_hits_that_pixel(uv):
    cam = camera()
    d = 0.12
    # a ray from a viewer elsewhere through the plane point of pixel uv
    K = cam.K
    p_cam = np.array([(uv[0] - K[0, 2]) / K[0, 0] * d, (uv[1] - K[1, 2]) / K[1, 1] * d, d])
    p_world = cam.T_world_from_cam[:3, :3] @ p_cam + cam.T_world_from_cam[:3, 3]
    origin = np.array([0.4, -0.5, 1.3])
    got = pixel_from_ray(origin, p_world - origin, cam, d)
    assert got == pytest.approx(uv, abs=1e-6)
    assert pixel_from_ray(origin, origin - p_world, cam, d) is None  # pointing away


def test_image_plane_matches_intrinsics():
    cam = camera()
    pl = image_plane(cam, 0.1)
    # the top-left corner is the edge of pixel (0, 0): u = -0.5
    tl = pl["corners"][0]
    u = cam.K[0, 0] * tl[0] / tl[2] + cam.K[0, 2]
    v = cam.K[1, 1] * tl[1] / tl[2] + cam.K[1, 2]
    assert (u, v) == pytest.approx((-0.5, -0.5))
    view = camera_view(cam)
    assert np.allclose(view["position"], cam.T_world_from_cam[:3, 3])
    assert np.allclose(view["up"], -cam.T_world_from_cam[:3, 1])


def test_render_helpers():
    img = imaging.colormap(np.array([[0.0, np.nan], [0.5, 1.0]]), 0, 1)
    assert img.shape == (2, 2, 3) and img.dtype == np.uint8 and (img[0, 1] == 0).all()
    d, rng_ = imaging.depth_with_colorbar(np.full((20, 30), 1.0, np.float32))
    assert d.shape[0] == 20 and d.shape[1] > 30
    g = imaging.patch_grid(np.zeros((16, 32, 3), np.uint8), (2, 4), scale=2, highlight=(1, 2), box=(0, 0, 5, 5))
    assert g.shape == (32, 64, 3) and g.any()
    m = imaging.mosaic(np.random.default_rng(0).random((4, 3, 5)), ["a", "b", "c", "d"], cols=2)
    assert m.ndim == 3
    lp = imaging.line_plot([("x", np.arange(5), np.arange(5.0))], size=(100, 200), vline=2)
    assert lp.shape == (100, 200, 3)
    bc = imaging.budget_chart([{"label": "act", "serial_p50_ms": 3, "serial_p95_ms": 4, "budget_ms": 33.3,
                                "stages": [{"name": "rgb", "p50_ms": 1.0}, {"name": "head", "p50_ms": 2.0}]}])
    assert bc.shape[1] == 420


def test_upscale_equals_repeating_every_pixel(rng):
    """Nearest-neighbour upscaling: every pixel an f x f block, for every dtype and shape the viewer
    draws (OpenCV's resize where it applies, np.repeat otherwise), NaN and infinities kept."""
    for dt in (np.uint8, np.int8, np.uint16, np.int16, np.int32, np.float32, np.float64, bool, np.int64):
        for shape in ((1, 1), (7, 5), (16, 40), (12, 20, 3), (5, 6, 1), (3, 9, 4), (4, 4, 7), (2, 3, 4, 2), (160, 320, 3)):
            a = (rng.standard_normal(shape) * 100).astype(dt)
            if a.dtype.kind == "f":
                a.flat[::7] = np.nan
                a.flat[1::11] = np.inf
            for f in ((2, 3) if a.size > 5000 else (1, 2, 3, 5, 8, 24, 33)):
                got, want = imaging.upscale(a, f), np.repeat(np.repeat(a, f, axis=0), f, axis=1)
                assert got.shape == want.shape and got.dtype == want.dtype, (dt, shape, f)
                np.testing.assert_array_equal(got, want, err_msg=f"{dt} {shape} x{f}")
    view = np.arange(2 * 6 * 4, dtype=np.uint8).reshape(2, 6, 4)[:, ::2, :3]  # not contiguous
    np.testing.assert_array_equal(imaging.upscale(view, 4), np.repeat(np.repeat(view, 4, axis=0), 4, axis=1))
