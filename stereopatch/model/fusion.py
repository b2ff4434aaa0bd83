"""StereoPatch fusion: asymmetric blocks that retrieve depth evidence into RGB-indexed tokens.

Block l (paper section III-C; docs/model.md):

    Rbar = SA_R(R; P)          Dbar = SA_D(D; P)            (pre-norm self-attention, residual)
    q = W_Q LN(Rbar + P)       k = W_K (Dbar + P)           v = W_V Dbar
    alpha = softmax_j(q k^T / sqrt(d) + B)                  B[p, j] = b_row[y_j - y_p] + b_col[x_j - x_p]
    Rtilde = Rbar + W_O g      R_next = Rtilde + FFN(LN(Rtilde))          D_next = Dbar

The bias tables are learned, one pair per block, shared across heads; softmax is global over all
N_p depth tokens; depth is never updated by RGB. Two paths compute the same function: the fast path
uses fused ``scaled_dot_product_attention`` with the additive bias; the capture path computes the
softmax explicitly and returns the attention weights (no hooks). At inference (eval mode, autograd
off) the bias is built once per version of its tables and the capture path adds it in the score
product (``baddbmm``) and takes the softmax in place; training and gradients keep the plain formulas.

Linear backend (``StereoPatchFusion.set_linear_backend``, ``Policy.set_fusion_backend``): ``aten``
(the default, ``F.linear``) or ``onednn``, every linear layer of the blocks on oneDNN kernels with
its weight reordered once per weight version (``stereopatch.core.linear``), at inference only (eval
mode, autograd off, float32 on the CPU, no autocast), and the self-attentions' two products too
(``stereopatch.core.linear.attention``; the retrieval keeps the fused kernel, as fast at width 32
with a bias); equal to ``aten`` within float rounding.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from stereopatch.core.config import FusionConfig
from stereopatch.core.linear import attention, check_backend, dense, folded, stamp, use_onednn


def grid_encoding(grid: tuple[int, int], dim: int) -> torch.Tensor:
    """Fixed 2-D sinusoidal grid encoding ``P (N_p, dim)``: half the channels encode the row, half
    the column, each with geometric frequencies (row-major token order)."""
    H_p, W_p = grid
    if dim % 4:
        raise ValueError(f"grid encoding needs a width divisible by 4, got {dim}")
    q = dim // 4
    freqs = 1.0 / (100.0 ** (torch.arange(q, dtype=torch.float32) / q))  # (q,)
    rows, cols = torch.meshgrid(torch.arange(H_p, dtype=torch.float32), torch.arange(W_p, dtype=torch.float32),
                                indexing="ij")
    r = rows.reshape(-1, 1) * freqs  # (N_p, q)
    c = cols.reshape(-1, 1) * freqs
    return torch.cat([r.sin(), r.cos(), c.sin(), c.cos()], dim=1)  # (N_p, dim)


def offset_index(n: int) -> torch.Tensor:
    """``(n, n)`` indices into a bias table of ``2 n - 1`` entries: ``[a, b] = b - a + n - 1``."""
    ar = torch.arange(n)
    return ar[None, :] - ar[:, None] + n - 1


def relative_offsets(grid: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Index tensors ``(N_p, N_p)`` into the bias tables: ``dy + H_p - 1`` and ``dx + W_p - 1`` with
    ``dy = y_j - y_p``, ``dx = x_j - x_p`` for query (RGB) p and key (depth) j."""
    H_p, W_p = grid
    y = torch.arange(H_p).repeat_interleave(W_p)  # (N_p,)
    x = torch.arange(W_p).repeat(H_p)
    return offset_index(H_p)[y[:, None], y[None, :]], offset_index(W_p)[x[:, None], x[None, :]]


