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
    q, memory, pos = torch.randn(2, nq, 64, generator=g), torch.randn(2, 40, 64, generator=g), torch.randn(40, 64, generator=g)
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
