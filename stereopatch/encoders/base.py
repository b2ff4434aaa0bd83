"""The encoder protocol shared by every frozen encoder family.

An encoder is built for one patch grid ``(H_p, W_p)``. It knows its native patch size, its output
width, the input size that yields the grid (``grid * patch``), how to preprocess raw observations
(resize, normalise; depth invalid pixels handled), and its forward maps the preprocessed input to
``(B, H_p * W_p, C)`` patch tokens in row-major order with every prefix token (CLS, registers)
removed. Encoders are frozen: no parameter requires grad and the module stays in eval mode even when
a parent calls ``train()`` (DINOv3's RoPE jitters coordinates in train mode).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..types import ShapeError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class FrozenEncoder(nn.Module):
    """Base class: subclasses set ``modality``, ``patch``, ``out_dim``, ``n_prefix`` and implement
    ``preprocess`` and ``encode``."""

    modality: str = "rgb"  # "rgb" or "depth"
    patch: int = 16
    out_dim: int = 0
    n_prefix: int = 0  # prefix tokens the underlying model emits before the patch tokens
    in_channels: int = 3  # channels of the preprocessed input

    def __init__(self, grid: tuple[int, int]):
        super().__init__()
        if len(grid) != 2 or min(grid) <= 0:
            raise ValueError(f"grid must be (H_p, W_p) with positive entries, got {grid}")
        self.grid = (int(grid[0]), int(grid[1]))

    # -- lattice ---------------------------------------------------------------------------------
    @property
    def n_tokens(self) -> int:
        return self.grid[0] * self.grid[1]

    def input_size(self) -> tuple[int, int]:
        """``(h, w)`` of the preprocessed input that yields ``self.grid`` at this patch size."""
        return self.grid[0] * self.patch, self.grid[1] * self.patch

    def check_input(self, x: torch.Tensor) -> None:
        h, w = self.input_size()
        if x.ndim != 4 or x.shape[1] != self.in_channels or tuple(x.shape[-2:]) != (h, w):
            raise ShapeError(
                f"{type(self).__name__}: expected preprocessed input (B, {self.in_channels}, {h}, {w}) "
                f"for grid {self.grid[0]}x{self.grid[1]} at patch {self.patch}, got {tuple(x.shape)}")

    def check_output(self, tokens: torch.Tensor) -> torch.Tensor:
        if tokens.ndim != 3 or tokens.shape[1] != self.n_tokens:
            raise ShapeError(f"{type(self).__name__}: produced {tuple(tokens.shape)}, expected "
                             f"(B, {self.n_tokens}, {self.out_dim})")
        return tokens

    # -- frozen ----------------------------------------------------------------------------------
    def freeze(self) -> "FrozenEncoder":
        for p in self.parameters():
            p.requires_grad_(False)
        return super().train(False)

    def train(self, mode: bool = True) -> "FrozenEncoder":  # noqa: ARG002 - always eval
        return super().train(False)

    # -- to implement ----------------------------------------------------------------------------
    def preprocess(self, x: torch.Tensor) -> torch.Tensor:
        """Raw batch -> ``(B, in_channels, h, w)`` float input. RGB: ``(B, H, W, 3)`` uint8;
        depth: ``(B, H, W)`` float metres with 0 / non-finite = invalid."""
        raise NotImplementedError

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Preprocessed input -> ``(B, N_p, out_dim)`` patch tokens, prefix tokens removed."""
        raise NotImplementedError

    micro_batch: int = 8  # images per preprocess + encode pass (see forward)

    def forward(self, raw: torch.Tensor) -> torch.Tensor:
        """Raw observations ``(B, ...)`` -> tokens ``(B, N_p, C)``. Large batches run in slices of
        ``micro_batch`` images: the per-image work of these encoders gains nothing from more images at
        once, while full-resolution intermediates of many images fall out of the CPU caches
        (measured: a batch of 32 compact encodings costs up to 2x more per image than slices of 8)."""
        if raw.shape[0] > self.micro_batch > 0:
            return torch.cat([self(raw[s:s + self.micro_batch]) for s in range(0, raw.shape[0], self.micro_batch)])
        x = self.preprocess(raw)
        self.check_input(x)
        with torch.no_grad():
            return self.check_output(self.encode(x))


# ----------------------------------------------------------------------------------------------
# shared preprocessing utilities