class SelfAttention(nn.Module):
    """Pre-norm multi-head self-attention with the grid encoding added to queries and keys, residual."""

    linear_backend = "aten"  # StereoPatchFusion.set_linear_backend

    def __init__(self, dim: int, heads: int, dropout: float = 0.0):
        super().__init__()
        self.heads = heads
        self.norm = nn.LayerNorm(dim)
        self.qk = nn.Linear(dim, 2 * dim)
        self.v = nn.Linear(dim, dim)
        self.out = nn.Linear(dim, dim)
        self.dropout = dropout

    def forward(self, x: torch.Tensor, P: torch.Tensor) -> torch.Tensor:  # (B, N, C) -> (B, N, C)
        B, N, C = x.shape
        h = self.norm(x)
        on = use_onednn(self.linear_backend, x, self.training)
        q, k = dense(h + P, self.qk, on).chunk(2, dim=-1)
        v = dense(h, self.v, on)
        q, k, v = (t.view(B, N, self.heads, C // self.heads).transpose(1, 2) for t in (q, k, v))
        if on:  # both products on oneDNN too, heads merged on the way out
            return x + dense(attention(q, k, v, (C // self.heads) ** -0.5), self.out, True)
        o = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
        return x + dense(o.transpose(1, 2).reshape(B, N, C), self.out, on)


class FusionBlock(nn.Module):
    """One asymmetric StereoPatch block (see module docstring)."""

    linear_backend = "aten"  # StereoPatchFusion.set_linear_backend

    def __init__(self, dim: int, heads: int, grid: tuple[int, int], ffn_mult: int = 2, dropout: float = 0.0,
                 bias_init_slope: float = 0.0):
        super().__init__()
        if dim % heads:
            raise ValueError(f"fusion width {dim} is not divisible by {heads} heads")
        self.dim, self.heads, self.grid = dim, heads, grid
        self.sa_r = SelfAttention(dim, heads, dropout)
        self.sa_d = SelfAttention(dim, heads, dropout)
        self.norm_q = nn.LayerNorm(dim)
        self.w_q = nn.Linear(dim, dim)
        self.w_k = nn.Linear(dim, dim)
        self.w_v = nn.Linear(dim, dim)
        self.w_o = nn.Linear(dim, dim)
        self.norm_ffn = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn_mult * dim), nn.GELU(), nn.Linear(ffn_mult * dim, dim))
        H_p, W_p = grid
        # zeros (the paper), or a locality prior -slope * |offset| (FusionConfig.bias_init_slope)
        self.b_row = nn.Parameter(-float(bias_init_slope) * torch.arange(1 - H_p, H_p, dtype=torch.float32).abs())
        self.b_col = nn.Parameter(-float(bias_init_slope) * torch.arange(1 - W_p, W_p, dtype=torch.float32).abs())
        self.register_buffer("idx_row", offset_index(H_p), persistent=False)  # (H_p, H_p): [y_p, y_j]
        self.register_buffer("idx_col", offset_index(W_p), persistent=False)  # (W_p, W_p): [x_p, x_j]
        self.dropout = dropout

    def bias(self) -> torch.Tensor:
        """The additive relative-position bias ``B (N_p, N_p)``, ``B[p, j] = b_row[y_j - y_p] +
        b_col[x_j - x_p]``: the (H_p, H_p) row table and (W_p, W_p) column table are gathered and
        broadcast-added on the (H_p, W_p, H_p, W_p) grid (the same sums as gathering over all N_p^2
        pairs with :func:`relative_offsets`, without N_p^2-sized index buffers)."""
        if not (self.training or torch.is_grad_enabled()):  # inference: once per version of the tables
            return folded(self).get("bias", stamp(self.b_row, self.b_col), lambda: (self._bias(),))[0]
        return self._bias()

    def _bias(self) -> torch.Tensor:
        H_p, W_p = self.grid
        rows = self.b_row[self.idx_row]  # (H_p, H_p): [y_p, y_j]
        cols = self.b_col[self.idx_col]  # (W_p, W_p): [x_p, x_j]
        return (rows[:, None, :, None] + cols[None, :, None, :]).reshape(H_p * W_p, H_p * W_p)

    # The block splits into a depth-only part, an RGB-only part and the retrieval that joins them;
    # ``forward`` chains the three, and ``StereoPatchFusion.forward_indexed`` runs the single-modality
    # parts once per distinct input when many rows share RGB or depth fields (input swaps).
    def depth_stream(self, D: torch.Tensor, P: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Depth-only part: ``D (B, N_p, C)`` -> ``(D_next = Dbar, k, v)``, ``k, v (B, heads, N_p, d)``."""
        B, N, C = D.shape
        h = self.heads
        Dbar = self.sa_d(D, P)
        on = use_onednn(self.linear_backend, D, self.training)
        k = dense(Dbar + P, self.w_k, on).view(B, N, h, C // h).transpose(1, 2)
        v = dense(Dbar, self.w_v, on).view(B, N, h, C // h).transpose(1, 2)
        return Dbar, k, v

    def query(self, Rbar: torch.Tensor, P: torch.Tensor) -> torch.Tensor:
        """Retrieval queries ``q (B, heads, N_p, d)`` from the self-attended RGB field ``Rbar``."""
        B, N, C = Rbar.shape
        on = use_onednn(self.linear_backend, Rbar, self.training)
        return dense(self.norm_q(Rbar + P), self.w_q, on).view(B, N, self.heads, C // self.heads).transpose(1, 2)

    def retrieve(self, Rbar: torch.Tensor, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, capture: bool = False):
        """Cross-attention from RGB queries to depth keys/values, then the residual FFN:
        ``(R_next (B, N_p, C), alpha (B, heads, N_p, N_p) or None)``."""
        B, N, C = Rbar.shape
        bias = self.bias()  # (N, N), shared across heads and batch
        alpha = None
        if capture and not (self.training or torch.is_grad_enabled() or torch.is_autocast_enabled(q.device.type)):
            # inference: no pass over the scores beyond the product that adds the bias and the softmax
            h = self.heads
            qs = q.reshape(B * h, N, C // h) * (1.0 / math.sqrt(C // h))
            alpha = torch.baddbmm(bias, qs, k.reshape(B * h, N, C // h).transpose(1, 2))  # (B h, N, N)
            torch._softmax(alpha, -1, False, out=alpha)
            g = torch.bmm(alpha, v.reshape(B * h, N, C // h)).view(B, h, N, C // h)
            alpha = alpha.view(B, h, N, N)
        elif capture:
            scores = q @ k.transpose(-2, -1) / math.sqrt(C // self.heads) + bias  # (B, h, N, N)
            alpha = scores.softmax(dim=-1)
            g = alpha @ v
        else:
            g = F.scaled_dot_product_attention(q, k, v, attn_mask=bias.to(q.dtype),
                                               dropout_p=self.dropout if self.training else 0.0)
        g = g.transpose(1, 2).reshape(B, N, C)
        if not use_onednn(self.linear_backend, g, self.training):
            Rt = Rbar + self.w_o(g)
            return Rt + self.ffn(self.norm_ffn(Rt)), alpha
        Rt = Rbar + dense(g, self.w_o, True)
        return Rt + dense(self.ffn[1](dense(self.norm_ffn(Rt), self.ffn[0], True)), self.ffn[2], True), alpha

    def forward(self, R: torch.Tensor, D: torch.Tensor, P: torch.Tensor, capture: bool = False):
        """``R, D (B, N_p, C)`` -> ``(R_next, D_next, alpha)``; alpha ``(B, heads, N_p, N_p)`` only when
        ``capture`` (else None)."""
        Rbar = self.sa_r(R, P)
        Dbar, k, v = self.depth_stream(D, P)
        R_next, alpha = self.retrieve(Rbar, self.query(Rbar, P), k, v, capture=capture)
        return R_next, Dbar, alpha


class StereoPatchFusion(nn.Module):
    """``blocks`` FusionBlocks on one grid. Input: projected fields ``R0, D0 (B, N_p, C)``;
    output ``T_sp = R^L (B, N_p, C)`` plus, when captured, per-block attention and bias tables."""

    def __init__(self, cfg: FusionConfig, grid: tuple[int, int]):
        super().__init__()
        self.grid = grid
        self.register_buffer("P", grid_encoding(grid, cfg.width), persistent=False)
        self.blocks = nn.ModuleList(
            FusionBlock(cfg.width, cfg.heads, grid, cfg.ffn_mult, cfg.dropout, cfg.bias_init_slope)
            for _ in range(cfg.blocks))

    @property
    def linear_backend(self) -> str:
        """``aten`` or ``onednn``: the blocks' linear layers at inference (:meth:`set_linear_backend`)."""
        return self.blocks[0].linear_backend if len(self.blocks) else "aten"

    def set_linear_backend(self, backend: str) -> "StereoPatchFusion":
        """Every block's linear layers (self-attention projections, retrieval projections, FFN) at
        inference: ``aten`` (the default: ``F.linear``) or ``onednn`` (oneDNN kernels on weights
        reordered once per weight version; only in eval mode with autograd off, float32 on the CPU,
        outside autocast; the capture path too). Training and gradients (saliency) always keep
        ``F.linear``."""
        check_backend(backend, "fusion")
        for m in self.modules():
            if isinstance(m, (FusionBlock, SelfAttention)):
                m.linear_backend = backend
        return self

    def forward(self, R0: torch.Tensor, D0: torch.Tensor, capture: bool = False):
        """Returns ``(T_sp (B, N_p, C), extras)`` where extras has lists ``alpha``, ``b_row``, ``b_col``
        (empty lists on the fast path)."""
        N = self.grid[0] * self.grid[1]
        if R0.shape[1] != N or D0.shape[1] != N:
            raise ValueError(f"fusion on a {self.grid[0]}x{self.grid[1]} grid expects {N} tokens per field, "
                             f"got RGB {tuple(R0.shape)} and depth {tuple(D0.shape)}")
        R, D = R0, D0
        alphas, b_rows, b_cols = [], [], []
        for blk in self.blocks:
            R, D, alpha = blk(R, D, self.P, capture=capture)
            if capture:
                alphas.append(alpha.detach())
                b_rows.append(blk.b_row.detach().clone())
                b_cols.append(blk.b_col.detach().clone())
        return R, {"alpha": alphas, "b_row": b_rows, "b_col": b_cols}

    def forward_indexed(self, R0: torch.Tensor, D0: torch.Tensor, rgb_index: torch.Tensor,
                        depth_index: torch.Tensor) -> torch.Tensor:
        """Fast-path ``T_sp`` of the rows ``(R0[rgb_index[b]], D0[depth_index[b]])``, b = 0..B-1.

        ``R0 (U_r, N_p, C)`` and ``D0 (U_d, N_p, C)`` hold distinct fields; the result ``(B, N_p, C)``
        equals ``forward(R0[rgb_index], D0[depth_index])[0]`` up to float rounding. Work that depends on
        one modality only runs once per distinct field: the whole depth stream (depth is never updated
        by RGB) with its keys and values, and the first block's RGB self-attention and queries (the
        RGB field has not seen depth yet). Only the retrievals and what follows them run per row.
        """
        N = self.grid[0] * self.grid[1]
        if R0.shape[1] != N or D0.shape[1] != N:
            raise ValueError(f"fusion on a {self.grid[0]}x{self.grid[1]} grid expects {N} tokens per field, "
                             f"got RGB {tuple(R0.shape)} and depth {tuple(D0.shape)}")
        rgb_index = torch.as_tensor(rgb_index, dtype=torch.long, device=R0.device)
        depth_index = torch.as_tensor(depth_index, dtype=torch.long, device=D0.device)
        if rgb_index.ndim != 1 or rgb_index.shape != depth_index.shape:
            raise ValueError(f"rgb_index and depth_index must be 1-D and of one length, got "
                             f"{tuple(rgb_index.shape)} and {tuple(depth_index.shape)}")
        for name, idx, n in (("rgb_index", rgb_index, R0.shape[0]), ("depth_index", depth_index, D0.shape[0])):
            if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= n):
                raise IndexError(f"{name} must lie in [0, {n}), got values in [{int(idx.min())}, {int(idx.max())}]")
        B = rgb_index.shape[0]

        def rows(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:  # x[index], without a copy when it is x
            if x.shape[0] == B and bool((index == torch.arange(B, device=index.device)).all()):
                return x
            return x[index]

        R, D = R0, D0
        for l, blk in enumerate(self.blocks):
            Dbar, k, v = blk.depth_stream(D, self.P)
            if l == 0:  # the RGB field is still RGB-only: self-attend and query once per distinct image
                Rbar_u = blk.sa_r(R, self.P)
                Rbar, q = rows(Rbar_u, rgb_index), rows(blk.query(Rbar_u, self.P), rgb_index)
            else:
                Rbar = blk.sa_r(R, self.P)
                q = blk.query(Rbar, self.P)
            R, _ = blk.retrieve(Rbar, q, rows(k, depth_index), rows(v, depth_index))
            D = Dbar
        return R
