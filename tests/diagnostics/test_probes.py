"""Counterfactual probes (depth edit, deletion curves) against hand-computed values on policies built
so the answer is known, batched == looped on a real tiny policy, and the commands' JSON."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from diag_toys import run_cli, tiny_policy

from stereopatch.core.types import CameraModel, Observation
from workbench.diagnostics import probes
from workbench.diagnostics.probes import CellBox

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "sample_data"
GRID = (2, 4)
HW = (8, 16)  # 4x4-pixel cells


def _cell_means(depth: np.ndarray) -> np.ndarray:
    H, W = depth.shape
    return np.asarray(depth, np.float64).reshape(GRID[0], H // GRID[0], GRID[1], W // GRID[1]).mean((1, 3)).ravel()


class LinearCellPolicy:
    """Actions (x, y, z, gripper) over a 4-step chunk: z = 0.1 + s * (mean depth of cell ``cell``) metres,
    the gripper closes from step 2 on; x, y constant. The grasp height moves s mm per mm of depth there."""

    def __init__(self, s: float, cell: int):
        self.s, self.cell = s, cell

    def __call__(self, obs, noise):
        out = []
        for o in obs:
            z = 0.1 + self.s * _cell_means(o.depth)[self.cell]
            a = np.zeros((4, 4))
            a[:, 0], a[:, 1], a[:, 2] = 0.05, -0.02, z
            a[2:, 3] = 1.0
            out.append(a)
        a = np.stack(out)
        return a, a


class WeightedCellPolicy:
    """One action, A = sum_j w_j * (mean depth of cell j): deleting cells moves it by sum w_j (fill - d_j)."""

    w = np.arange(1.0, 9.0)

    def __call__(self, obs, noise):
        a = np.stack([[[float(self.w @ _cell_means(o.depth))]] for o in obs])
        return a, a


def _obs(depth: np.ndarray, seed: int = 0) -> Observation:
    rng = np.random.default_rng(seed)
    H, W = depth.shape
    K = np.array([[20.0, 0, (W - 1) / 2], [0, 20.0, (H - 1) / 2], [0, 0, 1]])
    T = np.diag([1.0, -1.0, -1.0, 1.0])  # looking straight down from z = 1.2
    T[2, 3] = 1.2
    return Observation(rgb=rng.integers(0, 256, (H, W, 3), dtype=np.uint8), depth=depth.astype(np.float32),
                       wrist=np.zeros((4, 4, 3), np.uint8), state=np.zeros(4, np.float32),
                       camera=CameraModel(K=K, T_world_from_cam=T, width=W, height=H))


def test_regions_parse_check_and_control():
    b = probes.parse_region("0, 1, 1,2", GRID)
    assert b == CellBox(0, 1, 1, 2) and b.shape == (2, 2) and sorted(b.cells(GRID)) == [1, 2, 5, 6]
    with pytest.raises(ValueError, match="outside the 2x4 patch grid"):
        probes.parse_region("0,0,2,1", GRID)
    with pytest.raises(ValueError, match="is empty"):
        probes.parse_region("1,0,0,1", GRID)
    with pytest.raises(ValueError, match="four integers"):
        probes.parse_region("0,0,1", GRID)
    m = probes.box_pixel_mask(CellBox(1, 3, 1, 3), GRID, HW)
    assert m.sum() == 16 and m[4:, 12:].all()
    # the control box has the target's size and lies as far away as the grid allows
    assert probes.control_box(CellBox(0, 0, 0, 0), GRID) == CellBox(1, 3, 1, 3)
    assert probes.control_box(CellBox(0, 2, 1, 3), GRID) == CellBox(0, 0, 1, 1)


def test_depth_edit_recovers_a_known_slope_and_a_zero_control():
    s = -0.7
    pol = LinearCellPolicy(s, cell=5)  # cell (1, 1)
    frames = [_obs(np.full(HW, 1.0 + 0.01 * i), seed=i) for i in range(3)]
    tgt, ctl = CellBox(1, 1, 1, 1), probes.control_box(CellBox(1, 1, 1, 1), GRID)
    masks = [probes.box_pixel_mask(tgt, GRID, HW)] * 3
    cmasks = [probes.box_pixel_mask(ctl, GRID, HW)] * 3
    dims = probes.ActionDims.from_names(["x", "y", "z", "gripper"], 4)
    res = probes.depth_edit(pol, frames, masks, cmasks, dims, h_mm=(-30, -10, 0, 10, 30), n_boot=200)
    assert res.readout == "grasp_z"
    assert res.slope == pytest.approx(s, abs=1e-4)
    assert res.slope_ci95[0] == pytest.approx(s, abs=1e-4) and res.slope_ci95[1] == pytest.approx(s, abs=1e-4)
    assert res.control_slope == pytest.approx(0.0, abs=1e-6)
    assert res.dim_slopes["z"] == pytest.approx(s, abs=1e-4) and res.dim_slopes["x"] == pytest.approx(0.0, abs=1e-9)
    # the readout itself: grasp height in mm at h = 0 is 1000 * (0.1 + s * depth)
    assert res.y[0, 2] == pytest.approx(1e3 * (0.1 + s * 1.0), abs=1e-3)
    assert res.y[0, 4] - res.y[0, 2] == pytest.approx(30 * s, abs=1e-3)
    # invalid pixels stay invalid under an edit
    d = np.full(HW, 1.0, np.float32)
    d[0, 0] = 0.0
    e = probes.edit_depth(d, np.ones(HW, bool), 0.01)
    assert e[0, 0] == 0.0 and e[1, 1] == pytest.approx(1.01)
    # a camera looking straight down: the geometric slope is -1
    assert probes.geometric_slope(frames[0], tgt, GRID) == pytest.approx(-1.0)


def test_depth_edit_slope_interval_is_a_bootstrap_over_frames():
    frames = [_obs(np.full(HW, 1.0), seed=i) for i in range(4)]
    slopes = [-0.2, -0.4, -0.6, -0.8]
    dims = probes.ActionDims.from_names(["x", "y", "z", "gripper"], 4)
    m = [probes.box_pixel_mask(CellBox(0, 0, 0, 0), GRID, HW)] * 4
    c = [probes.box_pixel_mask(CellBox(1, 3, 1, 3), GRID, HW)] * 4

    class PerFrame:
        def __call__(self, obs, noise):
            rows = []
            for o in obs:
                i = next(j for j, f in enumerate(frames) if np.array_equal(f.rgb, o.rgb))
                rows.append(LinearCellPolicy(slopes[i], 0)([o], None)[0][0])
            a = np.stack(rows)
            return a, a

    res = probes.depth_edit(PerFrame(), frames, m, c, dims, h_mm=(-10, 0, 10), n_boot=500, seed=3)
    assert res.frame_slopes == pytest.approx(slopes, abs=1e-4)
    assert res.slope == pytest.approx(-0.5, abs=1e-4)
    lo, hi = res.slope_ci95
    assert -0.8 - 1e-4 <= lo < -0.5 < hi <= -0.2 + 1e-4
    assert (lo, hi) == probes.bootstrap_mean_ci(res.frame_slopes, n_boot=500, seed=3)


def test_deletion_curves_match_the_hand_computed_values():
    d = np.full(HW, 1.0, np.float32)
    d[0:4, 4:8] = 0.9  # cell 1
    d[4:8, 4:8] = 0.8  # cell 5
    o = _obs(d)
    fill_d, fill_rgb = probes.neutral_fills(o)
    assert float(fill_d[0, 0]) == 1.0  # the table plane: the median depth
    rest = [2, 3, 4, 6, 7]
    fr = probes.DeletionFrame(obs=o, rankings={"attention": np.array([5, 1, 0] + rest),
                                               "saliency": np.array([0, 1, 2, 3, 4, 5, 6, 7])},
                              random=np.array([[1, 0, 2, 3, 4, 5, 6, 7], [7, 6, 5, 4, 3, 2, 1, 0]]),
                              fill_depth=fill_d, fill_rgb=fill_rgb)
    res = probes.deletion_curves(WeightedCellPolicy(), [fr], GRID, k_max=3, k_actions=1)
    # w = 1..8: deleting cell 5 moves A by 6 * 0.2 = 1.2, cell 1 by 2 * 0.1 = 0.2, the others by 0
    assert res.curves["depth"]["attention"] == pytest.approx([1.2, 1.4, 1.4], abs=1e-5)
    assert res.curves["depth"]["saliency"] == pytest.approx([0.0, 0.2, 0.2], abs=1e-5)
    assert res.curves["depth"]["random"] == pytest.approx([0.1, 0.1, 0.7], abs=1e-5)
    out = res.to_dict()
    assert out["k"] == [1, 2, 3]
    assert out["auc_attention"] == pytest.approx(4.0 / 3.0, abs=1e-5)
    assert out["auc_saliency"] == pytest.approx(0.4 / 3.0, abs=1e-5)
    assert out["auc_random"] == pytest.approx(0.3, abs=1e-5)
    # the policy ignores RGB: the RGB deletion curves are flat zero
    assert out["rgb_auc_attention"] == 0.0 and out["rgb_curves"]["random"] == [0.0, 0.0, 0.0]
    # a deleted set met twice in one frame is evaluated once: 10 distinct sets per modality + the frame
    assert res.variants == 1 + 2 * 10
    assert probes.rank_cells(np.array([0.1, 0.3, 0.3, 0.0])).tolist() == [1, 2, 0, 3]


def _tiny_frames(n=2):
    H, W = 64, 128  # the tiny policy's 4x8 grid at 16 px
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        d = np.full((H, W), 1.2, np.float32)
        d[16:32, 32:64] = 1.1 - 0.02 * i
        out.append(Observation(rgb=rng.integers(0, 256, (H, W, 3), dtype=np.uint8), depth=d,
                               wrist=rng.integers(0, 256, (16, 16, 3), dtype=np.uint8),
                               state=rng.standard_normal(4).astype(np.float32)))
    return out


@pytest.mark.parametrize("head", ["act", "dp"])
def test_batched_probes_equal_the_per_variant_loop(head):
    from workbench.diagnostics.engine import noise_fn, predict_fn

    pol = tiny_policy(head)
    grid = tuple(pol.perception.grid)
    frames = _tiny_frames()
    pred, nz = predict_fn(pol, steps=2), noise_fn(pol, steps=2)(len(frames), 0)
    hw = frames[0].depth.shape
    m = [probes.box_pixel_mask(CellBox(1, 2, 1, 3), grid, hw)] * 2
    c = [probes.box_pixel_mask(CellBox(3, 0, 3, 1), grid, hw)] * 2
    dims = probes.ActionDims.from_names(None, pol.action_dim)
    dims.z = 2
    kw = dict(h_mm=(-20, 0, 20), readout="z_mean", noise=nz, n_boot=50)
    a = probes.depth_edit(pred, frames, m, c, dims, **kw)
    b = probes.depth_edit(pred, frames, m, c, dims, loop=True, **kw)
    np.testing.assert_allclose(a.y, b.y, atol=1e-3)
    np.testing.assert_allclose(a.y_control, b.y_control, atol=1e-3)
    N = grid[0] * grid[1]
    dfr = [probes.DeletionFrame(obs=o, rankings={"saliency": np.arange(N)}, random=probes.random_orders(N, 1, i),
                                fill_depth=probes.neutral_fills(o)[0], fill_rgb=probes.neutral_fills(o)[1])
           for i, o in enumerate(frames)]
    x = probes.deletion_curves(pred, dfr, grid, k_max=3, noise=nz)
    y = probes.deletion_curves(pred, dfr, grid, k_max=3, noise=nz, loop=True)
    for mod in ("depth", "rgb"):
        for n in ("saliency", "random"):
            np.testing.assert_allclose(x.curves[mod][n], y.curves[mod][n], atol=1e-4)
    assert x.to_dict()["auc_attention"] is None or head == "act"


def test_rankings_from_a_frame_analysis():
    from workbench.diagnostics.engine import analyze_frame

    pol = tiny_policy("act")
    o = _tiny_frames(1)[0]
    an = analyze_frame(pol, o, with_points=False)
    r = probes.analysis_rankings(an, (1, 2), 1)
    w = an.attention.alpha[1, :, 1 * 8 + 2, :].mean(0)
    assert w[r["attention"][0]] == w.max() and sorted(r["attention"].tolist()) == list(range(32))
    assert an.saliency.map.ravel()[r["saliency"][0]] == an.saliency.map.max()
    with pytest.raises(ValueError, match="fusion blocks 0..1"):
        probes.analysis_rankings(an, (1, 2), 2)
    with pytest.raises(ValueError, match="outside the 4x8 patch grid"):
        probes.analysis_rankings(an, (4, 0), 0)


# ---------------------------------------------------------------------------------------------- commands


def test_probe_commands_on_the_tiny_episodes(setup, capsys, tmp_path):
    out = tmp_path / "edit.json"
    rc, _, err = run_cli(capsys, "depth-edit", "--policy", setup["policy"], "--episodes", setup["episodes"],
                         "--h-mm", "-20", "0", "20", "--json", str(out), "--n-boot", "100")
    assert rc == 0, err
    d = json.loads(out.read_text())
    for key in ("slope", "slope_ci95", "control_slope", "control_slope_ci95", "frames", "h_mm"):
        assert key in d
    assert d["h_mm"] == [-20.0, 0.0, 20.0] and d["frames"]
    boxes = {0: {"r0": 1, "c0": 1, "r1": 2, "c1": 3, "cells": 6}, 1: {"r0": 1, "c0": 4, "r1": 2, "c1": 5, "cells": 4}}
    for f in d["frames"]:  # the raised block, found in the depth: rows 20..39, cols 30..49 (+40 at location 1)
        loc = {"ep_a": 0, "ep_b": 0, "ep_c": 1, "ep_d": 1}[f["episode"]]
        assert f["region"] == {**boxes[loc], "source": "depth"}
        assert f["control_region"]["c0"] in (0, 8 - (f["region"]["c1"] - f["region"]["c0"] + 1))
    rc, text, err = run_cli(capsys, "deletion", "--policy", setup["policy"], "--episodes", setup["episodes"],
                            "--episode", "ep_b", "--k-max", "4", "--block", "1", "--json", "-")
    assert rc == 0, err
    d = json.loads(text)
    for key in ("auc_attention", "auc_random", "auc_saliency", "k", "rgb_auc_attention"):
        assert key in d
    assert d["k"] == [1, 2, 3, 4] and d["frames"][0]["block"] == 1
    for argv, msg in ((["depth-edit", "--region", "0,0,9,9"], "outside the 4x8 patch grid"),
                      (["depth-edit", "--h-mm", "5", "5"], "at least two different values"),
                      (["depth-edit", "--h-mm", "nan", "5"], "must be finite"),
                      (["depth-edit", "--episode", "nope"], "unknown episode 'nope'"),
                      (["deletion", "--block", "7"], "fusion blocks 0..1"),
                      (["deletion", "--k-max", "99"], "k_max must be in 1..32"),
                      (["deletion", "--fill", "donor"], "--fill donor needs --donor")):
        rc, _, err = run_cli(capsys, argv[0], "--policy", setup["policy"], "--episodes", setup["episodes"], *argv[1:])
        assert rc == 2 and msg in err, (argv, err)
        assert "Traceback" not in err


def test_probe_commands_on_a_bundled_episode_folder(capsys, tmp_path):
    pol = str(SAMPLE / "policies" / "stereopatch_act")
    eps = str(SAMPLE / "episodes" / "pick_place")
    out = tmp_path / "edit.json"
    rc, _, err = run_cli(capsys, "depth-edit", "--policy", pol, "--episodes", eps, "--json", str(out))
    assert rc == 0, err
    d = json.loads(out.read_text())
    assert d["readout"] == "grasp_z" and d["frames"][0]["region"]["source"] == "replay"
    assert d["slope"] is not None and d["slope_ci95"][0] <= d["slope"] <= d["slope_ci95"][1]
    assert d["geometric_slope"] == pytest.approx(-1.0, abs=0.02)
    rc, _, err = run_cli(capsys, "deletion", "--policy", pol, "--episodes", eps, "--json", str(out))
    assert rc == 0, err
    d = json.loads(out.read_text())
    assert d["k"] == list(range(1, 11)) and all(d[k] is not None for k in ("auc_attention", "auc_random",
                                                                            "auc_saliency"))


def test_deleting_cells_that_hold_the_fill_already_is_evaluated_once(monkeypatch):
    """Deleting table cells with the table fill leaves the depth map as it was: such a variant is its
    parent's input, the head runs once for all of them, and the curves still equal the loop's."""
    from workbench.diagnostics.engine import predict_fn

    pol = tiny_policy("act")
    grid = tuple(pol.perception.grid)
    o = _tiny_frames(1)[0]  # a table at 1.2 m (the median) with a block in cells (1, 2..3)
    N = grid[0] * grid[1]
    order = np.array([0, 1, 10, 11] + [c for c in range(N) if c not in (0, 1, 10, 11)])  # table, table, block, ...
    fd, fc = probes.neutral_fills(o)
    dfr = [probes.DeletionFrame(obs=o, rankings={"saliency": order}, random=np.zeros((0, N), np.int64),
                                fill_depth=fd, fill_rgb=fc)]
    seen = []
    real = pol.actions_from_tokens

    def counting(T, *a, **kw):
        seen.append(int(T.shape[0]))
        return real(T, *a, **kw)

    monkeypatch.setattr(pol, "actions_from_tokens", counting)
    pred = predict_fn(pol)
    x = probes.deletion_curves(pred, dfr, grid, k_max=4, modalities=("depth",))
    assert x.variants == 5 and sum(seen) == 3  # the frame, k = 1, 2 (both = the frame), 3, 4: three distinct inputs
    assert x.curves["depth"]["saliency"][:2] == [0.0, 0.0]
    y = probes.deletion_curves(pred, dfr, grid, k_max=4, modalities=("depth",), loop=True)
    np.testing.assert_allclose(x.curves["depth"]["saliency"], y.curves["depth"]["saliency"], atol=1e-4)
