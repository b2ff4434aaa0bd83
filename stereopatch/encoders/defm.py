"""DeFM depth foundation encoder (ViT-S/14, ViT-L/14) from a local ``.pth`` state dict.

DeFM (Patel et al. 2026, leggedrobotics/defm) is a DINOv2-style ViT trained on metric depth. Its PyPI
package pins ``numpy<2`` and imports torchvision, neither of which fits this project's install, so
the network and the preprocessing are re-implemented here from the published architecture:

- ViT with a 14-pixel patch embedding (conv), one CLS token and no registers, a learned absolute
  position table for a 16x16 grid (224-pixel training crops) resampled bicubically to other grids
  with DINOv2's 0.1 offset, pre-norm blocks (LayerNorm eps 1e-6, multi-head attention with biases,
  LayerScale, fused SwiGLU FFN with hidden width ``(int(4 * D * 2 / 3) + 7) // 8 * 8``), final LayerNorm.
  ViT-S/14: D 384, 12 blocks, 6 heads, FFN 1024. ViT-L/14: D 1024, 24 blocks, 16 heads, FFN 2736.
- The state-dict layout is the official one, including its ``block_chunks = 4`` key names
  (``blocks.<chunk>.<block>.…``). Loading is strict: every missing or unexpected key and every shape
  mismatch is listed in one error (the official loader uses ``strict=False`` and only prints them).
  The one tolerated absence is ``mask_token``, which only masked-image pre-training uses.
- Depth preprocessing is DeFM's metric-aware 3-channel normalisation (``preprocess_depth_image``):
  non-finite -> 0, clip to [0, 100] m, ``L = log1p(z)``; C1 = ``L / log1p(100)``, C2 =
  ``clip(L / log1p(9), 0, 1)``, C3 = per-image min-max of L (zeros for a constant image); the stack
  is resized bilinearly (antialiased) and normalised with DeFM's mean/std. The official pipeline
  computes in float64 under numpy 2; so does this one, and casts the result to float32.

Weights are never downloaded: a missing file raises an error that names the file to fetch and where
to put it.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from stereopatch.core.config import EncoderConfig
from stereopatch.core.types import ShapeError
from .base import GRAPH_PRECISIONS, FrozenEncoder
from .ov import graph_tokens

DEFM_MEAN = (0.248880, 0.495620, 0.492858)
DEFM_STD = (0.139357, 0.271314, 0.297177)
DEFM_MAX_DEPTH_C1 = 100.0  # metres: C1 spans log1p(0 .. 100 m)
# C2 spans 0 .. 9 m: DeFM pre-trained with log(10) where the paper says log1p(10); log1p(9) == log(10)
DEFM_MAX_DEPTH_C2 = 9.0
DEFM_WEIGHTS_URL = "https://huggingface.co/leggedrobotics/defm"


# ----------------------------------------------------------------------------------------------
# architecture description


def swiglu_hidden(dim: int, mlp_ratio: float = 4.0) -> int:
    """Hidden width of DINOv2's fused SwiGLU FFN: 2/3 of ``dim * mlp_ratio`` rounded up to 8."""
    return (int(int(dim * mlp_ratio) * 2 / 3) + 7) // 8 * 8


@dataclass(frozen=True)
class DeFMSpec:
    """Architecture of one DeFM ViT variant (defaults: the official ViT settings)."""

    name: str  # the official model name, e.g. "defm_vit_s14"; the released file is f"{name}.pth"
    embed_dim: int
    depth: int
    num_heads: int
    patch: int = 14
    pos_grid: int = 16  # side of the learned position table: global_crops_size 224 / patch 14
    mlp_ratio: float = 4.0
    block_chunks: int = 4  # official state-dict key layout: blocks.<chunk>.<block>.*
    layerscale: float = 1e-5
    interpolate_offset: float = 0.1
    in_chans: int = 3
    ln_eps: float = 1e-6

    @property
    def ffn_hidden(self) -> int:
        return swiglu_hidden(self.embed_dim, self.mlp_ratio)

    @property
    def file_name(self) -> str:
        return f"{self.name}.pth"


