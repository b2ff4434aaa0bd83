"""Patch-grid support (rho, coverage, N_eff) against its definition in docs/diagnostics.md."""

import numpy as np
import pytest

from stereopatch.core.geometry import cell_box
from workbench.diagnostics.support import footprint, grid_support, ring_cells

IMG = (160, 320)


@pytest.mark.parametrize("grid", [(10, 20), (20, 40), (30, 60)])
def test_cell_aligned_box_has_rho_equal_to_its_cell_count(grid):
    r0, c0, r1, c1 = 2, 3, 5, 9  # cells rows 2..4, cols 3..8 -> 18 cells
    u0, v0, _, _ = cell_box(r0, c0, IMG, grid)
    _, _, u1, v1 = cell_box(r1 - 1, c1 - 1, IMG, grid)
    fp = footprint((u0, v0, u1, v1), IMG, grid)
    assert fp.rho == pytest.approx(18.0)
    assert fp.coverage.sum() == pytest.approx(18.0)
    want = np.zeros(grid)
    want[r0:r1, c0:c1] = 1.0
    np.testing.assert_allclose(fp.coverage, want, atol=1e-9)
    assert not fp.clipped


@pytest.mark.parametrize("grid", [(10, 20), (30, 60)])
def test_unaligned_box_and_mask_coverage_sum_to_rho(grid):
    box = (37.2, 11.9, 101.3, 58.4)
    fp = footprint(box, IMG, grid)
    area = (101.3 - 37.2) * (58.4 - 11.9)
    assert fp.rho == pytest.approx(area * grid[0] * grid[1] / (IMG[0] * IMG[1]))
    assert fp.coverage.sum() == pytest.approx(fp.rho)
    assert fp.coverage.max() <= 1 + 1e-9
    mask = np.zeros(IMG, bool)
    yy, xx = np.mgrid[0:IMG[0], 0:IMG[1]]
    mask[(yy - 80) ** 2 + (xx - 150) ** 2 < 23 ** 2] = True
    fm = footprint(mask, IMG, grid)
    assert fm.rho == pytest.approx(mask.sum() * grid[0] * grid[1] / (IMG[0] * IMG[1]))
    assert fm.coverage.sum() == pytest.approx(fm.rho)


def test_small_target_on_three_grids_scales_rho_with_cell_count():
    box = (150.5, 70.5, 166.5, 86.5)  # 16 x 16 px = one cell of the 10x20 grid
    rhos = [footprint(box, IMG, g).rho for g in [(10, 20), (20, 40), (30, 60)]]
    np.testing.assert_allclose(rhos, [1.0, 4.0, 9.0])


def test_box_errors_and_clipping():
    with pytest.raises(ValueError, match="outside"):
        footprint((400, 10, 450, 20), IMG, (10, 20))
    with pytest.raises(ValueError, match="empty"):
        footprint((10, 10, 10, 20), IMG, (10, 20))
    with pytest.raises(ValueError, match="mask"):
        footprint(np.zeros((10, 10), bool), IMG, (10, 20))
    fp = footprint((-20, -20, 15.5, 15.5), IMG, (10, 20))
    assert fp.clipped and fp.rho == pytest.approx(1.0)


def test_ring_cells():
    t = np.zeros((6, 8), bool)
    t[2:4, 3:5] = True
    r1 = ring_cells(t, 1)
    assert r1.sum() == 16 - 4 and not (r1 & t).any()
    assert ring_cells(t, 2).sum() == 36 - 4
    corner = np.zeros((6, 8), bool)
    corner[0, 0] = True
    assert ring_cells(corner, 1).sum() == 3


def test_n_eff_counts_known_hot_cells(rng):
    grid = (10, 20)
    resp = 1.0 + 0.01 * rng.standard_normal(grid)
    r0, c0 = 4, 8
    u0, v0, _, _ = cell_box(r0, c0, IMG, grid)
    _, _, u1, v1 = cell_box(r0 + 2, c0 + 3, IMG, grid)  # 3 x 4 = 12 target cells
    hot = [(4, 8), (5, 9), (6, 11), (4, 10), (6, 8)]
    for r, c in hot:
        resp[r, c] = 5.0
    resp[0, 0] = 9.0  # a hot cell far away: counted on the grid, not in N_eff
    res = grid_support(resp, (u0, v0, u1, v1), IMG, k=3.0, ring=2)
    assert res.n_eff == len(hot)
    assert res.n_hot_grid == len(hot) + 1
    assert res.n_hot_ring == 0
    assert res.footprint.rho == pytest.approx(12.0)
    ring = res.response[ring_cells(res.footprint.cells, 2)]
    med = np.median(ring)
    assert res.threshold == pytest.approx(med + 3.0 * np.median(np.abs(ring - med)))
    d = res.to_dict()
    assert d["k"] == 3.0 and d["ring"] == 2 and d["n_eff"] == 5 and d["ring_cells"] == (7 * 8 - 12)


def test_n_eff_with_k_zero_and_whole_grid_target():
    resp = np.arange(200, dtype=float).reshape(10, 20)
    with pytest.raises(ValueError, match="whole grid"):
        grid_support(resp, (-0.5, -0.5, 319.5, 159.5), IMG)
