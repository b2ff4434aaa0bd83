"""Saliency and swap definitions on tiny stand-ins (no trained policy needed)."""

import math

import numpy as np
import pytest
import torch

from workbench.diagnostics.saliency import normalize_map, saliency_from_tokens, token_saliency, upsample
from workbench.diagnostics.swaps import SwapPair, summarize, swap_deltas, swap_deltas_loop, swapped

from diag_toys import ToyImagePolicy, make_obs


def _objective(model, T, W):
    with torch.no_grad():
        return 0.5 * float((model(T, W) ** 2).sum())


def test_saliency_equals_finite_difference_gradient(tiny_token_model):
    g = torch.Generator().manual_seed(1)
    T = torch.randn(2, 8, 4, generator=g, dtype=torch.float64)
    W = torch.randn(2, 4, 3, generator=g, dtype=torch.float64)
    s_T, s_W, obj, A = token_saliency(tiny_token_model, T, W)
    assert s_T.shape == (2, 8) and s_W.shape == (2, 4)
    eps = 1e-6
    for b in range(2):
        f = lambda T_, W_: _objective(tiny_token_model, T_[b:b + 1], W_[b:b + 1])  # noqa: E731
        assert obj[b] == pytest.approx(f(T, W))
        for X, s, is_T in ((T, s_T, True), (W, s_W, False)):
            for i in range(X.shape[1]):
                total = 0.0
                for c in range(X.shape[2]):  # full central-difference gradient, one coordinate at a time
                    Xp, Xm = X.clone(), X.clone()
                    Xp[b, i, c] += eps
                    Xm[b, i, c] -= eps
                    fp = f(Xp, W) if is_T else f(T, Xp)
                    fm = f(Xm, W) if is_T else f(T, Xm)
                    total += abs(float(X[b, i, c]) * (fp - fm) / (2 * eps))
                assert s[b, i] == pytest.approx(total, rel=1e-5, abs=1e-9)


def test_saliency_maps_reshape_and_upsample(tiny_token_model):
    T = torch.randn(1, 8, 4, dtype=torch.float64)
    W = torch.randn(1, 4, 3, dtype=torch.float64)
    (sal,) = saliency_from_tokens(tiny_token_model, T, W, grid=(2, 4), image_hw=(8, 16))
    s_T, _, _, _ = token_saliency(tiny_token_model, T, W)
    np.testing.assert_allclose(sal.map.ravel(), s_T[0])
    near = upsample(sal.map, (8, 16), "nearest")
    for r in range(2):
        for c in range(4):
            assert np.allclose(near[r * 4:(r + 1) * 4, c * 4:(c + 1) * 4], sal.map[r, c], rtol=1e-6)
    flat = upsample(np.full((2, 4), 3.0), (8, 16), "bilinear")
    np.testing.assert_allclose(flat, 3.0, rtol=1e-6)
    ov = sal.overlay()
    assert ov.shape == (1, 8, 16) and ov.max() == pytest.approx(1.0) and ov.min() >= 0
    assert normalize_map(np.zeros((2, 2))).max() == 0
    assert sal.wrist_map().shape == (2, 2)
    d = sal.to_dict()
    assert d["grid"] == [2, 4] and np.max(d["perception_normalized"]) == pytest.approx(1.0)


def _pairs(rng, n):
    return [SwapPair(base=make_obs(rng, height=0.0), donor=make_obs(rng, height=0.05 * (i + 1)), label=str(i))
            for i in range(n)]


def test_swap_with_itself_gives_zero_deltas(rng):
    pol = ToyImagePolicy()
    o = make_obs(rng)
    res = swap_deltas(pol.predict, [SwapPair(o, o)], noise_fn=pol.noise)
    assert res[0].d_depth == 0.0 and res[0].d_rgb == 0.0 and math.isnan(res[0].ratio)


