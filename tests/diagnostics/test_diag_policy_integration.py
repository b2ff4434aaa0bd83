"""Diagnostics on real (tiny, untrained) Policies: saliency vs finite differences, swaps batched vs
per-pair, frame analysis vs infer, attention vs the captured trace."""

import copy
import dataclasses

import numpy as np
import pytest
import torch
from diag_toys import make_obs, tiny_policy

from workbench.diagnostics.engine import analyze_frame, frame_saliency, frame_tokens, noise_fn, predict_fn, token_action_fn
from workbench.diagnostics.swaps import SwapPair, swap_deltas, swap_deltas_loop


@pytest.fixture(scope="module")
def act():
    return tiny_policy("act")


@pytest.fixture(scope="module")
def dp():
    return tiny_policy("dp", n_obs_steps=2)


def _obs(seed, height=0.0):
    return make_obs(np.random.default_rng(seed), H=64, W=128, height=height)


def _fd_scores(policy, obs, noise, tokens, units="normalized", steps=None):
    """Central-difference s_i = sum_c |u_ic * df/du_ic| in float64, every coordinate of the listed
    tokens, perturbed copies evaluated as one batch."""
    ft = frame_tokens(policy, obs, capture=False)
    p64 = copy.deepcopy(policy).double()
    out = {}
    eps = 1e-6
    for kind, i in tokens:
        base = ft.T_sp if kind == "T" else ft.wrist
        C = base.shape[-1]
        X = base.double().repeat(2 * C, 1, 1)
        for c in range(C):
            X[2 * c, i, c] += eps
            X[2 * c + 1, i, c] -= eps
        B = 2 * C
        ftB = dataclasses.replace(ft, state=ft.state.double().expand(B, *ft.state.shape[1:]),
                                  T_past=None if ft.T_past is None else ft.T_past.double().expand(B, *ft.T_past.shape[1:]),
                                  W_past=None if ft.W_past is None else ft.W_past.double().expand(B, *ft.W_past.shape[1:]))
        nz = None if noise is None else noise.double().expand(B, *noise.shape[1:])
        fn = token_action_fn(p64, ftB, nz, steps, units)
        with torch.no_grad():
            if kind == "T":
                A = fn(X, ft.wrist.double().expand(B, -1, -1))
            else:
                A = fn(ft.T_sp.double().expand(B, -1, -1), X)
        f = 0.5 * (A ** 2).flatten(1).sum(1)
        grad = (f[0::2] - f[1::2]) / (2 * eps)
        out[(kind, i)] = float((base[0, i].double() * grad).abs().sum())
    return out


def _step_embed_any_dtype(self, t):
    """StepEmbedding.forward computing in its weights' dtype (upstream fixes float32), so that the
    finite-difference reference can run the DP head in float64."""
    import math

    half = self.dim // 2
    dt = self.mlp[0].weight.dtype
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=dt) / (half - 1))
    ang = t.to(dt)[:, None] * freqs[None]
    return self.mlp(torch.cat([ang.sin(), ang.cos()], dim=-1))


@pytest.mark.parametrize("head", ["act", "dp"])
def test_saliency_matches_finite_differences_on_tiny_policy(head, act, dp, monkeypatch):
    from stereopatch.heads import diffusion

    monkeypatch.setattr(diffusion.StepEmbedding, "forward", _step_embed_any_dtype)
    policy = act if head == "act" else dp
    steps = None if head == "act" else 2  # two DDIM steps keep the test fast; the chain is still differentiated
    obs = _obs(1)
    noise = policy.sample_noise(1, seed=4)
    sal, A = frame_saliency(policy, obs, noise=noise, steps=steps)
    tokens = [("T", 0), ("T", 13), ("W", 2)]
    fd = _fd_scores(policy, obs, noise, tokens, steps=steps)
    flat = sal.perception.reshape(-1)
    for (kind, i), want in fd.items():
        got = flat[i] if kind == "T" else sal.wrist[i]
        assert got == pytest.approx(want, rel=2e-3, abs=1e-6), (kind, i)
    # the objective is 0.5 ||A_hat||^2 of the policy's own normalised prediction
    out = policy.infer(obs, noise=None if noise is None else noise[0], history=[], steps=steps)
    assert sal.objective == pytest.approx(0.5 * float((out.actions_normalized.astype(np.float64) ** 2).sum()), rel=1e-4)
    np.testing.assert_allclose(A, out.actions_normalized, atol=1e-5)


def test_raw_unit_saliency_differs_from_normalized(act):
    obs = _obs(2)
    s_n, _ = frame_saliency(act, obs)
    s_r, _ = frame_saliency(act, obs, units="raw")
    assert s_r.units == "raw" and s_r.perception.shape == s_n.perception.shape


