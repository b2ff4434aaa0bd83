"""Attention maps and head statistics against their definitions in docs/diagnostics.md (synthetic and captured traces)."""

import math

import numpy as np
import pytest
import torch

from stereopatch.core.types import CameraModel, Trace
from workbench.diagnostics.attention import AttentionBundle, head_statistics_arrays

GRID = (4, 6)
N = 24


def _trace(alpha_blocks, grid=GRID):
    Hp, Wp = grid
    return Trace(grid=grid, alpha=[torch.as_tensor(a)[None] for a in alpha_blocks],
                 b_row=[torch.arange(2 * Hp - 1, dtype=torch.float32) * (l + 1) for l in range(len(alpha_blocks))],
                 b_col=[torch.arange(2 * Wp - 1, dtype=torch.float32) * 0.1 for _ in alpha_blocks])


def test_uniform_rows_have_entropy_one_and_mass_of_cell_counts():
    a = np.full((1, N, N), 1.0 / N, np.float32)
    st = head_statistics_arrays(a, GRID)
    np.testing.assert_allclose(st["entropy"], 1.0, atol=1e-6)
    np.testing.assert_allclose(st["self_mass"], 1.0 / N, atol=1e-7)
    # interior cell (1, 1): 9 neighbours; corner (0, 0): 4; edge (0, 2): 6
    np.testing.assert_allclose(st["neighbourhood_mass"][0, 1 * 6 + 1], 9 / N, atol=1e-6)
    np.testing.assert_allclose(st["neighbourhood_mass"][0, 0], 4 / N, atol=1e-6)
    np.testing.assert_allclose(st["neighbourhood_mass"][0, 2], 6 / N, atol=1e-6)
    # mean distance from (0, 0) under uniform attention: mean of sqrt(r^2 + c^2)
    r, c = np.mgrid[0:4, 0:6]
    np.testing.assert_allclose(st["mean_distance"][0, 0], np.sqrt(r ** 2 + c ** 2).mean(), rtol=1e-5)


def test_one_hot_rows_have_entropy_zero_and_known_distance():
    a = np.zeros((N, N), np.float32)
    target = 3 * 6 + 5  # every patch looks at cell (3, 5)
    a[:, target] = 1.0
    st = head_statistics_arrays(a, GRID)
    np.testing.assert_allclose(st["entropy"], 0.0, atol=1e-7)
    # patch (0, 1) -> (3, 5): distance sqrt(9 + 16) = 5
    assert st["mean_distance"][1] == pytest.approx(5.0)
    assert st["self_mass"][target] == 1.0 and st["self_mass"][0] == 0.0
    assert st["neighbourhood_mass"][2 * 6 + 4] == 1.0  # (2, 4) is next to (3, 5)
    assert st["neighbourhood_mass"][1 * 6 + 3] == 0.0  # (1, 3) is two rows away
    assert (st["peak"] == target).all()


def test_two_point_row_entropy_and_distance():
    a = np.zeros((N, N), np.float32)
    a[0, 0] = 0.5
    a[0, 6 * 2 + 0] = 0.5  # (2, 0): distance 2
    a[1:] = 1.0 / N
    st = head_statistics_arrays(a, GRID)
    assert st["entropy"][0] == pytest.approx(math.log(2) / math.log(N), rel=1e-5)
    assert st["mean_distance"][0] == pytest.approx(1.0)
    assert st["self_mass"][0] == pytest.approx(0.5)
    assert st["neighbourhood_mass"][0] == pytest.approx(0.5)


