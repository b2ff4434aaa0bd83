"""ACT head (Zhao et al. 2023, "Action Chunking with Transformers"): a CVAE over action chunks.

Training: a CVAE encoder (transformer over ``[CLS, e(s_t), e(a_1) .. e(a_H)]`` with a fixed sinusoidal
position table) gives ``q(z | s, A) = N(mu, diag(exp(logvar)))``; ``z`` is sampled by
reparameterisation. Inference: ``z = 0`` (the prior mean), so the head is deterministic.

Both: a transformer encoder over ``[proj(z) ; O_t]`` and a transformer decoder with one learned
query per chunk step cross-attending to the encoder memory; the actions are a linear read-out of
the *last* decoder layer (after a final LayerNorm). Every decoder layer contributes: the original
implementation kept the decoder's per-layer outputs and read only the first, which silently left
the other layers unused; here the layers are chained and the last one's output is the read-out.

Layers follow DETR (post-norm, ReLU FFN, positional embeddings added to queries and keys in every
attention layer, never to values). Loss: ``L1(A_hat, A) + kl_weight * KL(q(z|s,A) || N(0, I))``,
KL summed over latent dimensions and averaged over the batch; L1 averaged over valid steps.
All inputs and outputs are in normalised units (see ``stereopatch.core.normalize``).

Inference fast path (``ACTHead.predict`` with autograd off and the head in eval mode; equal to the
plain path up to float rounding, tested at 1e-5): each attention's projections run as one matmul on
weights concatenated once per weight version (``_Folded``), the positional terms of queries and keys
(``W_q pos``, ``W_k pos``: constant per weights) are projected once, and the first decoder layer,
whose input is all zeros, starts from its constants: its self-attention's values are all ``b_v``,
so the layer's state after that sub-layer is ``LN(W_o b_v + b_o)`` on every query and its
cross-attention queries ``W_q (that + query_pos) + b_q`` are fixed too. Nothing is cached while the
weights train: every cache entry is keyed by the tensors' identity and in-place version counters, so
an optimiser step or ``load_state_dict`` invalidates it, and by the autocast state it was computed
under (``Policy.set_head_precision``: constants folded in bfloat16 are other numbers, and another
dtype, than the float32 ones), so each precision keeps its own entry and switching back and forth
never mixes them. ``set_linear_backend("onednn")`` (opt-in; ``Policy.set_head_backend``) runs the fast
path's linear layers on oneDNN kernels with each weight reordered into oneDNN's blocked layout once
per weight version (the same stamps), float32 on the CPU only; equal to the plain path within 1e-5.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from stereopatch.core.config import ACTConfig
from stereopatch.core.linear import LINEAR_BACKENDS, check_backend, onednn_available  # noqa: F401 - re-exported
from stereopatch.core.linear import Folded as _Folded, dense as _dense, folded as _folded  # noqa: F401
from stereopatch.core.linear import attention as _attention, packed as _packed, stamp as _stamp


def sinusoid_table(n: int, d: int) -> torch.Tensor:
    """The fixed 1-D sinusoidal position table ``(n, d)`` of "Attention is all you need"."""
    pos = torch.arange(n, dtype=torch.float32)[:, None]
    i = torch.arange(d, dtype=torch.float32)[None]
    angle = pos / torch.pow(10000.0, 2 * torch.div(i, 2, rounding_mode="floor") / d)
    return torch.where(i.long() % 2 == 0, torch.sin(angle), torch.cos(angle))


class Attention(nn.Module):
    """Multi-head attention on fused ``scaled_dot_product_attention``; queries/keys/values given apart."""

    def __init__(self, d: int, heads: int, dropout: float):
        super().__init__()
        if d % heads:
            raise ValueError(f"d_model {d} is not divisible by {heads} heads")
        self.heads, self.dropout = heads, dropout
        self.q, self.k, self.v, self.o = (nn.Linear(d, d) for _ in range(4))

    def forward(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                key_pad: torch.Tensor | None = None) -> torch.Tensor:
        """``q (B, Nq, d)``, ``k, v (B, Nk, d)``, ``key_pad (B, Nk)`` bool True = ignore -> ``(B, Nq, d)``."""
        B, Nq, d = q.shape
        h = self.heads

        def split(x):  # (B, N, d) -> (B, h, N, d/h)
            return x.view(B, x.shape[1], h, d // h).transpose(1, 2)

        mask = None if key_pad is None else ~key_pad[:, None, None, :]  # True = attend
        o = F.scaled_dot_product_attention(split(self.q(q)), split(self.k(k)), split(self.v(v)), attn_mask=mask,
                                           dropout_p=self.dropout if self.training else 0.0)
        return self.o(o.transpose(1, 2).reshape(B, Nq, d))

    # -- inference fast path (no autograd, eval mode): one matmul per projection group ----------
    def _heads(self, x: torch.Tensor) -> torch.Tensor:  # (B, N, d) -> (B, h, N, d/h)
        B, N, d = x.shape
        return x.view(B, N, self.heads, d // self.heads).transpose(1, 2)

    def _out(self, o: torch.Tensor, onednn: bool = False) -> torch.Tensor:
        B, h, N, dh = o.shape
        return _dense(o.transpose(1, 2).reshape(B, N, h * dh), self.o, onednn)

    def pos_terms(self, pos: torch.Tensor, which: str) -> torch.Tensor:
        """``pos @ W^T`` for ``which`` = ``qk`` (``(N, 2d)``, queries then keys) or ``k`` (``(N, d)``),
        kept per weight version and ``pos``."""
        ws = (self.q.weight, self.k.weight) if which == "qk" else (self.k.weight,)
        return _folded(self).get("pos_" + which, _stamp(pos, *ws),
                                 lambda: (pos @ torch.cat(ws).t(),))[0]

    def fused_self(self, x: torch.Tensor, pos: torch.Tensor, onednn: bool = False) -> torch.Tensor:
        """Equals ``forward(x + pos, x + pos, x)`` (no mask): ``[q; k; v] = x [W_q; W_k; W_v]^T + b``
        in one matmul, plus the cached ``pos [W_q; W_k]^T`` on queries and keys."""
        d = x.shape[-1]
        stamp = _stamp(self.q.weight, self.k.weight, self.v.weight, self.q.bias, self.k.bias, self.v.bias)
        W, b = _folded(self).get("qkv", stamp, lambda: (torch.cat([self.q.weight, self.k.weight, self.v.weight]),
                                                        torch.cat([self.q.bias, self.k.bias, self.v.bias])))
        qkv = _packed(x, self, "qkv", W, b, stamp) if onednn else F.linear(x, W, b)  # (B, N, 3d)
        qk = qkv[..., :2 * d] + self.pos_terms(pos, "qk")
        q, k, v = self._heads(qk[..., :d]), self._heads(qk[..., d:]), self._heads(qkv[..., 2 * d:])
        if onednn and x.shape[1] >= 128:  # both products on oneDNN too (the encoder's, not 10 queries'), heads merged
            return _dense(_attention(q, k, v, (d // self.heads) ** -0.5), self.o, True)
        return self._out(F.scaled_dot_product_attention(q, k, v))

    def fused_cross(self, q: torch.Tensor, memory: torch.Tensor, mem_pos: torch.Tensor,
                    onednn: bool = False) -> torch.Tensor:
        """Equals ``forward(q_in, memory + mem_pos, memory)`` given the projected queries
        ``q = W_q q_in + b_q (B, Nq, d)``: keys and values in one matmul, the cached ``mem_pos W_k^T``
        on the keys."""
        d = memory.shape[-1]
        stamp = _stamp(self.k.weight, self.v.weight, self.k.bias, self.v.bias)
        W, b = _folded(self).get("kv", stamp, lambda: (torch.cat([self.k.weight, self.v.weight]),
                                                       torch.cat([self.k.bias, self.v.bias])))
        kv = _packed(memory, self, "kv", W, b, stamp) if onednn else F.linear(memory, W, b)  # (B, Nk, 2d)
        k = kv[..., :d] + self.pos_terms(mem_pos, "k")
        o = F.scaled_dot_product_attention(self._heads(q), self._heads(k), self._heads(kv[..., d:]))
        return self._out(o, onednn)

    def input_space_cheaper(self, n_q: int, n_k: int, d: int) -> bool:
        """Whether :meth:`cross_in_input_space` does fewer multiply-adds than :meth:`fused_cross` for
        ``n_q`` queries over ``n_k`` keys of width ``d``: ``2 n_q d^2 + 2 heads n_q n_k d`` against
        ``2 n_k d^2 + 2 n_q n_k d`` (the paper's head: 10 queries, 4 heads, 806 keys of 256 channels;
        not LeRobot's 100 queries, 8 heads over 302 keys of 512)."""
        return n_q * d + self.heads * n_q * n_k < n_k * d + n_q * n_k

    def cross_in_input_space(self, q: torch.Tensor, memory: torch.Tensor, mem_keys: torch.Tensor,
                             onednn: bool = False) -> torch.Tensor:
        """Equals :meth:`fused_cross` (``mem_keys = memory + mem_pos``) without projecting the memory:
        with few queries it is cheaper to take each head's query back through ``W_k``. Head ``i``'s
        scores ``q_i (W_k,i (m + pos) + b_k,i)`` are ``(q_i W_k,i) (m + pos)`` plus ``q_i b_k,i``, the
        same for every key (softmax drops it); its output ``alpha_i (W_v,i m + b_v,i)`` is
        ``(alpha_i m) W_v,i^T + b_v,i`` (each row of ``alpha_i`` sums to 1). Per query, the memory's
        ``N_k x d x 2d`` projection becomes ``heads x N_k x d`` twice (:meth:`input_space_cheaper`)."""
        B, Nq, d = q.shape
        h, dh = self.heads, d // self.heads
        qi = torch.matmul(self._heads(q), self.k.weight.reshape(h, dh, d)).mul_(dh ** -0.5)  # (B, h, Nq, d)
        scores = torch.bmm(qi.view(B, h * Nq, d), mem_keys.transpose(1, 2))  # (B, h Nq, Nk)
        ctx = torch.bmm(scores.softmax(dim=-1), memory).view(B, h, Nq, d)  # alpha_i m
        o = torch.matmul(ctx, self.v.weight.reshape(h, dh, d).transpose(1, 2)).add_(self.v.bias.view(h, 1, dh))
        return self._out(o, onednn)



class FFN(nn.Sequential):
    def __init__(self, d: int, hidden: int, dropout: float):
        super().__init__(nn.Linear(d, hidden), nn.ReLU(), nn.Dropout(dropout), nn.Linear(hidden, d))

    def fast(self, x: torch.Tensor, onednn: bool) -> torch.Tensor:
        """``forward`` at inference (no dropout) on the chosen linear backend."""
        return _dense(_dense(x, self[0], onednn, relu=True), self[3], onednn)


class EncoderLayer(nn.Module):
    """DETR encoder layer (post-norm): self-attention with ``pos`` on queries/keys, then FFN."""

    def __init__(self, d: int, heads: int, ffn: int, dropout: float):
        super().__init__()
        self.attn = Attention(d, heads, dropout)
        self.ffn = FFN(d, ffn, dropout)
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, pos: torch.Tensor, key_pad: torch.Tensor | None = None) -> torch.Tensor:
        qk = x + pos
        x = self.norm1(x + self.drop(self.attn(qk, qk, x, key_pad)))
        return self.norm2(x + self.drop(self.ffn(x)))

    def fast(self, x: torch.Tensor, pos: torch.Tensor, onednn: bool = False) -> torch.Tensor:
        """``forward(x, pos)`` at inference (no mask, no dropout) on the fused projections."""
        x = self.norm1(x + self.attn.fused_self(x, pos, onednn))
        return self.norm2(x + self.ffn.fast(x, onednn))