def test_swapped_inputs_keep_wrist_and_state(rng):
    p = _pairs(rng, 1)[0]
    b, dz, di = swapped(p)
    assert dz.depth is p.donor.depth and dz.rgb is p.base.rgb
    assert di.rgb is p.donor.rgb and di.depth is p.base.depth
    for o in (dz, di):
        assert o.wrist is p.base.wrist and o.state is p.base.state and o.camera is p.base.camera


def test_deltas_match_definition_and_batched_equals_loop(rng):
    pol = ToyImagePolicy()
    pairs = _pairs(rng, 7)
    batched = swap_deltas(pol.predict, pairs, noise_fn=pol.noise, seed=3, chunk_pairs=3)
    loop = swap_deltas_loop(pol.predict, pairs, noise_fn=pol.noise, seed=3)
    for a, b in zip(batched, loop):
        assert abs(a.d_depth - b.d_depth) < 1e-5 and abs(a.d_rgb - b.d_rgb) < 1e-5
    # by hand for pair 2, k = 10 of 12 actions, normalised units, shared noise
    nz = pol.noise(7, 3)[2:3]
    p = pairs[2]
    A0 = pol.predict([p.base], nz)[0][0, :10]
    Az = pol.predict([p.base.replace(depth=p.donor.depth)], nz)[0][0, :10]
    Ai = pol.predict([p.base.replace(rgb=p.donor.rgb)], nz)[0][0, :10]
    assert batched[2].d_depth == pytest.approx(np.sqrt(np.mean((Az - A0) ** 2)))
    assert batched[2].d_rgb == pytest.approx(np.sqrt(np.mean((Ai - A0) ** 2)))
    assert batched[2].ratio == pytest.approx(batched[2].d_depth / batched[2].d_rgb)
    raw = swap_deltas(pol.predict, pairs[2:3], noise_fn=pol.noise, units="raw")
    assert raw[0].d_depth == pytest.approx(2 * batched[2].d_depth)  # raw = 2 * normalised + 1


def test_summary_medians_and_seeded_bootstrap(rng):
    pol = ToyImagePolicy()
    res = swap_deltas(pol.predict, _pairs(rng, 9), noise_fn=pol.noise)
    s = summarize(res, seed=5)
    assert s.pairs == 9
    assert s.d_depth_median == pytest.approx(np.median([r.d_depth for r in res]))
    assert s.ratio_median == pytest.approx(np.median([r.ratio for r in res]))
    lo, hi = s.ratio_ci95
    assert lo <= s.ratio_median <= hi
    assert summarize(res, seed=5).ratio_ci95 == s.ratio_ci95
    d = s.to_dict()
    assert set(d) >= {"pairs", "d_depth_median", "d_rgb_median", "ratio_median", "ratio_ci95"}


def test_shared_base_is_evaluated_once_with_its_own_noise(rng):
    pol = ToyImagePolicy()
    base_a, base_b = make_obs(rng), make_obs(rng)
    donors = [make_obs(rng, height=0.02 * (i + 1)) for i in range(3)]
    pairs = [SwapPair(base_a, d) for d in donors] + [SwapPair(base_b, donors[0])]
    rows = []

    def counting(obs, noise):
        rows.append(len(obs))
        return pol.predict(obs, noise)

    batched = swap_deltas(counting, pairs, noise_fn=pol.noise, seed=1)
    assert rows == [2 + 3 * 2 + 2]  # two bases, two swapped rows per pair
    loop = swap_deltas_loop(pol.predict, pairs, noise_fn=pol.noise, seed=1)
    for a, b in zip(batched, loop):
        assert abs(a.d_depth - b.d_depth) < 1e-9 and abs(a.d_rgb - b.d_rgb) < 1e-9
    # base_a's pairs use draw 0, base_b's pair draw 1: by hand for the last pair
    nz = pol.noise(2, 1)[1:2]
    A0 = pol.predict([base_b], nz)[0][0, :10]
    Az = pol.predict([base_b.replace(depth=donors[0].depth)], nz)[0][0, :10]
    assert batched[3].d_depth == pytest.approx(np.sqrt(np.mean((Az - A0) ** 2)))
