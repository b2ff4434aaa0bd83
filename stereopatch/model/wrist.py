"""Trainable wrist-camera encoder: a small CNN giving a few local visual tokens ``T_wrist``.

``(B, h, w, 3) uint8`` wrist images are resized to ``WristConfig.image_size``, ImageNet-normalised,
passed through stride-2 conv layers (GroupNorm + ReLU) with ``channels`` widths, average-pooled to a
``sqrt(tokens) x sqrt(tokens)`` grid and projected to the head's token width: ``(B, N_w, D)``.
Unlike the top-view encoders it is trained end to end with the head (paper section III-D).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from stereopatch.core.config import WristConfig
from stereopatch.encoders.base import rgb_normalized
from stereopatch.core.types import ShapeError


def _groups(ch: int) -> int:
    for g in (8, 4, 2):
        if ch % g == 0:
            return g
    return 1


class WristEncoder(nn.Module):
    """Wrist image ``(B, h, w, 3)`` uint8 -> tokens ``(B, N_w, out_dim)``."""

    def __init__(self, cfg: WristConfig, out_dim: int):
        super().__init__()
        side = math.isqrt(int(cfg.tokens))
        if side * side != cfg.tokens or side < 1:
            raise ValueError(f"WristConfig.tokens must be a perfect square (1, 4, 9, ...), got {cfg.tokens}")
        if not cfg.channels:
            raise ValueError("WristConfig.channels must name at least one conv layer")
        self.cfg = cfg
        self.side = side
        self.n_tokens = side * side
        self.out_dim = out_dim
        layers: list[nn.Module] = []
        c_in = 3
        for c in cfg.channels:
            layers += [nn.Conv2d(c_in, c, kernel_size=3, stride=2, padding=1), nn.GroupNorm(_groups(c), c), nn.ReLU()]
            c_in = c
        self.convs = nn.Sequential(*layers)
        self.proj = nn.Linear(c_in, out_dim)

    def forward(self, wrist: torch.Tensor) -> torch.Tensor:
        if wrist.ndim != 4 or wrist.shape[-1] != 3:
            raise ShapeError(f"wrist images must be (B, h, w, 3), got {tuple(wrist.shape)}")
        x = rgb_normalized(wrist, tuple(self.cfg.image_size))  # (B, 3, h, w)
        f = self.convs(x)  # (B, C, h', w')
        f = F.adaptive_avg_pool2d(f, (self.side, self.side))  # (B, C, s, s)
        return self.proj(f.flatten(2).transpose(1, 2))  # (B, N_w, out_dim)