class DecoderLayer(nn.Module):
    """DETR decoder layer (post-norm): query self-attention, cross-attention to memory, FFN."""

    def __init__(self, d: int, heads: int, ffn: int, dropout: float):
        super().__init__()
        self.self_attn = Attention(d, heads, dropout)
        self.cross_attn = Attention(d, heads, dropout)
        self.ffn = FFN(d, ffn, dropout)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.drop = nn.Dropout(dropout)

    def forward(self, tgt: torch.Tensor, memory: torch.Tensor, mem_pos: torch.Tensor,
                query_pos: torch.Tensor) -> torch.Tensor:
        qk = tgt + query_pos
        tgt = self.norm1(tgt + self.drop(self.self_attn(qk, qk, tgt)))
        tgt = self.norm2(tgt + self.drop(self.cross_attn(tgt + query_pos, memory + mem_pos, memory)))
        return self.norm3(tgt + self.drop(self.ffn(tgt)))

    def fast(self, tgt: torch.Tensor | None, memory: torch.Tensor, mem_pos: torch.Tensor,
             query_pos: torch.Tensor, onednn: bool = False, mem_keys: torch.Tensor | None = None) -> torch.Tensor:
        """``forward`` at inference on the fused projections; ``tgt=None`` means all zeros (the first
        layer), where everything before the cross-attention's keys is a constant of the weights.
        ``mem_keys`` (``memory + mem_pos``, float32 outside autocast): the cross-attention in the
        memory's input space (:meth:`Attention.cross_in_input_space`) instead of projecting it."""
        B = memory.shape[0]
        if tgt is None:
            sa, ca = self.self_attn, self.cross_attn
            t1, q = _folded(self).get(
                "zero_input", _stamp(query_pos, sa.v.bias, sa.o.weight, sa.o.bias, self.norm1.weight, self.norm1.bias,
                                     ca.q.weight, ca.q.bias),
                lambda: self._zero_input_constants(query_pos))
            tgt, q = t1.expand(B, -1, -1), q.expand(B, -1, -1)
        else:
            tgt = self.norm1(tgt + self.self_attn.fused_self(tgt, query_pos, onednn))
            q = _dense(tgt + query_pos, self.cross_attn.q, onednn)
        if mem_keys is not None and self.cross_attn.input_space_cheaper(q.shape[1], memory.shape[1], memory.shape[2]):
            ca = self.cross_attn.cross_in_input_space(q, memory, mem_keys, onednn)
        else:
            ca = self.cross_attn.fused_cross(q, memory, mem_pos, onednn)
        tgt = self.norm2(tgt + ca)
        return self.norm3(tgt + self.ffn.fast(tgt, onednn))

    def _zero_input_constants(self, query_pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """For an all-zero input: the state after the self-attention sub-layer, ``LN(W_o b_v + b_o)``
        on every query ``(1, n, d)``, and the cross-attention's projected queries ``(1, n, d)``."""
        n = query_pos.shape[0]
        sa = self.self_attn.o(self.self_attn.v.bias)  # the values are all b_v: any softmax averages to it
        t1 = self.norm1(sa).expand(n, -1)
        return t1[None].contiguous(), self.cross_attn.q(t1 + query_pos)[None]


class ACTHead(nn.Module):
    """ACT over ``O_t (B, N_o, d_model)`` with positional embeddings ``pos (N_o, d_model)``.

    ``forward`` returns ``(A_hat (B, chunk, A), mu, logvar)``; mu/logvar ``(B, latent)`` are None at
    inference (no actions given, z = 0).
    """

    linear_backend = "aten"  # the fast path's linear layers (set_linear_backend)

    def __init__(self, cfg: ACTConfig, state_dim: int, action_dim: int, chunk: int):
        super().__init__()
        d = cfg.d_model
        self.cfg, self.chunk, self.action_dim, self.latent_dim = cfg, chunk, action_dim, cfg.latent_dim
        # CVAE encoder q(z | s, A)
        self.cls = nn.Parameter(torch.randn(1, d) * 0.02)
        self.cvae_state = nn.Linear(state_dim, d)
        self.cvae_action = nn.Linear(action_dim, d)
        self.register_buffer("cvae_pos", sinusoid_table(chunk + 2, d), persistent=False)
        self.cvae = nn.ModuleList(EncoderLayer(d, cfg.nheads, cfg.ffn_dim, cfg.dropout) for _ in range(cfg.cvae_layers))
        self.latent_params = nn.Linear(d, 2 * cfg.latent_dim)  # -> (mu, logvar)
        # policy: encoder over [z ; O_t], decoder with one query per chunk step
        self.latent_in = nn.Linear(cfg.latent_dim, d)
        self.latent_pos = nn.Parameter(torch.randn(1, d) * 0.02)
        self.encoder = nn.ModuleList(EncoderLayer(d, cfg.nheads, cfg.ffn_dim, cfg.dropout) for _ in range(cfg.enc_layers))
        self.queries = nn.Parameter(torch.randn(chunk, d))
        self.decoder = nn.ModuleList(DecoderLayer(d, cfg.nheads, cfg.ffn_dim, cfg.dropout) for _ in range(cfg.dec_layers))
        self.dec_norm = nn.LayerNorm(d)
        self.action_out = nn.Linear(d, action_dim)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        # start the posterior at the prior (KL ~ 0), so early training is driven by reconstruction
        nn.init.normal_(self.latent_params.weight, std=0.01)

    def posterior(self, state: torch.Tensor, actions: torch.Tensor,
                  action_mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """CVAE encoder: ``state (B, S)``, ``actions (B, chunk, A)``, ``action_mask (B, chunk)`` bool
        (True = a real step) -> ``mu, logvar (B, latent)``."""
        B = state.shape[0]
        x = torch.cat([self.cls.expand(B, 1, -1), self.cvae_state(state)[:, None], self.cvae_action(actions)], dim=1)
        pad = None
        if action_mask is not None:
            pad = torch.cat([torch.zeros(B, 2, dtype=torch.bool, device=x.device), ~action_mask.bool()], dim=1)
        for layer in self.cvae:
            x = layer(x, self.cvae_pos, pad)
        mu, logvar = self.latent_params(x[:, 0]).chunk(2, dim=-1)
        return mu, logvar

    def draw_noise(self, batch_size: int, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """The training randomness of ``batch_size`` samples, ``{"eps": (B, latent)}`` (the CVAE
        reparameterisation noise), drawn on the CPU exactly as ``loss`` draws it without ``noise``."""
        return {"eps": torch.randn((batch_size, self.latent_dim), generator=generator)}

    def forward(self, O: torch.Tensor, pos: torch.Tensor, state: torch.Tensor | None = None,
                actions: torch.Tensor | None = None, action_mask: torch.Tensor | None = None,
                generator: torch.Generator | None = None, eps: torch.Tensor | None = None, fast: bool = True):
        """``(A_hat (B, chunk, A), mu, logvar)``. Without ``actions``, with autograd off and the head in
        eval mode it runs the fast path (module docstring) under ``torch.inference_mode``, unless
        ``fast=False``; otherwise the plain, differentiable layers."""
        if fast and actions is None and not (torch.is_grad_enabled() or self.training or O.requires_grad):
            with torch.inference_mode():
                A = self.predict_fast(O, pos)
            return A.clone(), None, None  # an ordinary tensor again: callers may modify it or use it under autograd
        B = O.shape[0]
        if actions is not None:
            if state is None:
                raise ValueError("ACT training needs the state for the CVAE encoder")
            mu, logvar = self.posterior(state, actions, action_mask)
            if eps is None:
                eps = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
            elif tuple(eps.shape) != tuple(mu.shape):
                raise ValueError(f"ACT noise eps must be {tuple(mu.shape)}, got {tuple(eps.shape)}")
            z = mu + torch.exp(0.5 * logvar) * eps.to(device=mu.device, dtype=mu.dtype)
        else:
            mu = logvar = None
            z = O.new_zeros(B, self.latent_dim)
        src = torch.cat([self.latent_in(z)[:, None], O], dim=1)  # (B, 1 + N_o, d)
        src_pos = torch.cat([self.latent_pos, pos], dim=0)  # (1 + N_o, d)
        for layer in self.encoder:
            src = layer(src, src_pos)
        tgt = torch.zeros(B, self.chunk, O.shape[-1], dtype=O.dtype, device=O.device)
        for layer in self.decoder:  # chained: every layer shapes the read-out
            tgt = layer(tgt, src, src_pos, self.queries)
        return self.action_out(self.dec_norm(tgt)), mu, logvar

    def set_linear_backend(self, backend: str) -> "ACTHead":
        """The inference fast path's linear layers: ``aten`` (the default: ``F.linear``, MKL on x86) or
        ``onednn`` (oneDNN kernels on weights reordered into its blocked layout once per weight
        version; float32 on the CPU only: under autocast, on a GPU or in another dtype the fast path
        keeps ``aten``). The plain path (training, autograd, ``fast=False``) is never affected."""
        self.linear_backend = check_backend(backend, "ACT")
        return self

    def predict(self, O: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """Inference, z = 0: ``(B, chunk, A)`` normalised actions (the fast path with autograd off in eval
        mode; differentiable with autograd on, for saliency)."""
        return self(O, pos)[0]

    def predict_fast(self, O: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """The inference fast path (eval mode, no autograd; ``forward`` calls it under inference mode)."""
        B = O.shape[0]
        (z_tok, src_pos) = _folded(self).get(
            "src", _stamp(self.latent_in.bias, self.latent_pos, pos),
            lambda: (self.latent_in.bias[None], torch.cat([self.latent_pos, pos], dim=0)))  # latent_in(0) = bias
        src = torch.cat([z_tok.expand(B, 1, -1).to(O.dtype), O], dim=1)  # (B, 1 + N_o, d)
        onednn = (self.linear_backend == "onednn" and O.device.type == "cpu" and O.dtype == torch.float32
                  and not torch.is_autocast_enabled("cpu"))
        for layer in self.encoder:
            src = layer.fast(src, src_pos, onednn)
        tgt = None  # all zeros: the first decoder layer starts from its constants
        # float32 (no autocast): the cross-attentions in the memory's input space, its keys' input once
        mem_keys = None if torch.is_autocast_enabled(src.device.type) else src + src_pos
        for layer in self.decoder:
            tgt = layer.fast(tgt, src, src_pos, self.queries, onednn, mem_keys)
        return _dense(self.dec_norm(tgt), self.action_out, onednn)

    def loss(self, O: torch.Tensor, pos: torch.Tensor, state: torch.Tensor, actions: torch.Tensor,
             action_mask: torch.Tensor | None = None, generator: torch.Generator | None = None,
             noise: dict[str, torch.Tensor] | None = None, valid_steps: float | None = None) -> dict[str, torch.Tensor]:
        """``{"loss", "l1", "kl"}`` for demonstrated ``actions (B, chunk, A)`` (normalised).

        ``noise``: ``draw_noise``'s draw (else drawn from ``generator``); ``valid_steps``: the number of
        real (sample, step) pairs the masked L1 is averaged over (default: this batch's), so that
        data-parallel shards of one batch average to the whole batch's loss."""
        pred, mu, logvar = self(O, pos, state, actions, action_mask, generator,
                                eps=None if noise is None else noise["eps"])
        err = (pred - actions).abs()  # (B, chunk, A)
        if action_mask is not None:
            m = action_mask.to(err.dtype)[..., None]
            n = m.sum() if valid_steps is None else torch.as_tensor(valid_steps, dtype=err.dtype, device=err.device)
            l1 = (err * m).sum() / (n * err.shape[-1]).clamp_min(1.0)
        else:
            l1 = err.mean()
        kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(-1).mean()
        return {"loss": l1 + self.cfg.kl_weight * kl, "l1": l1, "kl": kl}
