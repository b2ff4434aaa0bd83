"""The encoder protocol shared by every frozen encoder family.

An encoder is built for one patch grid ``(H_p, W_p)``. It knows its native patch size, its output
width, the input size that yields the grid (``grid * patch``), how to preprocess raw observations
(resize, normalise; depth invalid pixels handled), and its forward maps the preprocessed input to
``(B, H_p * W_p, C)`` patch tokens in row-major order with every prefix token (CLS, registers)
removed. Encoders are frozen: no parameter requires grad and the module stays in eval mode even when
a parent calls ``train()`` (DINOv3's RoPE jitters coordinates in train mode).

Precision: encoders that set ``autocast_ok`` (the ViTs) run ``encode`` under ``torch.autocast`` on
CUDA (bfloat16, float16 on GPUs without it; ``stereopatch.core.device``); ``precision = "float32"``
on an encoder turns that off for exactness checks; ``bfloat16`` on the CPU is an option (autocast:
linear layers and attention in bfloat16, fast where the CPU has AVX-512 BF16, emulated and slow where
it has not). Preprocessing always runs in float32 and the tokens are returned as float32. ``memo``
(a ``FeatureMemo``, set by the workbench) makes every distinct input image go through the network at
most once.

``precision = "int8"`` (``set_precision`` / ``Perception.set_encoder_precision``, an option, never a
default; encoders that set ``int8_ok``: the ViTs) runs a dynamically quantised copy of the network on
the CPU: the attention projections and the MLP input layers with int8 weights (per output channel)
and int8 activations quantised per call (``torch.ao.quantization.quantize_dynamic``, fbgemm / oneDNN
kernels: AVX2, or AVX-512 VNNI where the CPU has it). The MLP output layers (``INT8_KEEP_FP32``)
stay float32: their inputs carry the ViTs' activation outliers, which per-tensor activation scales
cannot hold (on the pretrained DINOv2 ViT-S/14: 3.4-3.9% relative RMS of the features this way, 6.8%
with them quantised too, 19% with every layer per tensor). The fp32 weights stay the module's weights
(state dict, checkpoints, ``encoder_key``); the copy is built on first use and rebuilt when they
change. ``precision_used()`` then says ``int8``, which is part of the feature-cache and memo keys, so
int8 features never mix with fp32 ones.

``precision = "ort-float32"`` / ``"ort-int8"`` / ``"ort-int8-all"`` / ``"ort-int8-lean"`` (options as well,
the ViTs on the CPU) run the network's graph, exported locally to ONNX and cached in the weights cache, in ONNX
Runtime: as it is, or dynamically quantised (int8 weights per output channel, uint8 activations per
call, the same ``INT8_KEEP_FP32`` layers kept float32; ``ort-int8-all``: those too, on a graph with
each attention fused into one node; ``ort-int8-lean``: that quantisation on a leaner graph,
``stereopatch.encoders.ort_lean``): ``stereopatch.encoders.ort``. ``precision = "ov-int8"`` runs the plain
exported graph, its weight MatMuls statically quantised (int8, calibrated on bundled frames), in OpenVINO:
``stereopatch.encoders.ov``. Their names are their ``precision_used()``, so their features are keyed apart too.
Accuracy bounds: docs/fidelity.md (Performance).
"""

from __future__ import annotations

import copy
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from stereopatch.core.device import autocast, encoder_autocast_dtype, precision_name
from stereopatch.core.types import ShapeError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
# ONNX Runtime on the CPU (encoders.ort): the exported graph in float32, or dynamically quantised to int8
# (ort-int8-all: every weight MatMul, on a graph with fused attention)
# (ort-int8-lean: the same quantisation as ort-int8-all on a leaner graph, encoders.ort_lean)
ORT_PRECISIONS = ("ort-float32", "ort-int8", "ort-int8-all", "ort-int8-lean")
# OpenVINO on the CPU (encoders.ov): the plain exported graph, its weight MatMuls statically quantised (QDQ)
OV_PRECISIONS = ("ov-int8",)
# precisions that run the exported ONNX graph instead of the torch network (encoders.ov.graph_tokens)
GRAPH_PRECISIONS = (*ORT_PRECISIONS, *OV_PRECISIONS)
ENCODER_PRECISIONS = ("auto", "float32", "bfloat16", "float16", "int8", *GRAPH_PRECISIONS)
# precisions that name their own CPU path instead of an autocast dtype (precision_used returns them as they are)
OWN_PATH_PRECISIONS = ("int8", *GRAPH_PRECISIONS)
# linear layers kept float32 under int8: the MLP output projections (DINOv2 fc2, DeFM w3, DINOv3 down_proj)
INT8_KEEP_FP32 = ("fc2", "w3", "down_proj")
IMAGENET_STD = (0.229, 0.224, 0.225)


