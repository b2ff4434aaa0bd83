"""Frozen configuration dataclasses and named presets.

A config is plain data: it round-trips through JSON (``to_dict`` / ``from_dict``) so a checkpoint
describes itself, and tyro turns any of these classes into a CLI. Two named presets:

- ``compact``: the offline default, sized for a 2-core CPU (seeded conv-stem stand-in encoders,
  160x320 images, a 10x20 patch grid, fusion width 64);
- ``paper``: DINOv3 ViT-S/16 at 640x320 and DeFM ViT-S/14 at 560x280, both on a 20x40 grid.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Literal

EncoderKind = Literal["compact_rgb", "compact_depth", "dinov3", "defm"]
PerceptionVariant = Literal["stereopatch", "appearance", "geometry", "rgbd", "late_concat", "patch_mlp"]
HeadKind = Literal["act", "dp"]

PERCEPTION_VARIANTS: tuple[str, ...] = typing.get_args(PerceptionVariant)


@dataclass(frozen=True)
class EncoderConfig:
    """One frozen encoder branch.

    kind      compact stand-in, or a real foundation encoder loaded from local files
    path      dinov3: a local model directory (config.json + model.safetensors);
              defm: a local ``.pth`` state dict; unused for compact encoders
    variant   defm: ``vits14`` or ``vitl14``
    width     compact: output channels; real encoders: ignored (the model's hidden size)
    patch     compact: native patch (the conv stem's total stride); real encoders use their own
    layers    compact: number of conv layers in the stem
    seed      compact: seed the frozen weights are built from
    depth_norm compact depth: ``table`` (depth relative to the per-image median, i.e. the table,
              in units of ``depth_scale`` metres) or ``range`` (``depth_range`` mapped to [-1, 1])
    """

    kind: EncoderKind = "compact_rgb"
    path: str | None = None
    variant: str = "vits14"
    width: int = 64
    patch: int = 16
    layers: int = 3
    seed: int = 0
    depth_norm: Literal["table", "range"] = "table"
    depth_scale: float = 0.05
    depth_range: tuple[float, float] = (0.2, 2.0)


@dataclass(frozen=True)
class FusionConfig:
    """StereoPatch fusion: ``blocks`` asymmetric blocks of width ``width`` with ``heads`` heads."""

    width: int = 64
    heads: int = 4
    blocks: int = 2
    ffn_mult: int = 2
    dropout: float = 0.0


@dataclass(frozen=True)
class PerceptionConfig:
    """Both branches on one ``grid = (H_p, W_p)`` lattice plus fusion (or a control variant)."""

    variant: PerceptionVariant = "stereopatch"
    grid: tuple[int, int] = (10, 20)
    image_size: tuple[int, int] = (160, 320)  # (H, W) of the observation images
    rgb: EncoderConfig = field(default_factory=lambda: EncoderConfig(kind="compact_rgb", seed=1))
    depth: EncoderConfig = field(default_factory=lambda: EncoderConfig(kind="compact_depth", seed=2))
    fusion: FusionConfig = field(default_factory=FusionConfig)


@dataclass(frozen=True)
class WristConfig:
    """Trainable wrist-camera encoder: a small CNN giving ``tokens`` tokens."""

    image_size: tuple[int, int] = (64, 64)
    channels: tuple[int, ...] = (16, 32, 64)
    tokens: int = 4  # pooled to a sqrt(tokens) x sqrt(tokens) grid


@dataclass(frozen=True)
class ACTConfig:
    """ACT head (Zhao et al. 2023): CVAE encoder, transformer encoder/decoder over O_t."""

    d_model: int = 128
    nheads: int = 4
    enc_layers: int = 2
    dec_layers: int = 2
    cvae_layers: int = 2
    ffn_dim: int = 512
    latent_dim: int = 32
    kl_weight: float = 10.0
    dropout: float = 0.1
    token_pool: int = 2  # average-pool the perception grid by this factor before the head (1 = none)


@dataclass(frozen=True)
class DPConfig:
    """Diffusion Policy head (Chi et al. 2023): 1-D conv UNet with FiLM, DDPM train / DDIM sample."""

    down_dims: tuple[int, ...] = (64, 128, 256)
    kernel_size: int = 5
    n_groups: int = 8
    cond_dim: int = 256  # width of the flattened-observation feature that FiLM conditions on
    train_steps: int = 100
    inference_steps: int = 4  # DDIM steps at inference (the paper's fast setting; 100 = slow)
    ema_decay: float = 0.995  # cap of the warm-up EMA decay 1 - (1 + step)^-0.75
    token_pool: int = 2
    horizon: int | None = None  # denoised length; None = n_obs_steps - 1 + chunk rounded up to 2^(levels-1)
    step_embed_dim: int = 128  # diffusion-step embedding width
    token_dim: int = 64  # width of the O_t tokens (perception, wrist, state) before flattening
    token_code: int = 8  # per-token width after compression, flattened over all O_t tokens
    clip_sample: bool = True  # clip the predicted x0 to [-1, 1] (min/max-normalised actions)
    ddim_eta: float = 0.0  # 0 = deterministic DDIM (only the initial noise is random)
    use_ema: bool = True  # keep EMA weights and use them for inference


@dataclass(frozen=True)
class PolicyConfig:
    """A whole policy: perception + wrist + state embedding + head."""

    name: str = "stereopatch_act"
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    wrist: WristConfig = field(default_factory=WristConfig)
    head: HeadKind = "act"
    act: ACTConfig = field(default_factory=ACTConfig)
    dp: DPConfig = field(default_factory=DPConfig)
    state_dim: int = 4
    action_dim: int = 4
    chunk: int = 10  # H_chunk, predicted actions per inference
    n_obs_steps: int = 1
    n_action_steps: int = 5  # executed per chunk when not ensembling
    temporal_ensemble: float | None = 0.01  # ACT temporal ensembling k; None = chunk queue
    # state/action normalisation: "auto" = mean/std for ACT, min/max to [-1, 1] for DP
    normalization: Literal["auto", "meanstd", "minmax"] = "auto"


def compact_perception(variant: str = "stereopatch", grid: tuple[int, int] = (10, 20)) -> PerceptionConfig:
    """Compact stand-in encoders on ``grid``; images are ``grid * 16`` pixels."""
    H_p, W_p = grid
    return PerceptionConfig(variant=variant, grid=(H_p, W_p), image_size=(H_p * 16, W_p * 16))  # type: ignore[arg-type]


def paper_perception(variant: str = "stereopatch", dinov3_path: str | None = None,
                     defm_path: str | None = None) -> PerceptionConfig:
    """The paper's encoders: DINOv3 ViT-S/16 at 640x320 and DeFM ViT-S/14 at 560x280 (20x40 grid)."""
    return PerceptionConfig(
        variant=variant,  # type: ignore[arg-type]
        grid=(20, 40),
        image_size=(320, 640),
        rgb=EncoderConfig(kind="dinov3", path=dinov3_path, patch=16),
        depth=EncoderConfig(kind="defm", path=defm_path, variant="vits14", patch=14),
        fusion=FusionConfig(width=128, heads=4),
    )


PRESETS: dict[str, PolicyConfig] = {
    "compact": PolicyConfig(),
    "paper": PolicyConfig(perception=paper_perception(), act=ACTConfig(d_model=256, dec_layers=7, enc_layers=4)),
}


def get_preset(name: str) -> PolicyConfig:
    """A named preset (``compact`` or ``paper``); unknown names list the known ones."""
    try:
        return PRESETS[name]
    except KeyError:
        raise KeyError(f"unknown preset {name!r}; known presets: {', '.join(sorted(PRESETS))}") from None


# ----------------------------------------------------------------------------------------------
# JSON round trip


def to_dict(cfg: Any) -> dict[str, Any]:
    """A dataclass config as JSON-ready dict (tuples become lists)."""
    return _jsonify(dataclasses.asdict(cfg))


def _jsonify(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonify(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonify(v) for v in x]
    return x


def from_dict(cls: type, d: dict[str, Any]) -> Any:
    """Build dataclass ``cls`` from a dict made by ``to_dict``; unknown keys are an error."""
    if not isinstance(d, dict):
        raise ValueError(f"{cls.__name__}: expected an object, got {type(d).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - names
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown config keys {sorted(unknown)}")
    kwargs = {k: _coerce(hints[k], v, f"{cls.__name__}.{k}") for k, v in d.items()}
    return cls(**kwargs)


def _coerce(tp: Any, v: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, v)
    if origin is tuple:
        return tuple(v)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if v is None:
            return None
        if len(args) == 1:
            return _coerce(args[0], v, where)
        return v
    if origin is Literal:
        if v not in typing.get_args(tp):
            raise ValueError(f"{where}: {v!r} is not one of {typing.get_args(tp)}")
        return v
    return v