@pytest.mark.parametrize("head", ["act", "dp"])
def test_analyze_frame_matches_infer_and_trace(head, act, dp):
    policy = act if head == "act" else dp
    obs = _obs(3)
    noise = policy.sample_noise(1, seed=1)
    fa = analyze_frame(policy, obs, noise=noise)
    out = policy.infer(obs, capture=True, noise=None if noise is None else noise[0], history=[])
    np.testing.assert_allclose(fa.actions, out.actions, atol=1e-5)
    np.testing.assert_allclose(fa.actions_normalized, out.actions_normalized, atol=1e-5)
    m = fa.attention.maps(2, 5)
    for l, a in enumerate(out.trace.alpha):
        np.testing.assert_allclose(m[l].reshape(m.shape[1], -1), a[0, :, 2 * 8 + 5].numpy(), atol=1e-6)
    pts = fa.attention.points(2, 5, block=0)
    assert len(pts.points) == 32 and pts.weights.sum() == pytest.approx(1.0, abs=1e-5)


@pytest.mark.parametrize("head", ["act", "dp"])
def test_analysis_without_saliency_has_the_full_analysis_actions_and_attention(head, act, dp):
    """``saliency=False``: the forward pass alone; the same actions and attention as the full analysis."""
    policy = act if head == "act" else dp
    obs = _obs(5)
    noise = policy.sample_noise(1, seed=3)
    full = analyze_frame(policy, obs, noise=noise)
    fwd = analyze_frame(policy, obs, noise=noise, saliency=False)
    assert fwd.saliency is None and full.saliency is not None
    # the head without autograd takes ACT's inference fast path (fused projections): equal up to float
    # rounding (stereopatch/heads/act.py tests it at 1e-5); the perception and its attention are the same
    np.testing.assert_allclose(fwd.actions, full.actions, rtol=0, atol=1e-5)
    np.testing.assert_allclose(fwd.actions_normalized, full.actions_normalized, rtol=0, atol=1e-5)
    np.testing.assert_array_equal(fwd.attention.alpha, full.attention.alpha)
    assert "forward" in fwd.timing and "forward_backward" not in fwd.timing
    assert fwd.to_dict()["saliency"] is None


def test_head_stats_of_one_patch_equal_the_every_patch_statistics():
    from workbench.diagnostics.attention import AttentionBundle

    rng = np.random.default_rng(4)
    a = rng.random((2, 3, 32, 32)).astype(np.float32)
    a[0, 1, 9, :5] = 0.0  # zero weights: entropy's 0 log 0
    a /= a.sum(-1, keepdims=True)
    z = np.zeros((2, 7), np.float32)
    one = AttentionBundle(alpha=a, b_row=z, b_col=np.zeros((2, 15), np.float32), grid=(4, 8))
    every = AttentionBundle(alpha=a, b_row=z, b_col=np.zeros((2, 15), np.float32), grid=(4, 8))
    every.statistics()
    for r, c in [(0, 0), (1, 1), (3, 7), (2, 5)]:
        assert one.head_stats(r, c) == every.head_stats(r, c)
    assert one._stats is None  # the one patch's rows only


def test_control_variant_has_no_attention_but_saliency():
    pol = tiny_policy("act", variant="late_concat")
    fa = analyze_frame(pol, _obs(4))
    assert fa.attention is None
    assert fa.saliency.perception.shape == (2, 4, 8)


@pytest.mark.parametrize("head", ["act", "dp"])
def test_swaps_batched_equal_loop_and_self_swap_is_zero(head, act, dp):
    policy = act if head == "act" else dp
    pairs = [SwapPair(_obs(10 + i), _obs(20 + i, height=0.05), label=str(i)) for i in range(3)]
    pairs.append(SwapPair(pairs[0].base, pairs[0].base, label="self"))
    steps = None if head == "act" else 2
    pred, nfn = predict_fn(policy, steps), noise_fn(policy, steps)
    batched = swap_deltas(pred, pairs, noise_fn=nfn, seed=2, chunk_pairs=3)
    loop = swap_deltas_loop(pred, pairs, noise_fn=nfn, seed=2)
    # DP's first DDIM step starts at t = 99 where alpha_bar = 2.4e-7: x0 = (x - sqrt(1 - ab) eps) / sqrt(ab)
    # multiplies float32 rounding (which differs between batch sizes) ~2000x, so batched and batch-1
    # DP predictions agree to ~2e-4 only (measured); ACT (and the noise bookkeeping, tested on the toy
    # policy with noise) agree to 1e-5.
    tol = 1e-5 if head == "act" else 1e-3
    for a, b in zip(batched, loop):
        assert abs(a.d_depth - b.d_depth) < tol and abs(a.d_rgb - b.d_rgb) < tol
    assert batched[-1].d_depth == 0.0 and batched[-1].d_rgb == 0.0
    assert all(r.d_depth > 0 and r.d_rgb > 0 for r in batched[:-1])
    assert batched[0].k == 10


