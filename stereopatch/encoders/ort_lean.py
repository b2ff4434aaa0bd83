"""The lean export graph of the ``ort-int8-lean`` encoder precision (``stereopatch.encoders.ort``).

``LeanViT(enc)`` re-expresses ``enc``'s ViT (DeFM / DINOv2 blocks, or the transformers DINOv3 model) at
its one patch grid as a module built for export: the same arithmetic as the network's own forward
(equal up to float rounding; ``tests/encoders/test_ort_lean.py``), laid out so that the exported graph
has fewer and larger kernels:

- each attention's query, key and value are three projections of their own (the DeFM / DINOv2 fused
  ``qkv`` weight cut in three) and the SwiGLU's two input halves two (``w12`` cut in two), so no
  ``Split`` copies the projections' outputs apart;
- DINOv3's rotary position embedding is one ``com.microsoft.RotaryEmbedding`` node per query and key
  (``_Rotary``: its cos / sin table of the grid held as a constant, the prefix tokens at angle 0)
  instead of the slices, negation, concatenations and products of its torch form;
- each attention calls ``scaled_dot_product_attention`` on ``(B, heads, N, d)`` views, which the
  export turns into one fused ``com.microsoft.MultiHeadAttention`` node (``ort._mha_symbolic``).

The per-output-channel int8 weights of a cut weight are those of the whole one, and the activations
are quantised per tensor as before, so quantised, the lean graph computes what ``ort-int8-all`` computes
up to float rounding; what changes is the time (docs/fidelity.md, Encoder precision options). The
layer scales stay products of their own: folded into the weights before them, the int8 weights round
differently from ``ort-int8-all``'s (measured: larger errors on the pretrained DINOv2, whose scales are
signed).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

LEAN_VERSION = 1  # bump when LeanViT changes what its exported graph computes (part of the cached graphs' digest)


class _Rotary(torch.autograd.Function):
    """Non-interleaved rotary embedding of ``x (B, N, heads * d)``: per head, ``(x1, x2)`` (the two halves)
    -> ``(x1 cos - x2 sin, x2 cos + x1 sin)`` with ``cos``, ``sin`` of shape ``(N, d / 2)`` per token;
    exported as one ``com.microsoft.RotaryEmbedding`` node (positions ``pos (1, N)`` into the tables)."""

    @staticmethod
    def forward(ctx, x, pos, cos, sin, heads):  # noqa: ARG004 - pos is the graph's index into the tables
        B, N, D = x.shape
        t = x.reshape(B, N, heads, D // heads)
        h = t.shape[-1] // 2
        x1, x2 = t[..., :h], t[..., h:]
        c, s = cos[:, None, :], sin[:, None, :]
        return torch.cat([x1 * c - x2 * s, x2 * c + x1 * s], dim=-1).reshape(B, N, D)

    @staticmethod
    def symbolic(g, x, pos, cos, sin, heads):
        out = g.op("com.microsoft::RotaryEmbedding", x, pos, cos, sin, num_heads_i=int(heads), interleaved_i=0)
        out.setType(x.type())  # the same shape and type as its input
        return out


def _linear(w: torch.Tensor, b: torch.Tensor | None) -> nn.Linear:
    """An ``nn.Linear`` holding copies of ``w``, ``b`` (module weights export as initializers, which
    the dynamic quantisation needs)."""
    lin = nn.Linear(w.shape[1], w.shape[0], bias=b is not None)
    with torch.no_grad():
        lin.weight.copy_(w)
        if b is not None:
            lin.bias.copy_(b)
    return lin.requires_grad_(False)


class _LeanBlock(nn.Module):
    """One pre-norm transformer block as plain tensors: ``x + attn(norm1 x)``, ``x + mlp(norm2 x)``."""

    def __init__(self, norm1: nn.LayerNorm, norm2: nn.LayerNorm, heads: int, qkv: list, proj: tuple,
                 mlp_in: list, mlp_out: tuple, act: str, act_fn: Any = None, rope: tuple | None = None):
        super().__init__()
        self.norm1, self.norm2, self.heads, self.act, self.act_fn = norm1, norm2, int(heads), act, act_fn
        self.qkv = nn.ModuleList(_linear(w, b) for w, b in qkv)
        self.proj = _linear(*proj[:2])
        self.register_buffer("ls1", proj[2].clone())
        self.register_buffer("ls2", mlp_out[2].clone())
        self.mlp_in = nn.ModuleList(_linear(w, b) for w, b in mlp_in)
        self.mlp_out = _linear(*mlp_out[:2])
        self.has_rope = rope is not None
        if rope is not None:  # (pos, cos, sin)
            for name, t in zip(("pos", "cos", "sin"), rope):
                self.register_buffer(name, t)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, N, D = x.shape
        y = self.norm1(x)
        q, k, v = (lin(y) for lin in self.qkv)
        if self.has_rope:
            q = _Rotary.apply(q, self.pos, self.cos, self.sin, self.heads)
            k = _Rotary.apply(k, self.pos, self.cos, self.sin, self.heads)
        dh = D // self.heads
        q, k, v = (t.reshape(B, N, self.heads, dh).transpose(1, 2) for t in (q, k, v))
        a = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(B, N, D)
        x = x + self.proj(a) * self.ls1
        y = self.norm2(x)
        if self.act == "swiglu":
            h = F.silu(self.mlp_in[0](y)) * self.mlp_in[1](y)
        else:
            h = self.act_fn(self.mlp_in[0](y))
        return x + self.mlp_out(h) * self.ls2


def _scaled(lin: nn.Linear, gamma: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """``lin`` followed by a layer scale: weight, bias and the scale (kept a product of its own: folded into
    the weight, the int8 weights round otherwise than ``ort-int8-all``'s, measured larger errors on the
    pretrained DINOv2, whose scales are signed)."""
    return lin.weight, lin.bias, gamma.detach().float()


def _cut(lin: nn.Linear, parts: int) -> list[tuple[torch.Tensor, torch.Tensor | None]]:
    ws = lin.weight.chunk(parts, dim=0)
    bs = lin.bias.chunk(parts, dim=0) if lin.bias is not None else (None,) * parts
    return list(zip(ws, bs))


def _timm_blocks(vit: nn.Module) -> list[_LeanBlock]:
    out = []
    for blk in vit.blocks:
        mlp = blk.mlp
        if hasattr(mlp, "w12"):
            mlp_in, mlp_out, act = _cut(mlp.w12, 2), _scaled(mlp.w3, blk.ls2.gamma), "swiglu"
        else:
            mlp_in, mlp_out, act = [(mlp.fc1.weight, mlp.fc1.bias)], _scaled(mlp.fc2, blk.ls2.gamma), "gelu"
        out.append(_LeanBlock(blk.norm1, blk.norm2, blk.attn.heads, _cut(blk.attn.qkv, 3),
                              _scaled(blk.attn.proj, blk.ls1.gamma), mlp_in, mlp_out, act,
                              act_fn=F.gelu))
    return out


def _dinov3_blocks(model: nn.Module, rope: tuple) -> list[_LeanBlock]:
    out = []
    for layer in model.model.layer:
        at, mlp = layer.attention, layer.mlp
        if hasattr(mlp, "gate_proj"):
            raise ValueError("the lean export does not cover DINOv3's gated MLP (the ViT-S/16 has none)")
        out.append(_LeanBlock(layer.norm1, layer.norm2, at.num_heads,
                              [(p.weight, p.bias) for p in (at.q_proj, at.k_proj, at.v_proj)],
                              _scaled(at.o_proj, layer.layer_scale1.lambda1), [(mlp.up_proj.weight, mlp.up_proj.bias)],
                              _scaled(mlp.down_proj, layer.layer_scale2.lambda1), "act", act_fn=mlp.act_fn, rope=rope))
    return out


class LeanViT(nn.Module):
    """``enc``'s ViT at ``enc.grid`` for export: ``(B, 3, h, w)`` -> ``(B, prefix + N_p, D)``, the tokens of
    the network's own forward (eval mode) up to float rounding (module docstring)."""

    def __init__(self, enc: Any):
        super().__init__()
        m = enc.model
        self.dinov3 = not hasattr(m, "position_table")
        with torch.no_grad():
            if self.dinov3:
                e = m.embeddings
                self.embed, self.norm = e.patch_embeddings, m.norm
                prefix = torch.cat([e.cls_token, e.register_tokens], dim=1)
                h, w = enc.input_size()
                cos, sin = m.rotary_emb(torch.zeros(1, enc.in_channels, h, w))  # (N_p, d), halves equal
                half, n_pre = cos.shape[-1] // 2, prefix.shape[1]
                cos = torch.cat([torch.ones(n_pre, half), cos[:, :half].float()])  # prefix tokens: angle 0
                sin = torch.cat([torch.zeros(n_pre, half), sin[:, :half].float()])
                pos = torch.arange(cos.shape[0], dtype=torch.int64)[None]
                pos_table = None
                blocks = _dinov3_blocks(m, (pos, cos.contiguous(), sin.contiguous()))
            else:
                self.embed, self.norm = getattr(m.patch_embed, "proj", m.patch_embed), m.norm
                prefix, pos_table = m.cls_token, m.position_table(*enc.grid)
                blocks = _timm_blocks(m)
        self.register_buffer("prefix", prefix.detach().clone())
        self.pos = None if pos_table is None else nn.Buffer(pos_table.detach().clone())
        self.blocks = nn.ModuleList(blocks)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        t = self.embed(x).flatten(2).transpose(1, 2)
        t = torch.cat([self.prefix.expand(x.shape[0], -1, -1), t], dim=1)
        if self.pos is not None:
            t = t + self.pos
        for blk in self.blocks:
            t = blk(t)
        return self.norm(t)


__all__ = ["LEAN_VERSION", "LeanViT"]