DEFM_SPECS: dict[str, DeFMSpec] = {
    "vits14": DeFMSpec("defm_vit_s14", embed_dim=384, depth=12, num_heads=6),
    "vitl14": DeFMSpec("defm_vit_l14", embed_dim=1024, depth=24, num_heads=16),
}
# not released models: a tiny ViT of the same structure that tests and benchmarks save with random
# weights (encoders.testing); accepted by resolve_spec, never offered as a choice
TEST_SPECS: dict[str, DeFMSpec] = {
    "tiny14": DeFMSpec("defm_vit_tiny14", embed_dim=32, depth=2, num_heads=2, pos_grid=4, block_chunks=2),
}


def resolve_spec(variant: str) -> DeFMSpec:
    """The spec of ``variant`` (``vits14`` or ``vitl14``); unknown names list the known ones."""
    try:
        return DEFM_SPECS[variant] if variant in DEFM_SPECS else TEST_SPECS[variant]
    except KeyError:
        raise ValueError(f"unknown DeFM variant {variant!r}; known: {', '.join(sorted(DEFM_SPECS))}") from None


def official_layout(spec: DeFMSpec, *, include_mask_token: bool = True) -> dict[str, tuple[int, ...]]:
    """Key -> shape of the official DeFM ViT state dict for ``spec`` (as its model_factory builds it)."""
    D, Hf, p, G = spec.embed_dim, spec.ffn_hidden, spec.patch, spec.pos_grid
    out: dict[str, tuple[int, ...]] = {
        "cls_token": (1, 1, D),
        "pos_embed": (1, G * G + 1, D),
        "patch_embed.proj.weight": (D, spec.in_chans, p, p),
        "patch_embed.proj.bias": (D,),
    }
    if include_mask_token:
        out["mask_token"] = (1, D)
    for j in range(spec.depth):
        pre = f"{_block_prefix(spec, j)}."
        out.update({
            pre + "norm1.weight": (D,), pre + "norm1.bias": (D,),
            pre + "attn.qkv.weight": (3 * D, D), pre + "attn.qkv.bias": (3 * D,),
            pre + "attn.proj.weight": (D, D), pre + "attn.proj.bias": (D,),
            pre + "ls1.gamma": (D,),
            pre + "norm2.weight": (D,), pre + "norm2.bias": (D,),
            pre + "mlp.w12.weight": (2 * Hf, D), pre + "mlp.w12.bias": (2 * Hf,),
            pre + "mlp.w3.weight": (D, Hf), pre + "mlp.w3.bias": (D,),
            pre + "ls2.gamma": (D,),
        })
    out["norm.weight"] = (D,)
    out["norm.bias"] = (D,)
    return out


def _block_prefix(spec: DeFMSpec, j: int) -> str:
    """Official key prefix of block ``j``: with chunking, chunk c holds blocks [c*size, (c+1)*size) and
    keeps their global indices (the official code pads each chunk with Identity placeholders)."""
    if spec.block_chunks > 0:
        size = spec.depth // spec.block_chunks
        return f"blocks.{j // size}.{j}"
    return f"blocks.{j}"


# ----------------------------------------------------------------------------------------------
# the network (internal keys: the official ones with the chunk index removed)


class _PatchEmbed(nn.Module):
    def __init__(self, spec: DeFMSpec):
        super().__init__()
        self.proj = nn.Conv2d(spec.in_chans, spec.embed_dim, kernel_size=spec.patch, stride=spec.patch)


class _LayerScale(nn.Module):
    def __init__(self, dim: int, init: float):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class _Attention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=True)
        self.proj = nn.Linear(dim, dim, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, N, D) -> (B, N, D)
        B, N, D = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])  # (B, heads, N, d)
        return self.proj(y.transpose(1, 2).reshape(B, N, D))


