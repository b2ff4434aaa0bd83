"""StereoPatch fusion and the controls, checked against the definitions of docs/model.md."""

import pytest
import torch

from stereopatch.core.config import PERCEPTION_VARIANTS, FusionConfig, compact_perception
from stereopatch.model.fusion import FusionBlock, StereoPatchFusion, relative_offsets
from stereopatch.model.perception import Perception
from stereopatch.core.types import ShapeError

GRIDS = [(10, 20), (20, 40), (30, 60)]


def _images(grid, B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    H, W = grid[0] * 16, grid[1] * 16
    rgb = torch.randint(0, 256, (B, H, W, 3), generator=g, dtype=torch.uint8)
    depth = 0.8 + 0.2 * torch.rand(B, H, W, generator=g)
    return rgb, depth


@pytest.mark.parametrize("grid", GRIDS)
def test_rows_sum_to_one_and_fast_equals_capture(grid):
    torch.manual_seed(0)
    p = Perception(compact_perception("stereopatch", grid))
    for blk in p.fusion.blocks:  # non-trivial bias so the fast path must apply it
        torch.nn.init.normal_(blk.b_row, std=1.0)
        torch.nn.init.normal_(blk.b_col, std=1.0)
    rgb, depth = _images(grid, B=1 if grid == (30, 60) else 2)
    fast, none = p(rgb, depth, capture=False)
    cap, trace = p(rgb, depth, capture=True)
    assert none is None
    N = grid[0] * grid[1]
    assert fast.shape == (rgb.shape[0], N, 64)
    torch.testing.assert_close(fast, cap, atol=1e-5, rtol=1e-5)
    assert len(trace.alpha) == 2 and trace.grid == grid
    for a, br, bc in zip(trace.alpha, trace.b_row, trace.b_col):
        assert a.shape == (rgb.shape[0], 4, N, N)
        assert (a.sum(-1) - 1).abs().max() < 1e-5
        assert br.shape == (2 * grid[0] - 1,) and bc.shape == (2 * grid[1] - 1,)
    assert trace.R0.shape == trace.D0.shape == trace.T_sp.shape == (rgb.shape[0], N, 64)


def test_relative_offsets_definition():
    dy, dx = relative_offsets((3, 4))
    # query p = (row 1, col 2) -> index 6; key j = (row 2, col 0) -> index 8
    assert dy[6, 8] - (3 - 1) == 2 - 1 and dx[6, 8] - (4 - 1) == 0 - 2


def test_depth_stream_never_receives_rgb():
    torch.manual_seed(0)
    grid = (10, 20)
    blk = FusionBlock(64, 4, grid)
    fusion = StereoPatchFusion(FusionConfig(width=64), grid)
    R = torch.randn(2, 200, 64)
    D = torch.randn(2, 200, 64)
    _, D1, _ = blk(R, D, fusion.P)
    _, D2, _ = blk(R + torch.randn_like(R), D, fusion.P)
    torch.testing.assert_close(D1, D2, atol=0, rtol=0)
    # ... while the RGB stream does receive depth
    R1, _, _ = blk(R, D, fusion.P)
    R2, _, _ = blk(R, D + torch.randn_like(D), fusion.P)
    assert (R1 - R2).abs().max() > 1e-3
    # and whole-model: perturbing RGB leaves the captured depth tokens unchanged
    p = Perception(compact_perception("stereopatch", grid))
    rgb, depth = _images(grid)
    _, t1 = p(rgb, depth, capture=True)
    _, t2 = p(255 - rgb, depth, capture=True)
    torch.testing.assert_close(t1.D0, t2.D0, atol=0, rtol=0)
    assert (t1.T_sp - t2.T_sp).abs().max() > 1e-3


def test_bias_favouring_zero_offset_attends_own_cell():
    grid = (10, 20)
    H_p, W_p = grid
    blk = FusionBlock(64, 4, grid)
    with torch.no_grad():  # remove content scores: q = 0
        blk.w_q.weight.zero_()
        blk.w_q.bias.zero_()
        blk.b_row.copy_(-2.0 * (torch.arange(2 * H_p - 1) - (H_p - 1)).abs().float())
        blk.b_col.copy_(-2.0 * (torch.arange(2 * W_p - 1) - (W_p - 1)).abs().float())
        blk.b_row[H_p - 1] += 8.0
        blk.b_col[W_p - 1] += 8.0
    P = StereoPatchFusion(FusionConfig(), grid).P
    _, _, alpha = blk(torch.randn(1, 200, 64), torch.randn(1, 200, 64), P, capture=True)
    own = torch.arange(200)
    assert (alpha.argmax(-1) == own).all()
    assert alpha[0, :, own, own].min() > 0.9


def test_only_projections_and_fusion_get_gradients():
    p = Perception(compact_perception("stereopatch"))
    rgb, depth = _images((10, 20))
    T, _ = p(rgb, depth)
    T.square().mean().backward()
    for name, prm in p.named_parameters():
        frozen = name.startswith(("rgb_encoder.", "depth_encoder."))
        assert prm.requires_grad is (not frozen), name
        if frozen:
            assert prm.grad is None, name
        else:
            assert prm.grad is not None and prm.grad.abs().sum() > 0, name
    # the encoders stay in eval mode when the parent trains
    p.train()
    assert not p.rgb_encoder.training and not p.depth_encoder.training and p.fusion.training


@pytest.mark.parametrize("variant", PERCEPTION_VARIANTS)
def test_every_variant_same_interface_and_trainable_parts_only(variant):
    p = Perception(compact_perception(variant))
    rgb, depth = _images((10, 20))
    T, trace = p(rgb, depth, capture=True)
    assert T.shape == (2, p.n_tokens, p.out_dim)
    assert p.n_tokens == (400 if variant == "late_concat" else 200)
    assert torch.isfinite(T).all()
    assert (trace.alpha != []) == (variant == "stereopatch")
    T.square().mean().backward()
    grads = [n for n, q in p.named_parameters() if q.grad is not None]
    assert grads and not any(n.startswith(("rgb_encoder.", "depth_encoder.")) for n in grads)
    # geometry-only ignores RGB, appearance-only ignores depth
    if variant in ("appearance", "geometry"):
        T3, _ = p(255 - rgb, depth) if variant == "geometry" else p(rgb, depth * 0.7)
        torch.testing.assert_close(T3, T.detach(), atol=0, rtol=0)


@pytest.mark.parametrize("variant", ["stereopatch", "rgbd", "patch_mlp"])
def test_invalid_depth_never_makes_nan_tokens(variant):
    p = Perception(compact_perception(variant))
    rgb, depth = _images((10, 20))
    depth[0, :40] = float("nan")
    depth[0, 40:80] = float("inf")
    depth[0, 80:100] = 0.0
    depth[1] = 0.0  # an image with no valid depth at all
    T, _ = p(rgb, depth)
    assert torch.isfinite(T).all()


def test_shape_errors_name_expected_shapes():
    p = Perception(compact_perception("stereopatch"))
    rgb, depth = _images((10, 20))
    with pytest.raises(ShapeError, match="registered to rgb"):
        p(rgb, depth[:, :80])
    with pytest.raises(ShapeError, match="aspect ratio"):
        p(rgb[:, :, :160], depth[:, :, :160])
    with pytest.raises(ShapeError, match=r"\(B, 3, 160, 320\)"):
        p.rgb_encoder.check_input(torch.zeros(1, 3, 100, 320))
    from stereopatch.encoders import build_encoder

    other = build_encoder(compact_perception().depth, (20, 40))
    with pytest.raises(ShapeError, match="20x40 lattice"):
        Perception(compact_perception("stereopatch"), depth_encoder=other)
    with pytest.raises(ValueError, match="expects 200 tokens"):
        p.fusion(torch.zeros(1, 200, 64), torch.zeros(1, 800, 64))


def test_bias_is_the_definition_at_every_pair():
    grid = (3, 5)
    blk = FusionBlock(64, 4, grid)
    torch.manual_seed(1)
    torch.nn.init.normal_(blk.b_row)
    torch.nn.init.normal_(blk.b_col)
    B = blk.bias()
    H_p, W_p = grid
    for p in range(H_p * W_p):
        for j in range(H_p * W_p):
            (yp, xp), (yj, xj) = divmod(p, W_p), divmod(j, W_p)
            want = blk.b_row[yj - yp + H_p - 1] + blk.b_col[xj - xp + W_p - 1]
            assert B[p, j] == want


def _fields_with_bias(grid, seed=0):
    torch.manual_seed(seed)
    fusion = StereoPatchFusion(FusionConfig(width=64, heads=4, blocks=3), grid)
    for blk in fusion.blocks:
        torch.nn.init.normal_(blk.b_row, std=1.0)
        torch.nn.init.normal_(blk.b_col, std=1.0)
    N = grid[0] * grid[1]
    return fusion.eval(), torch.randn(3, N, 64), torch.randn(4, N, 64)


@pytest.mark.parametrize("grid", [(10, 20), (4, 6)])
def test_indexed_rows_equal_the_full_forward_on_gathered_fields(grid):
    fusion, R_u, D_u = _fields_with_bias(grid)
    ri = torch.tensor([0, 0, 1, 2, 2, 0, 1])
    di = torch.tensor([0, 3, 1, 1, 2, 2, 3])
    with torch.no_grad():
        want, _ = fusion(R_u[ri], D_u[di])
        got = fusion.forward_indexed(R_u, D_u, ri, di)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    # a row depends on its own pair of fields only: the same combination gives the same tokens
    torch.testing.assert_close(got[0], fusion.forward_indexed(R_u[:1], D_u[:1], [0], [0])[0], atol=1e-5, rtol=1e-5)


def test_indexed_rows_refuse_bad_indices():
    fusion, R_u, D_u = _fields_with_bias((4, 6))
    with pytest.raises(IndexError, match="depth_index must lie in \\[0, 4\\)"):
        fusion.forward_indexed(R_u, D_u, [0, 1], [0, 4])
    with pytest.raises(IndexError, match="rgb_index"):
        fusion.forward_indexed(R_u, D_u, [-1], [0])
    with pytest.raises(ValueError, match="one length"):
        fusion.forward_indexed(R_u, D_u, [0, 1], [0])
    with pytest.raises(ValueError, match="expects 24 tokens"):
        fusion.forward_indexed(R_u[:, :5], D_u, [0], [0])


@pytest.mark.parametrize("variant", [v for v in PERCEPTION_VARIANTS if v != "rgbd"])
def test_tokens_indexed_equal_tokens_of_gathered_features(variant):
    torch.manual_seed(0)
    grid = (4, 8)
    p = Perception(compact_perception(variant, grid)).eval()
    rgb, depth = _images(grid, B=3, seed=2)
    f = p.features(rgb, depth)
    ri, di = torch.tensor([0, 1, 2, 0]), torch.tensor([2, 2, 0, 1])
    gathered = {k: v[ri] if k == "rgb" else v[di] for k, v in f.items()}
    with torch.no_grad():
        want, _ = p.tokens(gathered)
        got = p.tokens_indexed(f, ri, di)
    assert p.splits_modalities
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_tokens_indexed_refuses_the_raw_rgbd_control():
    p = Perception(compact_perception("rgbd", (4, 8)))
    assert not p.splits_modalities
    rgb, depth = _images((4, 8), B=1)
    with pytest.raises(ValueError, match="raw RGB-D control mixes RGB and depth"):
        p.tokens_indexed(p.features(rgb, depth), [0], [0])


def test_encoder_use_per_variant():
    from stereopatch.model.perception import uses_encoders

    assert uses_encoders("stereopatch") == (True, True)
    assert uses_encoders("appearance") == (True, False) and uses_encoders("geometry") == (False, True)
    assert uses_encoders("rgbd") == (False, False)
    with pytest.raises(ValueError, match="unknown perception variant 'nope'"):
        uses_encoders("nope")


def test_locality_prior_initialises_the_offset_tables_and_defaults_to_zeros():
    grid = (10, 20)
    zero = StereoPatchFusion(FusionConfig(), grid)
    for blk in zero.blocks:  # the paper's recipe: tables learnt from zero
        assert torch.count_nonzero(blk.b_row) == 0 and torch.count_nonzero(blk.b_col) == 0
    fus = StereoPatchFusion(FusionConfig(bias_init_slope=1.0), grid)
    for blk in fus.blocks:
        # b[d] = -slope * |d|, indexed by offset + n - 1 (offset 0 in the middle)
        assert blk.b_row.tolist() == [-abs(d) * 1.0 for d in range(-9, 10)]
        assert blk.b_col.tolist() == [-abs(d) * 1.0 for d in range(-19, 20)]
        B = blk.bias()
        p = 5 * 20 + 7  # cell (5, 7)
        assert B[p, p] == 0 and B[p, 6 * 20 + 9].item() == -3.0  # one row and two columns away
        assert blk.b_row.requires_grad  # a prior the training may move
    # with content scores at zero, the attention is the softmax of the bias: local at initialisation
    a = fus.blocks[0].bias().softmax(-1)[5 * 20 + 7].view(10, 20)
    assert a[4:7, 6:9].sum() > 0.6 and a[5, 7] == a.max()
    with pytest.raises(ValueError, match="bias_init_slope"):
        FusionConfig(bias_init_slope=-1.0)
    with pytest.raises(ValueError, match="bias_init_slope"):
        FusionConfig(bias_init_slope=float("nan"))


def test_train_option_sets_the_locality_prior():
    from stereopatch.core.config import get_preset
    from stereopatch.study.spec import train_options
    from stereopatch.training.cli import resolve_cli_config

    cfg = resolve_cli_config(get_preset("compact", head="act"), variant="stereopatch", fusion_bias_slope=0.5)
    assert cfg.perception.fusion.bias_init_slope == 0.5
    assert resolve_cli_config(cfg, variant="stereopatch").perception.fusion.bias_init_slope == 0.5  # None keeps
    assert "fusion_bias_slope" in train_options()  # a study spec's [train] table may set it