@pytest.mark.parametrize("variant", ["rgbd", "geometry"])
def test_swaps_on_controls_equal_loop(variant):
    pol = tiny_policy("act", variant=variant)
    pairs = [SwapPair(_obs(30 + i), _obs(40 + i, height=0.05)) for i in range(2)]
    pred = predict_fn(pol)
    assert pred.can_split_features == (variant != "rgbd")
    for a, b in zip(swap_deltas(pred, pairs), swap_deltas_loop(pred, pairs)):
        assert abs(a.d_depth - b.d_depth) < 1e-5 and abs(a.d_rgb - b.d_rgb) < 1e-5
    if variant == "geometry":  # depth-only perception: an RGB swap can only move actions through nothing
        assert all(r.d_rgb == 0.0 for r in swap_deltas(pred, pairs))


def test_support_across_three_grids():
    from stereopatch.core.geometry import cell_box
    from workbench.diagnostics.support import compare_support

    pols = {f"{g[0]}x{g[1]}": tiny_policy("act", grid=g, seed=i) for i, g in enumerate([(2, 4), (4, 8), (6, 12)])}
    obs = _obs(5)
    box = cell_box(1, 2, (64, 128), (2, 4))  # one cell of the coarsest grid
    res = compare_support(pols, obs, box, k=2.0, ring=1)
    assert [r.label for r in res] == list(pols)
    assert [round(r.footprint.rho, 6) for r in res] == [1.0, 4.0, 9.0]
    for r in res:
        assert r.response.shape == r.footprint.grid and r.k == 2.0 and r.ring == 1
        assert 0 <= r.n_eff <= r.footprint.cells.sum()


def _eta_policy():
    import dataclasses

    from diag_toys import tiny_policy_config

    from stereopatch.model.policy import build_policy

    cfg = tiny_policy_config("dp")
    return build_policy(dataclasses.replace(cfg, dp=dataclasses.replace(cfg.dp, ddim_eta=0.5)), seed=0)


@pytest.mark.parametrize("which", ["act", "dp", "dp_eta"])
def test_swaps_do_not_depend_on_batch_limits(which, act, dp):
    """Auto-pairing's shape (a group of frames, every lower -> higher pair, shared bases), evaluated
    with every batch limit: the predictions of each row are the same, noise slicing included (DP with
    ddim_eta > 0 carries per-step noise with the rows on its second axis)."""
    policy = {"act": act, "dp": dp, "dp_eta": None}[which] or _eta_policy()
    steps = None if which == "act" else 2
    group = [_obs(50 + i, height=0.02 * i) for i in range(4)]
    pairs = [SwapPair(group[a], group[b]) for a in range(4) for b in range(a + 1, 4)]
    pred, nfn = predict_fn(policy, steps), noise_fn(policy, steps)
    tol = 1e-5 if which == "act" else 1e-3  # DP: see test_swaps_batched_equal_loop_and_self_swap_is_zero
    ref = swap_deltas(pred, pairs, noise_fn=nfn, seed=4)
    for chunk in (1, 2, 5):
        for a, b in zip(swap_deltas(pred, pairs, noise_fn=nfn, seed=4, chunk_pairs=chunk), ref):
            assert abs(a.d_depth - b.d_depth) < tol and abs(a.d_rgb - b.d_rgb) < tol
    for a, b in zip(swap_deltas_loop(pred, pairs, noise_fn=nfn, seed=4), ref):
        assert abs(a.d_depth - b.d_depth) < tol and abs(a.d_rgb - b.d_rgb) < tol
    rows = [(group[0], group[1], group[0]), (group[1], group[0], group[0]), (group[2], group[2], group[3])]
    nz = nfn(len(rows), 0)
    big = pred.swaps(rows, nz)
    small = pred.swaps(rows, nz, max_batch=1)
    np.testing.assert_allclose(small[0], big[0], atol=tol)
    np.testing.assert_allclose(small[1], big[1], atol=tol)
    # each row is the plain prediction of the observation it stands for
    obs = [b.replace(rgb=r.rgb, rgb_right=r.rgb_right, depth=d.depth) for r, d, b in rows]
    np.testing.assert_allclose(pred(obs, nz)[0], big[0], atol=tol)
    with pytest.raises(ValueError, match="max_batch must be at least 1"):
        pred.swaps(rows, nz, max_batch=0)


def test_swap_rows_of_different_image_sizes_are_refused(act):
    pred = predict_fn(act)
    a, b = _obs(1), make_obs(np.random.default_rng(2), H=32, W=64)
    with pytest.raises(ValueError, match="RGB images of different sizes"):
        pred.swaps([(a, a, a), (b, b, b)], None)
