"""Compact stand-in encoders: fixed random convolutional patch stems built from a seed.

They are the offline default: no weights to download, a few milliseconds per image on a 2-core CPU,
and the same token layout as the real encoders (one token per patch cell, row-major, no prefix).
Random frozen attention layers mix local content away while a fixed random conv stem with a
nonlinearity and total stride = patch keeps it (docs/model.md, encoders), so these are conv stems.
The weights are deterministic in ``seed`` and are saved with a checkpoint anyway, so a checkpoint
never depends on torch's random number generator staying the same across versions.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from ..config import EncoderConfig
from .base import FrozenEncoder, lower_nanmedian, resize_depth, rgb_constants, rgb_normalized


def _strides(patch: int, layers: int) -> list[int]:
    """Split the total stride ``patch`` into ``layers`` factors (largest first), e.g. 16/3 -> 4, 2, 2."""
    if patch < 1 or layers < 1:
        raise ValueError(f"patch and layers must be positive, got patch={patch}, layers={layers}")
    factors: list[int] = []
    n = patch
    for p in (2, 3, 5, 7):
        while n % p == 0:
            factors.append(p)
            n //= p
    if n > 1:
        factors.append(n)
    factors = factors or [1]
    while len(factors) > layers:  # merge the two smallest
        factors.sort()
        factors = [factors[0] * factors[1]] + factors[2:]
    while len(factors) < layers:
        factors.append(1)
    return sorted(factors, reverse=True)


class ConvStem(nn.Module):
    """``layers`` conv layers (kernel s + 2, padding 1, stride s) with GELU; total stride = patch."""

    def __init__(self, in_ch: int, width: int, patch: int, layers: int, seed: int):
        super().__init__()
        strides = _strides(patch, layers)
        chans = [in_ch] + [max(16, width // 2 ** (layers - 1 - i)) for i in range(layers - 1)] + [width]
        g = torch.Generator().manual_seed(int(seed))
        convs = []
        for i, s in enumerate(strides):
            k = s + 2 if s > 1 else 3
            conv = nn.Conv2d(chans[i], chans[i + 1], kernel_size=k, stride=s, padding=1)
            fan_in = chans[i] * k * k
            with torch.no_grad():
                conv.weight.copy_(torch.randn(conv.weight.shape, generator=g) * math.sqrt(2.0 / fan_in))
                conv.bias.copy_(torch.randn(conv.bias.shape, generator=g) * 0.1)
            convs.append(conv)
        self.convs = nn.ModuleList(convs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, c, h, w) -> (B, C, H_p, W_p)
        for i, conv in enumerate(self.convs):
            x = conv(x)
            if i < len(self.convs) - 1:
                x = F.gelu(x)
        return x


class _CompactBase(FrozenEncoder):
    def __init__(self, cfg: EncoderConfig, grid: tuple[int, int], in_ch: int):
        super().__init__(grid)
        self.cfg = cfg
        self.patch = int(cfg.patch)
        self.out_dim = int(cfg.width)
        self.in_channels = in_ch
        self.stem = ConvStem(in_ch, cfg.width, cfg.patch, cfg.layers, cfg.seed)
        self.freeze()

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        f = self.stem(x)  # (B, C, H_p, W_p)
        if tuple(f.shape[-2:]) != self.grid:
            raise RuntimeError(f"compact stem produced {tuple(f.shape[-2:])}, expected {self.grid}")
        f = f.flatten(2).transpose(1, 2)  # (B, N_p, C)
        # per-token standardisation keeps the frozen features on a fixed scale for the projections
        return F.layer_norm(f, (f.shape[-1],))


class CompactRGBEncoder(_CompactBase):
    """Seeded conv stem over ImageNet-normalised RGB."""

    modality = "rgb"

    def __init__(self, cfg: EncoderConfig, grid: tuple[int, int]):
        super().__init__(cfg, grid, in_ch=3)

    def preprocess(self, x: torch.Tensor) -> torch.Tensor:
        return rgb_normalized(x, self.input_size())

    def _preprocess_constants(self) -> dict:
        return rgb_constants()


class CompactDepthEncoder(_CompactBase):
    """Seeded conv stem over two depth channels: normalised metric depth and the validity mask.

    ``depth_norm="table"``: height above the per-image median depth (the table, which fills most of a
    top view) in units of ``depth_scale`` metres, clipped to [-10, 10]; ``"range"``: ``depth_range``
    mapped linearly to [-1, 1]. Invalid pixels (0, NaN, inf) become 0 with mask 0, so they can never
    produce NaN tokens.
    """

    modality = "depth"

    def __init__(self, cfg: EncoderConfig, grid: tuple[int, int]):
        super().__init__(cfg, grid, in_ch=2)

    def _preprocess_constants(self) -> dict:
        c = self.cfg
        return {"depth_norm": c.depth_norm, "depth_scale": float(c.depth_scale), "depth_range": list(c.depth_range),
                "clip": [-10.0, 10.0] if c.depth_norm == "table" else [-1.5, 1.5], "resize": "valid-area"}

    def preprocess(self, x: torch.Tensor) -> torch.Tensor:
        z, m = resize_depth(x, self.input_size())  # (B, h, w) each
        if self.cfg.depth_norm == "table":
            zs = torch.where(m > 0, z, torch.full_like(z, float("nan")))
            ref = lower_nanmedian(zs.flatten(1))  # (B,)
            ref = torch.nan_to_num(ref, nan=0.0)
            rel = (ref[:, None, None] - z) / float(self.cfg.depth_scale)
            rel = rel.clamp(-10.0, 10.0)
        else:
            lo, hi = self.cfg.depth_range
            rel = ((z - lo) / (hi - lo) * 2.0 - 1.0).clamp(-1.5, 1.5)
        rel = rel * m
        return torch.stack([rel, m * 2.0 - 1.0], dim=1)  # (B, 2, h, w)
