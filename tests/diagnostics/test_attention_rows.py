"""The frame analysis's attention computed when read (workbench/diagnostics/attention_rows.py): the
fused forward that keeps each block's queries and keys equals the capture path (actions, tokens,
every attention weight, maps, statistics, points) within 1e-5, on ACT, on DP with a static history,
with peaked attention and random bias tables; a frame's rows are computed without the whole
weights; the head's bfloat16 option changes the actions within its bound and nothing else; the frame forward calls the kernels
of one plain inference (the perception's projections on the policy's linear backend too)."""

import numpy as np
import pytest
import torch
from diag_toys import make_obs, tiny_policy

from workbench.diagnostics.attention import AttentionBundle
from workbench.diagnostics.attention_rows import RowAttention
from workbench.diagnostics.engine import analyze_frame, frame_attention
from workbench.diagnostics.stereopatch_paths import stereopatch_analyze

TOL = 1e-5


def _peaked(policy):
    """Sharpen the retrieval (queries x 100) and give the bias tables random values, so that the
    weights are far from uniform and a wrong offset or scale would show. On the nets inference uses:
    DP's EMA shadow, whose live weights then differ (a path that read the live nets would fail)."""
    g = torch.Generator().manual_seed(7)
    with torch.no_grad():
        for blk in policy._nets(None).perception.fusion.blocks:
            blk.w_q.weight.mul_(100.0)
            blk.b_row.copy_(torch.randn(blk.b_row.shape, generator=g) * 6.0)
            blk.b_col.copy_(torch.randn(blk.b_col.shape, generator=g) * 6.0)
    return policy.eval()


@pytest.fixture(scope="module")
def act():
    return _peaked(tiny_policy("act"))


@pytest.fixture(scope="module")
def dp():
    return _peaked(tiny_policy("dp", n_obs_steps=2))


def _obs(seed):
    return make_obs(np.random.default_rng(seed), H=64, W=128)


def _same_attention(new: AttentionBundle, old: AttentionBundle, patches) -> None:
    assert (new.blocks, new.heads, new.grid) == (old.blocks, old.heads, old.grid)
    for r, c in patches:
        np.testing.assert_allclose(new.maps(r, c), old.maps(r, c), rtol=0, atol=TOL)
        np.testing.assert_allclose(new.bias_map(r, c), old.bias_map(r, c), rtol=0, atol=0)
        for hn, ho in zip(new.head_stats(r, c), old.head_stats(r, c)):
            assert hn.peak_cell == ho.peak_cell or abs(hn.peak_weight - ho.peak_weight) < TOL
            for k in ("entropy", "mean_distance", "self_mass", "neighbourhood_mass", "peak_weight"):
                # weights within 1e-5; the mean distance (up to 9 cells here) within 1e-5 of its size
                assert getattr(hn, k) == pytest.approx(getattr(ho, k), rel=TOL, abs=TOL)
        pn, po = new.points(r, c, block=1), old.points(r, c, block=1)
        np.testing.assert_array_equal(pn.cells, po.cells)
        np.testing.assert_allclose(pn.weights, po.weights, rtol=0, atol=TOL)
        np.testing.assert_allclose(pn.points, po.points, rtol=0, atol=0)