def rgb_to_float(rgb: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """``(B, H, W, 3)`` uint8 (or float in [0, 1]) -> ``(B, 3, h, w)`` float in [0, 1], resized
    bilinearly (antialiased) to ``size = (h, w)``."""
    if rgb.ndim != 4 or rgb.shape[-1] != 3:
        raise ShapeError(f"rgb batch must be (B, H, W, 3), got {tuple(rgb.shape)}")
    x = rgb.permute(0, 3, 1, 2).float()
    if rgb.dtype == torch.uint8:
        x = x / 255.0
    if tuple(x.shape[-2:]) != tuple(size):
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=True)
    return x


def imagenet_normalize(x: torch.Tensor) -> torch.Tensor:
    """ImageNet mean/std normalisation of ``(B, 3, h, w)`` in [0, 1] (no torchvision needed)."""
    mean = torch.tensor(IMAGENET_MEAN, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    return (x - mean) / std


def rgb_normalized(rgb: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """``imagenet_normalize(rgb_to_float(rgb, size))`` in one pass where no resize is needed:
    ``(B, H, W, 3)`` uint8 -> ``(B, 3, h, w)`` float, ``(x / 255 - mean) / std`` computed as one
    multiply-add per pixel on the channel-last input (equal to the two-step form up to float rounding)."""
    if rgb.ndim != 4 or rgb.shape[-1] != 3:
        raise ShapeError(f"rgb batch must be (B, H, W, 3), got {tuple(rgb.shape)}")
    if rgb.dtype != torch.uint8 or tuple(rgb.shape[1:3]) != tuple(size):
        return imagenet_normalize(rgb_to_float(rgb, size))
    std = torch.tensor(IMAGENET_STD, dtype=torch.float32, device=rgb.device)
    mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float32, device=rgb.device)
    x = torch.addcmul(-mean / std, rgb.to(torch.float32), 1.0 / (255.0 * std))  # (B, H, W, 3)
    return x.permute(0, 3, 1, 2)


def lower_nanmedian(x: torch.Tensor) -> torch.Tensor:
    """Per-row median of the non-NaN entries of ``x (B, n)``, the lower middle value when their count
    is even, NaN for a row without any: exactly ``torch.nanmedian(x, dim=1).values``. On the CPU it
    uses a linear-time partial sort (numpy), several times faster than torch's sort-based kernel."""
    if x.ndim != 2:
        raise ShapeError(f"lower_nanmedian expects (B, n), got {tuple(x.shape)}")
    if x.device.type != "cpu" or x.requires_grad or x.dtype not in (torch.float32, torch.float64):
        return torch.nanmedian(x, dim=1).values
    a = x.detach().numpy()
    out = np.full(a.shape[0], np.nan, dtype=a.dtype)
    for i, row in enumerate(a):
        v = row[~np.isnan(row)]
        if v.size:
            k = (v.size - 1) // 2
            out[i] = np.partition(v, k)[k]
    return torch.from_numpy(out)


def depth_valid_mask(depth: torch.Tensor) -> torch.Tensor:
    """Float mask of finite, strictly positive depth."""
    return (torch.isfinite(depth) & (depth > 0)).to(torch.float32)


def resize_depth(depth: torch.Tensor, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Resize ``(B, H, W)`` metric depth to ``size`` averaging only valid pixels.

    Returns ``depth (B, h, w)`` with invalid cells set to 0, and the valid mask ``(B, h, w)`` (1 where
    at least half of the source area was valid).
    """
    if depth.ndim != 3:
        raise ShapeError(f"depth batch must be (B, H, W), got {tuple(depth.shape)}")
    m = depth_valid_mask(depth)
    z = torch.where(m > 0, depth.float(), torch.zeros((), dtype=torch.float32))
    if tuple(z.shape[-2:]) == tuple(size):
        return z, m
    zs = F.interpolate((z * m)[:, None], size=size, mode="area" if z.shape[-1] >= size[1] else "bilinear")[:, 0]
    ms = F.interpolate(m[:, None], size=size, mode="area" if z.shape[-1] >= size[1] else "bilinear")[:, 0]
    out = torch.where(ms > 1e-6, zs / ms.clamp_min(1e-6), torch.zeros_like(zs))
    valid = (ms >= 0.5).float()
    return out * valid, valid
