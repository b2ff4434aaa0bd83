"""The observation sequence both heads read: ``O_t = [T_sp ; T_wrist ; e_s(s_t)]`` (paper eq. 6).

Perception tokens are average-pooled per token group by ``token_pool`` (e.g. 10x20 -> 5x10 = 50
tokens; late concat pools its RGB and depth groups separately), projected to the head's width ``D``,
concatenated with the wrist tokens (already ``D`` wide) and the state embedding ``e_s(s_t)``. The
learned positional embeddings ``pos (N_o, D)`` (one per token position and observation step) are
kept apart: ACT adds them to queries and keys in every attention layer (as DETR/ACT do), DP adds
them once before compressing the tokens.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


def pooled_grid(grid: tuple[int, int], factor: int) -> tuple[int, int]:
    """Grid after pooling by ``factor`` (ceil division; factor 1 keeps the grid)."""
    if factor < 1:
        raise ValueError(f"token_pool must be >= 1, got {factor}")
    return math.ceil(grid[0] / factor), math.ceil(grid[1] / factor)


def pool_token_groups(T: torch.Tensor, grid: tuple[int, int], groups: int, factor: int) -> torch.Tensor:
    """``T (B, G * N_p, C)`` in row-major grid order -> ``(B, G * N_pool, C)``, each of the ``G``
    groups average-pooled by ``factor`` on its own grid."""
    if factor == 1:
        return T
    B, N, C = T.shape
    H_p, W_p = grid
    if N != groups * H_p * W_p:
        raise ValueError(f"expected {groups} x {H_p}x{W_p} = {groups * H_p * W_p} tokens, got {N}")
    x = T.reshape(B * groups, H_p, W_p, C).permute(0, 3, 1, 2)  # (B G, C, H_p, W_p)
    x = F.adaptive_avg_pool2d(x, pooled_grid(grid, factor))  # (B G, C, h, w)
    return x.flatten(2).transpose(1, 2).reshape(B, -1, C)


@dataclass(frozen=True)
class ObsLayout:
    """Where each kind of token sits in ``O_t``: per observation step, ``groups`` perception grids of
    ``grid`` (after pooling) tokens each, then ``n_wrist`` wrist tokens, then the state token."""

    n_steps: int
    groups: int
    grid: tuple[int, int]
    n_wrist: int

    @property
    def n_perception(self) -> int:
        return self.groups * self.grid[0] * self.grid[1]

    @property
    def n_step(self) -> int:
        return self.n_perception + self.n_wrist + 1


class ObservationSequence(nn.Module):
    """Builds ``O_t (B, T_o * N_step, D)`` from perception tokens, wrist tokens and normalised state;
    ``self.pos (T_o * N_step, D)`` holds their learned positional embeddings.

    N_step = groups * N_pool + N_w + 1 tokens per observation step, T_o = n_obs_steps steps.
    """

    def __init__(self, in_dim: int, grid: tuple[int, int], groups: int, pool: int, n_wrist: int,
                 state_dim: int, width: int, n_obs_steps: int = 1):
        super().__init__()
        self.grid, self.groups, self.pool = grid, groups, pool
        h, w = pooled_grid(grid, pool)
        self.n_perception = groups * h * w
        self.n_wrist = n_wrist
        self.n_step = self.n_perception + n_wrist + 1
        self.n_obs_steps = n_obs_steps
        self.n_tokens = n_obs_steps * self.n_step
        self.width = width
        self.proj = nn.Linear(in_dim, width)  # perception tokens -> D
        self.state_embed = nn.Linear(state_dim, width)  # e_s
        self.pos = nn.Parameter(torch.randn(self.n_tokens, width) * 0.02)
        self.layout = ObsLayout(n_obs_steps, groups, (h, w), n_wrist)

    def forward(self, T: torch.Tensor, W: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """``T (B, T_o, N_out, C)``, ``W (B, T_o, N_w, D)``, ``s (B, T_o, S)`` -> ``(B, T_o N_step, D)``."""
        B, T_o = T.shape[:2]
        if T_o != self.n_obs_steps:
            raise ValueError(f"expected {self.n_obs_steps} observation steps, got {T_o}")
        Tp = pool_token_groups(T.flatten(0, 1), self.grid, self.groups, self.pool)  # (B T_o, N_pool, C)
        Tp = self.proj(Tp).view(B, T_o, -1, self.width)
        e_s = self.state_embed(s)[:, :, None]  # (B, T_o, 1, D)
        return torch.cat([Tp, W, e_s], dim=2).reshape(B, T_o * self.n_step, self.width)
