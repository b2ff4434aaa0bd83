"""The paper's perception controls: same encoders, grid and output interface as StereoPatch.

Each control maps the projected fields to observation tokens ``(B, N_out, C)``:

- ``appearance``  R0 only (no depth)
- ``geometry``    D0 only (no RGB)
- ``rgbd``        a learned patch embedding of stacked raw RGB + normalised depth (no pretrained
                  features at all; its frozen part is a fixed resize + patchify, see RawRGBDPatches)
- ``late_concat`` R0 and D0 as separate tokens (2 N_p) with a learned modality embedding
- ``patch_mlp``   T_p = MLP([R0_p ; D0_p]), no cross-modal attention
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from stereopatch.encoders.base import lower_nanmedian, resize_depth, rgb_normalized


class AppearanceOnly(nn.Module):
    def forward(self, R0: torch.Tensor, D0: torch.Tensor | None) -> torch.Tensor:  # (B, N, C)
        return R0


class GeometryOnly(nn.Module):
    def forward(self, R0: torch.Tensor | None, D0: torch.Tensor) -> torch.Tensor:  # (B, N, C)
        return D0


class LateConcat(nn.Module):
    """``[R0 + m_R ; D0 + m_D]`` -> ``(B, 2 N_p, C)``: both fields reach the head as separate tokens."""

    def __init__(self, dim: int):
        super().__init__()
        self.modality = nn.Parameter(torch.zeros(2, dim))
        nn.init.normal_(self.modality, std=0.02)

    def forward(self, R0: torch.Tensor, D0: torch.Tensor) -> torch.Tensor:
        return torch.cat([R0 + self.modality[0], D0 + self.modality[1]], dim=1)


class PatchMLP(nn.Module):
    """Per-cell fusion without cross-modal attention: ``MLP([R0_p ; D0_p]) (B, N_p, C)``."""

    def __init__(self, dim: int, hidden_mult: int = 2):
        super().__init__()
        self.mlp = nn.Sequential(nn.LayerNorm(2 * dim), nn.Linear(2 * dim, hidden_mult * dim), nn.GELU(),
                                 nn.Linear(hidden_mult * dim, dim))

    def forward(self, R0: torch.Tensor, D0: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat([R0, D0], dim=-1))


class RawRGBDPatches(nn.Module):
    """The frozen, parameter-free part of the raw RGB-D control: resize RGB (ImageNet-normalised)
    and table-relative depth (+ validity mask) to ``grid * cell`` pixels and cut them into one
    ``cell x cell x 5`` patch per grid cell -> ``(B, N_p, 5 * cell^2)``."""

    def __init__(self, grid: tuple[int, int], cell: int = 4, depth_scale: float = 0.05):
        super().__init__()
        self.grid, self.cell, self.depth_scale = grid, cell, depth_scale
        self.out_dim = 5 * cell * cell

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        H_p, W_p = self.grid
        size = (H_p * self.cell, W_p * self.cell)
        x = rgb_normalized(rgb, size)  # (B, 3, h, w)
        z, m = resize_depth(depth, size)  # (B, h, w)
        zs = torch.where(m > 0, z, torch.full_like(z, float("nan")))
        ref = torch.nan_to_num(lower_nanmedian(zs.flatten(1)), nan=0.0)
        rel = ((ref[:, None, None] - z) / self.depth_scale).clamp(-10, 10) * m
        stacked = torch.cat([x, rel[:, None], (m * 2 - 1)[:, None]], dim=1)  # (B, 5, h, w)
        patches = F.unfold(stacked, kernel_size=self.cell, stride=self.cell)  # (B, 5*c*c, N_p)
        return patches.transpose(1, 2)


class RawRGBDEmbed(nn.Module):
    """Learned patch embedding of the raw RGB-D patches: ``(B, N_p, 5 c^2) -> (B, N_p, C)``."""

    def __init__(self, in_dim: int, dim: int):
        super().__init__()
        self.embed = nn.Sequential(nn.Linear(in_dim, dim), nn.GELU(), nn.Linear(dim, dim))

    def forward(self, raw: torch.Tensor) -> torch.Tensor:
        return self.embed(raw)