def test_maps_equal_rows_of_the_trace_and_bias_map_matches_tables(rng):
    blocks = []
    for _ in range(2):
        logits = rng.normal(size=(3, N, N)).astype(np.float32)
        blocks.append(torch.as_tensor(logits).softmax(-1).numpy())
    trace = _trace(blocks)
    b = AttentionBundle.from_trace(trace)
    for row, col in [(0, 0), (2, 3), (3, 5)]:
        p = row * 6 + col
        m = b.maps(row, col)
        assert m.shape == (2, 3, 4, 6)
        for l in range(2):
            for h in range(3):
                np.testing.assert_array_equal(m[l, h].ravel(), blocks[l][h, p])
        bias = b.bias_map(row, col)
        for l in range(2):
            for j in range(N):
                yj, xj = divmod(j, 6)
                want = trace.b_row[l][yj - row + 3] + trace.b_col[l][xj - col + 5]
                assert bias[l, yj, xj] == pytest.approx(float(want))
    st = b.patch(2, 3).stats
    assert len(st) == 6 and {(s.block, s.head) for s in st} == {(l, h) for l in range(2) for h in range(3)}
    with pytest.raises(IndexError, match="outside the 4x6 patch grid"):
        b.maps(4, 0)
    with pytest.raises(IndexError):
        b.patch(0, -1)


def test_captured_trace_from_perception_rows():
    from stereopatch.core.config import compact_perception
    from stereopatch.model.perception import Perception

    torch.manual_seed(0)
    p = Perception(compact_perception("stereopatch", (4, 8)))
    rgb = torch.randint(0, 256, (1, 64, 128, 3), dtype=torch.uint8)
    depth = 0.5 + torch.rand(1, 64, 128)
    with torch.no_grad():
        _, trace = p(rgb, depth, capture=True)
    b = AttentionBundle.from_trace(trace)
    m = b.maps(1, 5)
    for l in range(len(trace.alpha)):
        np.testing.assert_array_equal(m[l].reshape(m.shape[1], -1), trace.alpha[l][0, :, 1 * 8 + 5].numpy())


def test_points_drop_nan_cells_and_carry_weights():
    H, W = 40, 60
    depth = np.full((H, W), 2.0, np.float32)
    depth[:10, :10] = 0.0  # cell (0, 0) of a 4x6 grid has no valid depth
    K = np.array([[50.0, 0, (W - 1) / 2], [0, 50.0, (H - 1) / 2], [0, 0, 1]])
    cam = CameraModel(K=K, T_world_from_cam=np.eye(4), width=W, height=H)
    a = np.full((1, N, N), 1.0 / N, np.float32)
    a[0, 7] = 0.0
    a[0, 7, 8] = 1.0
    b = AttentionBundle.from_trace(_trace([a]), depth=depth, camera=cam)
    pts = b.points(1, 1, block=0, head=0)
    assert len(pts.points) == N - 1 and [0, 0] not in pts.cells.tolist()
    np.testing.assert_allclose(pts.points[:, 2], 2.0)
    i = pts.cells.tolist().index([1, 2])
    assert pts.weights[i] == 1.0 and pts.weights.sum() == pytest.approx(1.0)
    hot = b.points(1, 1, block=0, head=0, min_weight=0.5)
    assert hot.cells.tolist() == [[1, 2]]
    # cell (1, 2) centre: u = 2.5 * 10 - 0.5 = 24.5, v = 1.5 * 10 - 0.5 = 14.5
    np.testing.assert_allclose(hot.points[0], [(24.5 - 29.5) / 50 * 2, (14.5 - 19.5) / 50 * 2, 2.0], rtol=1e-5)


def test_trace_without_attention_is_a_clear_error():
    with pytest.raises(ValueError, match="no cross-attention"):
        AttentionBundle.from_trace(Trace(grid=GRID))


@pytest.mark.parametrize("hw, grid", [((40, 60), (4, 6)), ((45, 61), (4, 6))])
def test_vectorised_cell_points_equal_geometry(hw, grid, rng):
    from stereopatch.core.geometry import cell_world_points
    from workbench.diagnostics.attention import world_cell_points

    H, W = hw
    depth = (1.0 + rng.random((H, W))).astype(np.float32)
    depth[:12, :12] = 0.0
    depth[20, 20] = np.nan
    T = np.eye(4)
    T[:3, 3] = [0.1, -0.2, 1.0]
    cam = CameraModel(K=np.array([[50.0, 0, W / 2], [0, 50.0, H / 2], [0, 0, 1]]), T_world_from_cam=T, width=W, height=H)
    np.testing.assert_allclose(world_cell_points(depth, cam, grid), cell_world_points(depth, cam, grid), equal_nan=True)