@pytest.mark.parametrize("head", ["act", "dp"])
@pytest.mark.parametrize("saliency", [False, True])
def test_rows_path_equals_the_capture_path(head, saliency, act, dp):
    policy = act if head == "act" else dp
    obs = _obs(11)
    noise = policy.sample_noise(1, seed=2)
    old = stereopatch_analyze(policy, obs, noise=noise, saliency=saliency, rows=False)
    new = stereopatch_analyze(policy, obs, noise=noise, saliency=saliency)
    assert isinstance(new.attention, RowAttention) and not isinstance(old.attention, RowAttention)
    assert new.trace is None and old.trace is not None
    np.testing.assert_allclose(new.actions, old.actions, rtol=0, atol=TOL)
    np.testing.assert_allclose(new.actions_normalized, old.actions_normalized, rtol=0, atol=TOL)
    assert old.attention.alpha.max() > 0.3  # peaked: a wrong scale or bias offset would not pass below
    _same_attention(new.attention, old.attention, [(0, 0), (1, 6), (3, 7), (2, 3)])
    assert not new.attention.computed  # the rows above were computed alone
    np.testing.assert_allclose(new.attention.alpha, old.attention.alpha, rtol=0, atol=TOL)
    assert new.attention.computed and new.attention.alpha.shape == old.attention.alpha.shape
    np.testing.assert_allclose(new.attention.alpha.sum(-1), 1.0, atol=1e-5)
    for k, v in old.attention.statistics().items():
        if k != "peak":
            np.testing.assert_allclose(new.attention.statistics()[k], v, rtol=TOL, atol=TOL)
    if saliency:
        np.testing.assert_allclose(new.saliency.perception, old.saliency.perception, rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(new.saliency.wrist, old.saliency.wrist, rtol=1e-4, atol=1e-6)
    # the public entry points take the rows path and agree with the policy's own capture
    att = frame_attention(policy, obs)
    out = policy.infer(obs, capture=True, noise=None if noise is None else noise[0], history=[])
    for l, a in enumerate(out.trace.alpha):
        np.testing.assert_allclose(att.maps(1, 6)[l].reshape(att.heads, -1), a[0, :, 1 * 8 + 6].numpy(), atol=TOL)
    np.testing.assert_allclose(analyze_frame(policy, obs, noise=noise, saliency=False).actions, out.actions,
                               rtol=0, atol=TOL)


def test_rows_after_the_whole_weights_are_its_rows(act):
    a = stereopatch_analyze(act, _obs(12), saliency=False).attention
    first = a.rows(13).copy()
    full = a.alpha
    np.testing.assert_array_equal(a.rows(13), full[:, :, 13])
    np.testing.assert_allclose(first, full[:, :, 13], rtol=0, atol=TOL)
    for p in range(20):  # only the last few patches' rows are kept
        a._full = None
        a.rows(p)
    assert len(a._rows) == RowAttention.ROWS_KEPT
    with pytest.raises(IndexError, match="outside the 4x8 patch grid"):
        a.maps(4, 0)


def test_control_variant_keeps_its_capture_path():
    pol = tiny_policy("act", variant="late_concat").eval()
    obs = _obs(13)
    a = stereopatch_analyze(pol, obs, saliency=False)
    b = stereopatch_analyze(pol, obs, saliency=False, rows=False)
    assert a.attention is None and b.attention is None
    np.testing.assert_array_equal(a.actions, b.actions)


def test_head_bfloat16_option_bounds_the_actions_and_keeps_the_attention(act):
    obs = _obs(14)
    ref = stereopatch_analyze(act, obs, saliency=False)
    try:
        act.set_head_precision("bfloat16")
        low = stereopatch_analyze(act, obs, saliency=False)
        full = stereopatch_analyze(act, obs, saliency=True)  # the saliency's pass stays float32
    finally:
        act.set_head_precision("float32")
    assert low.actions.dtype == np.float32
    rel = np.linalg.norm(low.actions_normalized - ref.actions_normalized) / np.linalg.norm(ref.actions_normalized)
    assert rel < 0.03  # the option's tested bound (tests/policy/test_act_fast.py)
    np.testing.assert_array_equal(low.attention.rows(5), ref.attention.rows(5))
    np.testing.assert_allclose(full.actions, ref.actions, rtol=0, atol=TOL)


KERNELS = ("aten::addmm", "aten::mm", "aten::bmm", "aten::linear", "mkldnn::_linear_pointwise", "aten::_softmax",
           "aten::scaled_dot_product_attention", "aten::convolution")


def _kernel_calls(fn) -> dict[str, int]:
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    return {e.key: e.count for e in prof.key_averages() if e.key in KERNELS}


@pytest.mark.parametrize("backend", ["aten", "onednn"])
def test_frame_forward_runs_the_kernels_of_one_plain_inference(backend):
    """The viewer's frame forward (``analyze_frame`` without saliency, the rows path) calls the same
    matrix products, linear kernels, softmaxes and attention kernels as one plain inference of the
    policy's pieces (``features``, ``perception_tokens``, ``wrist_tokens``, ``actions_from_tokens``):
    nothing run twice, no weights captured, and every linear layer, the perception's projections
    included, on the policy's linear backend (on ``onednn`` none falls back to ``addmm``)."""
    from stereopatch.core.linear import onednn_available

    if backend == "onednn" and not onednn_available():
        pytest.skip("this torch has no oneDNN")
    pol = tiny_policy("act").eval()
    pol.set_linear_backend(backend)
    obs = _obs(5)

    def plain():
        with torch.inference_mode():
            t, _ = pol.to_tensors(obs)
            T, _ = pol.perception_tokens(pol.features(t["rgb"], t["depth"]))
            pol.actions_from_tokens(T, pol.wrist_tokens(t["wrist"]), t["state"])

    def frame():
        a = analyze_frame(pol, obs, saliency=False)
        assert isinstance(a.attention, RowAttention) and not a.attention.computed

    for fn in (plain, frame):  # warm: the oneDNN weights are packed on the first call
        fn()
    want, got = _kernel_calls(plain), _kernel_calls(frame)
    assert want and got == want
    if backend == "onednn":
        assert want.get("mkldnn::_linear_pointwise", 0) > 0