class _SwiGLU(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.w12 = nn.Linear(dim, 2 * hidden, bias=True)
        self.w3 = nn.Linear(hidden, dim, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a, b = self.w12(x).chunk(2, dim=-1)
        return self.w3(F.silu(a) * b)


class _Block(nn.Module):
    def __init__(self, spec: DeFMSpec):
        super().__init__()
        D = spec.embed_dim
        self.norm1 = nn.LayerNorm(D, eps=spec.ln_eps)
        self.attn = _Attention(D, spec.num_heads)
        self.ls1 = _LayerScale(D, spec.layerscale)
        self.norm2 = nn.LayerNorm(D, eps=spec.ln_eps)
        self.mlp = _SwiGLU(D, spec.ffn_hidden)
        self.ls2 = _LayerScale(D, spec.layerscale)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DeFMViT(nn.Module):
    """The DeFM ViT; ``forward`` returns the final-LayerNorm tokens ``(B, 1 + N_p, D)``, CLS first."""

    def __init__(self, spec: DeFMSpec):
        super().__init__()
        if spec.embed_dim % spec.num_heads:
            raise ValueError(f"embed_dim {spec.embed_dim} is not divisible by num_heads {spec.num_heads}")
        if spec.block_chunks > 0 and spec.depth % spec.block_chunks:
            raise ValueError(f"depth {spec.depth} is not divisible by block_chunks {spec.block_chunks}")
        self.spec = spec
        D = spec.embed_dim
        self.patch_embed = _PatchEmbed(spec)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, D))
        self.pos_embed = nn.Parameter(torch.zeros(1, spec.pos_grid ** 2 + 1, D))
        self.blocks = nn.ModuleList(_Block(spec) for _ in range(spec.depth))
        self.norm = nn.LayerNorm(D, eps=spec.ln_eps)
        self._init_random()

    def _init_random(self) -> None:
        """Random weights (only meaningful for tests; real weights come from ``load_state_dict``)."""
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)

    def position_table(self, h0: int, w0: int) -> torch.Tensor:
        """Position embeddings ``(1, 1 + h0 * w0, D)`` for an ``h0 x w0`` patch grid.

        Same resampling as DINOv2/DeFM: the table is used as is for the square training grid, else
        bicubically resampled (no antialias) with ``scale_factor = (n + offset) / pos_grid`` per axis.
        """
        G = self.spec.pos_grid
        pos = self.pos_embed
        if (h0, w0) == (G, G):
            return pos
        dtype = pos.dtype
        pos = pos.float()
        D = pos.shape[-1]
        table = pos[:, 1:].reshape(1, G, G, D).permute(0, 3, 1, 2)  # (1, D, G, G)
        off = self.spec.interpolate_offset
        if off:
            # scale_factor rather than size: it is what the released weights were used with
            kw: dict = {"scale_factor": ((h0 + off) / G, (w0 + off) / G)}
        else:
            kw = {"size": (h0, w0)}
        table = F.interpolate(table, mode="bicubic", antialias=False, **kw)
        if tuple(table.shape[-2:]) != (h0, w0):
            raise RuntimeError(f"position table resampled to {tuple(table.shape[-2:])}, expected {(h0, w0)}")
        table = table.permute(0, 2, 3, 1).reshape(1, h0 * w0, D)
        return torch.cat([pos[:, :1], table], dim=1).to(dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, 3, H, W) -> (B, 1 + N_p, D)
        p = self.spec.patch
        B, _, H, W = x.shape
        if H % p or W % p:
            raise ShapeError(f"DeFM input {H}x{W} is not a multiple of the patch size {p}")
        t = self.patch_embed.proj(x).flatten(2).transpose(1, 2)  # (B, N_p, D), row-major
        t = torch.cat([self.cls_token.expand(B, -1, -1), t], dim=1)
        t = t + self.position_table(H // p, W // p)
        for blk in self.blocks:
            t = blk(t)
        return self.norm(t)


# ----------------------------------------------------------------------------------------------
# loading


def missing_weights_message(spec: DeFMSpec, path: str | None) -> str:
    """What to fetch and where to put it, for a DeFM weights file that is not there."""
    url = f"{DEFM_WEIGHTS_URL}/resolve/main/{spec.file_name}"
    if path:
        head = f"DeFM weights not found at {path!r}."
        where = f"put it at {path!r} (or point the depth encoder's `path` at the file)"
    else:
        head = "No path given for the DeFM weights (EncoderConfig.path is empty)."
        where = f"set the depth encoder's `path` to it, e.g. EncoderConfig(kind='defm', path='weights/{spec.file_name}')"
    return (f"{head} Download {spec.file_name} ({spec.name}) yourself from {DEFM_WEIGHTS_URL} ({url}) and "
            f"{where}. Nothing is downloaded automatically.")


def check_state_dict(state: dict[str, torch.Tensor], spec: DeFMSpec) -> None:
    """Raise ``ValueError`` listing every missing key, unexpected key and shape mismatch of ``state``
    against the official layout for ``spec`` (``mask_token`` may be absent)."""
    want = official_layout(spec)
    optional = {"mask_token"}
    non_tensor = sorted(k for k, v in state.items() if not isinstance(v, torch.Tensor))
    missing = sorted(k for k in want if k not in state and k not in optional)
    unexpected = sorted(k for k in state if k not in want)
    shapes = sorted(f"{k}: file {tuple(state[k].shape)}, expected {want[k]}" for k in want
                    if k in state and isinstance(state[k], torch.Tensor) and tuple(state[k].shape) != want[k])
    if not (missing or unexpected or shapes or non_tensor):
        return
    lines = [f"DeFM state dict does not match the official {spec.name} layout "
             f"({spec.embed_dim} wide, {spec.depth} blocks, {spec.block_chunks} block chunks):"]
    for title, items in (("missing keys", missing), ("unexpected keys", unexpected),
                         ("shape mismatches", shapes), ("non-tensor values", non_tensor)):
        if items:
            shown = items[:40] + ([f"... and {len(items) - 40} more"] if len(items) > 40 else [])
            lines.append(f"  {title} ({len(items)}): " + ", ".join(shown))
    if spec.block_chunks > 0 and any(re.match(r"blocks\.\d+\.[a-z]", k) for k in unexpected):
        lines.append(f"  The file names blocks without the chunk index (blocks.<i>.*, DINOv2-hub style); the "
                     f"official DeFM layout is blocks.<chunk>.<i>.* with {spec.block_chunks} chunks.")
    lines.append("Check that the file is the DeFM ViT variant named by `variant` (vits14 = defm_vit_s14.pth, "
                 "vitl14 = defm_vit_l14.pth).")
    raise ValueError("\n".join(lines))


def to_internal(state: dict[str, torch.Tensor], spec: DeFMSpec) -> dict[str, torch.Tensor]:
    """Official keys -> ``DeFMViT`` keys (drops the chunk index and ``mask_token``)."""
    rename = {_block_prefix(spec, j) + ".": f"blocks.{j}." for j in range(spec.depth)}
    out: dict[str, torch.Tensor] = {}
    for k, v in state.items():
        if k == "mask_token":
            continue
        if k.startswith("blocks."):
            parts = k.split(".")
            n = 3 if spec.block_chunks > 0 else 2
            pre = ".".join(parts[:n]) + "."
            k = rename[pre] + ".".join(parts[n:])
        out[k] = v
    return out


def load_defm_state_dict(path: str | None, spec: DeFMSpec) -> dict[str, torch.Tensor]:
    """Read and strictly check a DeFM ``.pth`` (tensors only: ``weights_only=True``)."""
    if path and os.path.isdir(path):  # a folder holding the released file under its own name
        path = os.path.join(path, spec.file_name)
    if not path or not os.path.isfile(path):
        raise FileNotFoundError(missing_weights_message(spec, path))
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - report which file and why, whatever torch raised
        raise ValueError(f"could not read DeFM weights {path!r} as a tensors-only state dict "
                         f"(torch.load weights_only=True): {e}") from e
    if isinstance(state, dict) and isinstance(state.get("model"), dict):  # as the official loader does
        state = state["model"]
    if not isinstance(state, dict):
        raise ValueError(f"DeFM weights {path!r} hold a {type(state).__name__}, expected a state dict")
    check_state_dict(state, spec)
    return state


# ----------------------------------------------------------------------------------------------
# preprocessing


def defm_depth_channels(depth: torch.Tensor) -> torch.Tensor:
    """DeFM's metric-aware normalisation before resizing: ``(B, H, W)`` metres -> ``(B, 3, H, W)``
    float64 channels (C1 global log depth to 100 m, C2 log depth to 9 m clipped, C3 per-image min-max).

    Non-finite and negative depth count as 0 m, as in the official code, so nothing here can be NaN.
    """
    if depth.ndim != 3:
        raise ShapeError(f"depth batch must be (B, H, W), got {tuple(depth.shape)}")
    z = torch.nan_to_num(depth.to(torch.float32), nan=0.0, posinf=0.0, neginf=0.0)
    z = z.clamp(0.0, DEFM_MAX_DEPTH_C1)
    log_z = torch.log1p(z)  # float32, as the official numpy code computes it
    c1 = log_z.double() / math.log1p(DEFM_MAX_DEPTH_C1)
    c2 = (log_z.double() / math.log1p(DEFM_MAX_DEPTH_C2)).clamp(0.0, 1.0)
    lo = log_z.amin(dim=(1, 2), keepdim=True)
    hi = log_z.amax(dim=(1, 2), keepdim=True)
    span = hi - lo
    c3 = torch.where(span > 0, (log_z - lo) / torch.where(span > 0, span, torch.ones_like(span)),
                     torch.zeros_like(log_z))
    return torch.stack([c1, c2, c3.double()], dim=1)


def defm_preprocess(depth: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """``(B, H, W)`` metres -> ``(B, 3, h, w)`` float32 DeFM input: 3-channel normalisation at the
    native resolution, bilinear antialiased resize to ``size = (h, w)``, DeFM mean/std."""
    if depth.device.type == "mps":  # MPS has no float64: compute on the CPU, hand the result back
        return defm_preprocess(depth.cpu(), size).to(depth.device)
    x = defm_depth_channels(depth)  # (B, 3, H, W) float64
    if tuple(x.shape[-2:]) != tuple(size):
        x = F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False, antialias=True)
    mean = torch.tensor(DEFM_MEAN, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(DEFM_STD, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    return ((x - mean) / std).to(torch.float32)


# ----------------------------------------------------------------------------------------------
# the encoder


class DeFMEncoder(FrozenEncoder):
    """Frozen DeFM ViT (``cfg.variant`` ``vits14`` / ``vitl14``) from the local ``.pth`` at ``cfg.path``.

    Input: depth ``(B, H, W)`` metres (0 / non-finite = invalid), resized to ``grid * 14`` pixels
    (560x280 for a 20x40 grid). Output: ``(B, H_p * W_p, D)`` final-LayerNorm patch tokens (CLS
    dropped), D = 384 (ViT-S/14) or 1024 (ViT-L/14). ``spec`` overrides the variant's architecture
    (tests use tiny ones).
    """

    modality = "depth"
    in_channels = 3
    n_prefix = 1  # CLS; DeFM has no register tokens
    autocast_ok = True
    int8_ok = True  # precision 'int8': its nn.Linear layers dynamically quantised (FrozenEncoder.net)

    def __init__(self, cfg: EncoderConfig, grid: tuple[int, int], *, spec: DeFMSpec | None = None):
        super().__init__(grid)
        self.cfg = cfg
        self.spec = spec if spec is not None else resolve_spec(cfg.variant)
        self.patch = self.spec.patch
        self.out_dim = self.spec.embed_dim
        state = load_defm_state_dict(cfg.path, self.spec)
        self.model = DeFMViT(self.spec)
        self.model.load_state_dict(to_internal(state, self.spec), strict=True)
        self.freeze()

    def preprocess(self, x: torch.Tensor) -> torch.Tensor:
        return defm_preprocess(x, self.input_size())

    def _preprocess_constants(self) -> dict:
        return {"mean": list(DEFM_MEAN), "std": list(DEFM_STD), "max_depth_c1": DEFM_MAX_DEPTH_C1,
                "max_depth_c2": DEFM_MAX_DEPTH_C2, "resize": "bilinear-antialias", "compute": "float64"}

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        self.check_input(x)
        if self.precision in GRAPH_PRECISIONS:
            return graph_tokens(self, x)[:, self.n_prefix:]
        return self.net()(x)[:, self.n_prefix:]  # (B, N_p, D)
