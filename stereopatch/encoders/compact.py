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
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from stereopatch.core.config import EncoderConfig
from stereopatch.core.device import autocast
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


def receptive_margin(convs: Sequence[nn.Conv2d], patch: int) -> tuple[int, int]:
    """How many neighbouring cells (rows, cols) a token of a conv stem can see beyond its own cell:
    the stem's receptive field of one output position, ``[lo, hi]`` pixels around its cell
    ``[0, patch)``, rounded up to whole cells."""
    out = []
    for ax in (0, 1):
        lo, hi = 0, 0
        for conv in reversed(list(convs)):
            k, s, p = conv.kernel_size[ax], conv.stride[ax], conv.padding[ax]
            lo, hi = lo * s - p, hi * s - p + k - 1
        out.append(int(math.ceil(max(-lo, hi - (patch - 1), 0) / patch)))
    return out[0], out[1]


class _CompactBase(FrozenEncoder):
    def __init__(self, cfg: EncoderConfig, grid: tuple[int, int], in_ch: int):
        super().__init__(grid)
        self.cfg = cfg
        self.patch = int(cfg.patch)
        self.out_dim = int(cfg.width)
        self.in_channels = in_ch
        self.stem = ConvStem(in_ch, cfg.width, cfg.patch, cfg.layers, cfg.seed)
        self.margin = receptive_margin(self.stem.convs, self.patch)  # cells a token sees around its own
        self.freeze()

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        f = self.stem(x)  # (B, C, H_p, W_p)
        if tuple(f.shape[-2:]) != self.grid:
            raise RuntimeError(f"compact stem produced {tuple(f.shape[-2:])}, expected {self.grid}")
        return self._tokens(f)

    @staticmethod
    def _tokens(f: torch.Tensor) -> torch.Tensor:
        f = f.flatten(2).transpose(1, 2)  # (B, n, C)
        # per-token standardisation keeps the frozen features on a fixed scale for the projections
        return F.layer_norm(f, (f.shape[-1],))

    # -- patch-local re-encoding of edited images ------------------------------------------------
    # A token depends on the pixels of its cell and of ``margin`` neighbouring cells (the stem's
    # receptive field), and on at most one per-image statistic of the preprocessing (the depth
    # encoder's table reference). An edit that leaves the statistic unchanged therefore changes only
    # the tokens within ``margin`` cells of an edited cell, and those are computed exactly by the stem
    # on a cell-aligned crop reaching ``margin`` cells further (or to the image border, whose padding
    # the crop then shares): every position they depend on lies inside the crop.

    def _stat_state(self, parents: torch.Tensor) -> list | None:
        """Per parent image, what :meth:`_same_stat` needs; None when the preprocessing has no
        per-image statistic."""
        return None

    def _same_stat(self, state: Any, child: np.ndarray, parent: np.ndarray) -> bool:
        """Whether an edit keeps the parent's statistic; ``child`` / ``parent`` hold every pixel the
        edit changed (a box of both images)."""
        return True

    def _stat_value(self, state: Any) -> torch.Tensor | None:
        return None

    def _prep_local(self, raw: torch.Tensor, stat: torch.Tensor | None) -> torch.Tensor:
        """Preprocessing of a crop at its own size (no resize), given the image's statistic."""
        raise NotImplementedError

    def _changed_cells(self, raws: np.ndarray, parents: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """``(B, H_p, W_p)`` bool: the cells where image b differs from its parent ``parents[idx[b]]``
        (bit for bit, so that a NaN copied from the parent is no change)."""
        if raws.dtype.kind == "f":
            raws, parents = raws.view(np.dtype(f"i{raws.dtype.itemsize}")), parents.view(np.dtype(f"i{parents.dtype.itemsize}"))
        H_p, W_p = self.grid
        B, P = raws.shape[0], self.patch
        out = np.zeros((B, H_p, W_p), bool)
        for j in np.unique(idx):
            sel = np.flatnonzero(idx == j)
            diff = raws[sel] != parents[j][None]  # the parent broadcast, not copied
            rows = np.logical_or.reduce(diff.reshape(sel.size, H_p, P, -1), axis=2)  # (n, H_p, W [* 3])
            out[sel] = np.logical_or.reduce(rows.reshape(sel.size, H_p, W_p, -1), axis=3)
        return out

    def encode_edited(self, raws: torch.Tensor, parents: torch.Tensor, parent_tokens: torch.Tensor,
                      index: torch.Tensor | np.ndarray | None = None) -> torch.Tensor:
        """Patch-local :meth:`FrozenEncoder.encode_edited` (see the comment above): the images whose
        statistic changed, whose crop would cover more than half the grid, or that need a resize are
        encoded whole."""
        idx = self._parent_index(raws, parents, parent_tokens, index)
        h, w = self.input_size()
        if raws.shape[0] == 0 or tuple(raws.shape[1:3]) != (h, w):
            return self.encode_raw(raws)
        H_p, W_p = self.grid
        P = self.patch
        mr, mc = self.margin
        out = parent_tokens.to(torch.float32)[torch.as_tensor(idx, device=parent_tokens.device)].clone()
        a_np, p_np = raws.detach().cpu().numpy(), parents.detach().cpu().numpy()
        cells = self._changed_cells(a_np, p_np, idx)
        states = self._stat_state(parents)
        whole: list[int] = []
        # items with one crop shape and one token box inside it run through the stem together
        groups: dict[tuple[int, ...], list[tuple[int, int, int, int, int]]] = {}
        any_r, any_c = cells.any(2), cells.any(1)  # (B, H_p), (B, W_p)
        for b in range(raws.shape[0]):
            rs, cs = np.flatnonzero(any_r[b]), np.flatnonzero(any_c[b])
            if rs.size == 0:
                continue  # nothing changed: the parent's tokens
            j = int(idx[b])
            if states is not None:
                box = (slice(int(rs[0]) * P, (int(rs[-1]) + 1) * P), slice(int(cs[0]) * P, (int(cs[-1]) + 1) * P))
                if not self._same_stat(states[j], a_np[b][box], p_np[j][box]):
                    whole.append(b)
                    continue
            t0, t1 = max(int(rs[0]) - mr, 0), min(int(rs[-1]) + mr, H_p - 1)  # tokens that change
            u0, u1 = max(int(cs[0]) - mc, 0), min(int(cs[-1]) + mc, W_p - 1)
            r0, r1 = max(t0 - mr, 0), min(t1 + mr, H_p - 1)  # the crop that computes them exactly
            c0, c1 = max(u0 - mc, 0), min(u1 + mc, W_p - 1)
            if (r1 - r0 + 1) * (c1 - c0 + 1) * 2 > H_p * W_p:
                whole.append(b)
                continue
            key = (r1 - r0 + 1, c1 - c0 + 1, t0 - r0, t1 - r0 + 1, u0 - c0, u1 - c0 + 1)
            groups.setdefault(key, []).append((b, r0, c0, t0, u0))
        dtype = self.autocast_dtype(raws.device)
        for (ch, cw, a0, a1, e0, e1), items in groups.items():
            crops = torch.from_numpy(np.stack([a_np[b, r0 * P:(r0 + ch) * P, c0 * P:(c0 + cw) * P]
                                               for b, r0, c0, _, _ in items])).to(raws.device)
            stat = None if states is None else torch.stack([self._stat_value(states[int(idx[b])]) for b, *_ in items])
            x = self._prep_local(crops, stat)
            with torch.no_grad(), autocast(x.device, dtype):
                f = self.stem(x)  # (n, C, ch, cw)
            if tuple(f.shape[-2:]) != (ch, cw):  # a stem this reasoning does not cover: encode whole
                whole += [b for b, *_ in items]
                continue
            tok = self._tokens(f[:, :, a0:a1, e0:e1].float())  # (n, n_t, C)
            rr, cc = np.meshgrid(np.arange(a1 - a0), np.arange(e1 - e0), indexing="ij")
            t0s = np.asarray([t0 for *_, t0, _ in items])[:, None]
            u0s = np.asarray([u0 for *_, u0 in items])[:, None]
            flat = torch.from_numpy((t0s + rr.reshape(1, -1)) * W_p + u0s + cc.reshape(1, -1)).to(out.device)
            rows = torch.as_tensor([b for b, *_ in items], device=out.device)[:, None]
            out[rows, flat] = tok
        if whole:
            out[whole] = self.encode_raw(raws[whole])
        return out


class CompactRGBEncoder(_CompactBase):
    """Seeded conv stem over ImageNet-normalised RGB."""

    modality = "rgb"

    def __init__(self, cfg: EncoderConfig, grid: tuple[int, int]):
        super().__init__(cfg, grid, in_ch=3)

    def preprocess(self, x: torch.Tensor) -> torch.Tensor:
        return rgb_normalized(x, self.input_size())

    def _prep_local(self, raw: torch.Tensor, stat: torch.Tensor | None) -> torch.Tensor:
        return rgb_normalized(raw, tuple(raw.shape[1:3]))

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
        return self._normalise(z, m, self._table_ref(z, m) if self.cfg.depth_norm == "table" else None)

    @staticmethod
    def _table_ref(z: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
        """The per-image table reference ``(B,)``: the lower median of the valid depth (0 without any)."""
        zs = torch.where(m > 0, z, torch.full_like(z, float("nan")))
        return torch.nan_to_num(lower_nanmedian(zs.flatten(1)), nan=0.0)

    def _normalise(self, z: torch.Tensor, m: torch.Tensor, ref: torch.Tensor | None) -> torch.Tensor:
        if self.cfg.depth_norm == "table":
            rel = (ref[:, None, None] - z) / float(self.cfg.depth_scale)
            rel = rel.clamp(-10.0, 10.0)
        else:
            lo, hi = self.cfg.depth_range
            rel = ((z - lo) / (hi - lo) * 2.0 - 1.0).clamp(-1.5, 1.5)
        rel = rel * m
        return torch.stack([rel, m * 2.0 - 1.0], dim=1)  # (B, 2, h, w)

    def _stat_state(self, parents: torch.Tensor) -> list | None:
        """Per parent: its table reference ``M`` (the lower median of its valid depth, as
        :meth:`_table_ref` computes it: no resize is involved here) and the counts of valid pixels below
        ``M``, at most ``M``, and in all, from which an edit's counts follow by the pixels it changed."""
        if self.cfg.depth_norm != "table":
            return None
        a = parents.detach().cpu().numpy().astype(np.float32, copy=False)
        out = []
        for j in range(a.shape[0]):
            v = a[j][np.isfinite(a[j]) & (a[j] > 0)]
            if v.size == 0:
                out.append((torch.tensor(0.0), np.float32(0), 0, 0, 0))
                continue
            k = (v.size - 1) // 2
            M = np.partition(v, k)[k]
            out.append((torch.tensor(float(M), dtype=torch.float32, device=parents.device), M,
                        int(np.count_nonzero(v < M)), int(np.count_nonzero(v <= M)), int(v.size)))
        return out

    @staticmethod
    def _counts(a: np.ndarray, M: np.float32) -> tuple[int, int, int]:
        """Valid pixels of ``a`` below ``M``, at most ``M``, and in all (valid: finite and positive, as
        ``resize_depth`` has it)."""
        ok = np.isfinite(a) & (a > 0)
        return int(np.count_nonzero(ok & (a < M))), int(np.count_nonzero(ok & (a <= M))), int(np.count_nonzero(ok))

    def _same_stat(self, state: Any, child: np.ndarray, parent: np.ndarray) -> bool:
        # the lower median of the edited image's valid depth is still M exactly when, with k = (n - 1) // 2,
        # at most k valid pixels lie below M and more than k at or below it
        _, M, lt, le, n = state
        if n == 0:
            return False
        c, p = self._counts(child, M), self._counts(parent, M)
        lt, le, n = lt + c[0] - p[0], le + c[1] - p[1], n + c[2] - p[2]
        k = (n - 1) // 2
        return n > 0 and lt <= k < le

    def _stat_value(self, state: Any) -> torch.Tensor | None:
        return state[0]

    def _prep_local(self, raw: torch.Tensor, stat: torch.Tensor | None) -> torch.Tensor:
        z, m = resize_depth(raw, tuple(raw.shape[-2:]))  # a crop at its own size: per-pixel
        return self._normalise(z, m, stat)
