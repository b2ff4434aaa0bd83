"""The inference kernels behind the fast paths equal their plain definitions within 1e-5: oneDNN
attention (``stereopatch.core.linear.attention``) against ``scaled_dot_product_attention``, ACT's
cross-attention in the memory's input space against the projected one (and the rule that picks it),
the ACT head at the paper preset's shape on both linear backends against its plain forward, and
StereoPatch fusion's inference fast paths (cached bias, capture path, forward_indexed) against the
training path."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from policy_toys import plain_actions, tiny_act_head

from stereopatch.core.linear import attention, onednn_available

TOL = 1e-5
needs_onednn = pytest.mark.skipif(not onednn_available(), reason="this torch has no oneDNN")


@needs_onednn
@pytest.mark.parametrize("B,h,nq,nk,d,with_bias", [(1, 4, 37, 53, 32, True), (2, 2, 800, 700, 16, False),
                                                   (1, 3, 5, 9, 8, True)])
def test_onednn_attention_equals_sdpa(B, h, nq, nk, d, with_bias):
    g = torch.Generator().manual_seed(0)
    q = torch.randn(B, nq, h, d, generator=g).transpose(1, 2)  # strided views, as the fast paths pass them
    kv = torch.randn(B, nk, 2, h, d, generator=g)
    k, v = kv[:, :, 0].transpose(1, 2), kv[:, :, 1].transpose(1, 2)
    bias = torch.randn(nq, nk, generator=g) if with_bias else None
    ref = F.scaled_dot_product_attention(q, k, v, attn_mask=bias).transpose(1, 2).reshape(B, nq, h * d)
    got = attention(q, k, v, d ** -0.5, bias)
    assert got.shape == ref.shape and got.is_contiguous()
    assert float((got - ref).abs().max()) <= TOL


@pytest.mark.parametrize("nq,heads", [(10, 4), (3, 2)])
def test_cross_attention_in_input_space_equals_the_projected_one(nq, heads):
    head = tiny_act_head(d=64, heads=heads)
    attn = head.decoder[0].cross_attn
    g = torch.Generator().manual_seed(1)
    q, memory = torch.randn(2, nq, 64, generator=g), torch.randn(2, 40, 64, generator=g)
    pos = torch.randn(40, 64, generator=g)
    with torch.no_grad():
        ref = attn.fused_cross(q, memory, pos)
        got = attn.cross_in_input_space(q, memory, memory + pos)
    assert float((got - ref).abs().max()) <= TOL


def test_input_space_rule_counts_multiply_adds():
    attn = tiny_act_head(d=32, heads=4).decoder[0].cross_attn
    assert attn.input_space_cheaper(10, 806, 256)  # the paper's head: 10 queries over 806 tokens
    lerobot = tiny_act_head(d=32, heads=8).decoder[0].cross_attn
    assert not lerobot.input_space_cheaper(100, 302, 512)  # LeRobot's default: 100 queries, 8 heads


@pytest.mark.parametrize("backend", ["aten", pytest.param("onednn", marks=needs_onednn)])
def test_act_head_at_the_paper_shape_equals_the_plain_forward(backend):
    """d_model 256, 4 heads, FFN 512, 806 memory tokens, chunk 10 (two encoder / three decoder layers
    instead of 4 / 7: the same kernels, less test time)."""
    h = tiny_act_head(d=256, heads=4, ffn=512, enc=2, dec=3, chunk=10).set_linear_backend(backend)
    g = torch.Generator().manual_seed(2)
    O, pos = torch.randn(1, 805, 256, generator=g), torch.randn(805, 256, generator=g) * 0.3
    ref = plain_actions(h, O, pos)
    with torch.no_grad():
        got = h.predict(O, pos)
    assert float((got - ref).abs().max()) <= TOL


def _fusion(width=32, heads=4, grid=(4, 6), seed=0):
    from stereopatch.core.config import FusionConfig
    from stereopatch.model.fusion import StereoPatchFusion

    torch.manual_seed(seed)
    f = StereoPatchFusion(FusionConfig(width=width, heads=heads, blocks=2, ffn_mult=2), grid).eval()
    with torch.no_grad():  # non-zero biases and bias tables, as after training
        for p in f.parameters():
            if p.ndim == 1:
                p.normal_(0.0, 0.3)
    return f


def _plain_fusion(f, R, D):
    """The training path's formulas (autograd on: no cached bias, the explicit capture softmax)."""
    with torch.enable_grad():
        T, ex = f(R, D, capture=True)
    return T.detach(), [a.detach() for a in ex["alpha"]]


@pytest.mark.parametrize("backend", ["aten", pytest.param("onednn", marks=needs_onednn)])
def test_fusion_inference_paths_equal_the_plain_path(backend):
    f = _fusion().set_linear_backend(backend)
    g = torch.Generator().manual_seed(3)
    R, D = torch.randn(3, 24, 32, generator=g), torch.randn(2, 24, 32, generator=g)
    ri, di = torch.tensor([0, 2, 1, 0]), torch.tensor([1, 0, 1, 0])
    ref_T, ref_alpha = _plain_fusion(f, R[ri], D[di])
    with torch.no_grad():
        T_fast, ex_fast = f(R[ri], D[di])
        T_cap, ex_cap = f(R[ri], D[di], capture=True)
        T_idx = f.forward_indexed(R, D, ri, di)
    assert ex_fast["alpha"] == [] and len(ex_cap["alpha"]) == 2
    for T in (T_fast, T_cap, T_idx):
        assert float((T - ref_T).abs().max()) <= TOL
    for a, ref in zip(ex_cap["alpha"], ref_alpha):
        assert a.shape == ref.shape == (4, 4, 24, 24) and a.dtype == torch.float32
        assert float((a - ref).abs().max()) <= TOL


def test_fusion_cached_bias_follows_the_tables():
    f = _fusion()
    blk = f.blocks[0]
    with torch.no_grad():
        first = blk.bias()
        assert blk.bias() is first  # built once per version of the tables
        blk.b_row.add_(0.5)  # an in-place change (an optimiser step, load_state_dict)
        again = blk.bias()
    with torch.enable_grad():
        plain = blk.bias()
    assert plain.requires_grad and torch.equal(again, plain.detach())
    assert not torch.equal(first, again)


def test_fusion_capture_keeps_gradients():
    f = _fusion()
    g = torch.Generator().manual_seed(4)
    R = torch.randn(1, 24, 32, generator=g, requires_grad=True)
    T, ex = f(R, torch.randn(1, 24, 32, generator=g), capture=True)
    T.pow(2).sum().backward()
    assert R.grad is not None and float(R.grad.abs().sum()) > 0
    assert all(blk.b_row.grad is not None for blk in f.blocks)