class FrozenEncoder(nn.Module):
    """Base class: subclasses set ``modality``, ``patch``, ``out_dim``, ``n_prefix`` and implement
    ``preprocess`` and ``encode``."""

    modality: str = "rgb"  # "rgb" or "depth"
    patch: int = 16
    out_dim: int = 0
    n_prefix: int = 0  # prefix tokens the underlying model emits before the patch tokens
    in_channels: int = 3  # channels of the preprocessed input
    autocast_ok: bool = False  # run encode under autocast on CUDA ("auto" precision): the ViT encoders
    precision: str = "auto"  # auto | float32 | bfloat16 | float16 (stereopatch.core.device)
    int8_ok: bool = False  # precision "int8" allowed: networks whose cost is in nn.Linear (the ViTs)
    preprocess_version: int = 1  # bump when this class's preprocessing changes meaning (feature cache key)
    memo: Any = None  # a FeatureMemo: each distinct raw input encoded at most once (workbench)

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

    def preprocess_signature(self) -> dict[str, Any]:
        """What the preprocessing depends on, for the feature-cache key: class, version, input size
        and the class's constants (``_preprocess_constants``)."""
        return {"class": type(self).__name__, "version": int(self.preprocess_version),
                "input_size": list(self.input_size()), "patch": int(self.patch), **self._preprocess_constants()}

    def _preprocess_constants(self) -> dict[str, Any]:
        return {}

    # -- precision -------------------------------------------------------------------------------
    def set_precision(self, precision: str) -> "FrozenEncoder":
        """Set ``precision`` (one of ``ENCODER_PRECISIONS``), refusing ``int8`` where it does not apply."""
        if precision not in ENCODER_PRECISIONS:
            raise ValueError(f"unknown encoder precision {precision!r}; known: {', '.join(ENCODER_PRECISIONS)}")
        if precision in OWN_PATH_PRECISIONS and not self.int8_ok:
            raise ValueError(f"encoder precision {precision!r} applies to the ViT encoders (dinov3, defm, dinov2s, "
                             f"dinov2s_depth), not to {type(self).__name__}: its cost is not in linear layers")
        self.precision = precision
        return self

    def autocast_dtype(self, device: torch.device | None = None) -> torch.dtype | None:
        """The dtype ``encode`` runs in on ``device`` (default: where the weights are); None = float32
        (also for ``int8``, whose quantised layers compute in int8 and return float32)."""
        if device is None:
            p = next(iter(self.parameters()), None)
            device = p.device if p is not None else torch.device("cpu")
        if self.precision in OWN_PATH_PRECISIONS or (self.precision == "auto" and not self.autocast_ok):
            return None
        return encoder_autocast_dtype(device, self.precision)

    def precision_used(self, device: torch.device | None = None) -> str:
        """``float32``, ``bfloat16``, ``float16``, ``int8`` or one of ``GRAPH_PRECISIONS``: the precision
        of this encoder's features on ``device`` (part of the feature-cache and memo keys)."""
        if self.precision in OWN_PATH_PRECISIONS:
            return self.precision
        return precision_name(self.autocast_dtype(device))

    def net(self) -> nn.Module:
        """The network ``encode`` runs: ``self.model``, or its int8 copy under ``precision = "int8"``."""
        if self.precision != "int8":
            return self.model
        params = list(self.model.parameters())
        stamp = tuple((p.data_ptr(), p._version) for p in params)
        hit = self.__dict__.get("_int8_net")
        if hit is None or hit[0] != stamp:
            if params and params[0].device.type != "cpu":
                raise ValueError(f"encoder precision 'int8' runs on the CPU only (dynamic quantisation); this "
                                 f"encoder is on {params[0].device}: use precision 'auto' there")
            from torch.ao.quantization import per_channel_dynamic_qconfig, quantize_dynamic

            spec = {name: per_channel_dynamic_qconfig for name, m in self.model.named_modules()
                    if isinstance(m, nn.Linear) and name.rsplit(".", 1)[-1] not in INT8_KEEP_FP32}
            with warnings.catch_warnings(), torch.inference_mode(False), torch.no_grad():
                warnings.simplefilter("ignore")  # torch.ao's notice that torchao will host this API
                q = quantize_dynamic(copy.deepcopy(self.model), spec, dtype=torch.qint8)
            hit = self.__dict__["_int8_net"] = (stamp, q.eval())
        return hit[1]

    micro_batch: int = 8  # images per preprocess + encode pass (see forward)

    def forward(self, raw: torch.Tensor) -> torch.Tensor:
        """Raw observations ``(B, ...)`` -> tokens ``(B, N_p, C)`` float32. Large batches run in slices of
        ``micro_batch`` images: the per-image work of these encoders gains nothing from more images at
        once, while full-resolution intermediates of many images fall out of the CPU caches
        (measured: a batch of 32 compact encodings costs up to 2x more per image than slices of 8).
        With a ``memo`` attached, inputs it has seen are not encoded again."""
        if self.memo is not None:
            return self.memo.encode(self, raw)
        return self.encode_raw(raw)

    def encode_edited(self, raws: torch.Tensor, parents: torch.Tensor, parent_tokens: torch.Tensor,
                      index: torch.Tensor | np.ndarray | None = None) -> torch.Tensor:
        """Tokens ``(B, N_p, C)`` of ``raws (B, ...)``, each an edit of the parent image
        ``parents[index[b]]`` whose tokens ``parent_tokens[index[b]] (N_p, C)`` are known (the
        counterfactual probes edit a few cells of a frame); ``index`` defaults to ``0..B-1``.

        Equals ``encode_raw(raws)`` up to float rounding. This default encodes every image whole
        (through ``forward``: the memo, when one is attached, still answers images it has seen);
        encoders whose tokens depend only on nearby pixels (the compact conv stems) re-encode only the
        cells an edit can reach."""
        self._parent_index(raws, parents, parent_tokens, index)
        return self(raws)

    @staticmethod
    def _parent_index(raws: torch.Tensor, parents: torch.Tensor, parent_tokens: torch.Tensor,
                      index: torch.Tensor | np.ndarray | None) -> np.ndarray:
        idx = np.arange(raws.shape[0]) if index is None else np.asarray(
            index.cpu() if isinstance(index, torch.Tensor) else index, dtype=np.int64).reshape(-1)
        if (idx.shape[0] != raws.shape[0] or tuple(parents.shape[1:]) != tuple(raws.shape[1:])
                or parent_tokens.shape[0] != parents.shape[0]
                or (idx.size and (idx.min() < 0 or idx.max() >= parents.shape[0]))):
            raise ShapeError(f"encode_edited: {tuple(raws.shape)} edits need one parent index each into "
                             f"{tuple(parents.shape)} parents with {tuple(parent_tokens.shape)} tokens")
        return idx

    def encode_raw(self, raw: torch.Tensor) -> torch.Tensor:
        """``forward`` without the memo: always runs the network."""
        if raw.shape[0] > self.micro_batch > 0:
            return torch.cat([self.encode_raw(raw[s:s + self.micro_batch])
                              for s in range(0, raw.shape[0], self.micro_batch)])
        x = self.preprocess(raw)
        self.check_input(x)
        dtype = self.autocast_dtype(x.device)
        if self.precision in OWN_PATH_PRECISIONS and x.device.type != "cpu":
            raise ValueError(f"encoder precision {self.precision!r} runs on the CPU only (int8: dynamic quantisation, "
                             f"ort-*: ONNX Runtime, ov-*: OpenVINO), not on {x.device}: use precision 'auto' there")
        with torch.inference_mode(), autocast(x.device, dtype):
            out = self.encode(x).float()
        return self.check_output(out.clone())  # an ordinary tensor (usable under autograd) again


# ----------------------------------------------------------------------------------------------
# shared preprocessing utilities


def weights_cache_dir() -> Path:
    """``$STEREOPATCH_WEIGHTS_CACHE``, else ``$XDG_CACHE_HOME/stereopatch/weights`` (``~/.cache/...``),
    beside the feature cache's default ``.../stereopatch/features``: extracted weights (dinov2s) and
    exported ONNX graphs (the ``ort-*`` precisions)."""
    env = os.environ.get("STEREOPATCH_WEIGHTS_CACHE")
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "stereopatch" / "weights"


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


def rgb_constants() -> dict[str, Any]:
    """The RGB preprocessing constants (ImageNet mean/std) for ``preprocess_signature``."""
    return {"mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD), "resize": "bilinear-antialias"}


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
