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
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from stereopatch.core.config import ACTConfig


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


class FFN(nn.Sequential):
    def __init__(self, d: int, hidden: int, dropout: float):
        super().__init__(nn.Linear(d, hidden), nn.ReLU(), nn.Dropout(dropout), nn.Linear(hidden, d))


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


class ACTHead(nn.Module):
    """ACT over ``O_t (B, N_o, d_model)`` with positional embeddings ``pos (N_o, d_model)``.

    ``forward`` returns ``(A_hat (B, chunk, A), mu, logvar)``; mu/logvar ``(B, latent)`` are None at
    inference (no actions given, z = 0).
    """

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
                generator: torch.Generator | None = None, eps: torch.Tensor | None = None):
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

    def predict(self, O: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """Inference, z = 0: ``(B, chunk, A)`` normalised actions."""
        return self(O, pos)[0]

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
