"""Random-weight real-architecture encoders written to local files, for benchmarks and tests.

They exercise the real loading code (``DINOv3Encoder`` from a model directory, ``DeFMEncoder`` from a
strictly checked ``.pth``) at the real sizes, so timing figures are meaningful without downloading
anything; their features are meaningless.
"""

from __future__ import annotations

from pathlib import Path

import torch

# transformers DINOv3ViTConfig fields of the released ViT-S/16 (docs/model.md)
DINOV3_SIZES = {
    "vits16": dict(hidden_size=384, intermediate_size=1536, num_hidden_layers=12, num_attention_heads=6,
                   num_register_tokens=4, patch_size=16),
    "tiny": dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                 num_register_tokens=4, patch_size=16),
}


def save_random_dinov3(directory: str | Path, size: str = "vits16", seed: int = 0) -> Path:
    """Save a randomly initialised ``DINOv3ViTModel`` of ``size`` to ``directory``; returns it."""
    import transformers

    torch.manual_seed(seed)
    model = transformers.DINOv3ViTModel(transformers.DINOv3ViTConfig(**DINOV3_SIZES[size]))
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(d)
    return d


def save_random_defm(path: str | Path, variant: str = "vits14", seed: int = 0) -> Path:
    """Save random weights in the official DeFM state-dict layout of ``variant`` to ``path``."""
    from .defm import official_layout, resolve_spec

    spec = resolve_spec(variant)
    g = torch.Generator().manual_seed(seed)
    state = {k: torch.randn(s, generator=g) * 0.02 for k, s in official_layout(spec).items()}
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    torch.save(state, p)
    return p


def tiny_paper_perception(directory: str | Path, grid: tuple[int, int] = (20, 40), seed: int = 0):
    """The ``paper`` preset's perception on *tiny* random DINOv3 / DeFM models of the real structure
    (patch 16 / 14, registers, SwiGLU, the strict loaders) saved under ``directory``: the paper's code
    paths at test speed. Returns the PerceptionConfig."""
    import dataclasses

    from stereopatch.core.config import paper_perception

    d = Path(directory)
    dv3 = save_random_dinov3(d / "dinov3_tiny", size="tiny", seed=seed)
    defm = save_random_defm(d / "defm_vit_tiny14.pth", variant="tiny14", seed=seed)
    per = paper_perception(dinov3_path=str(dv3), defm_path=str(defm))
    return dataclasses.replace(per, grid=tuple(grid), depth=dataclasses.replace(per.depth, variant="tiny14"))


def paper_perception_with(directory: str | Path, dinov3: str | None = None, defm: str | None = None):
    """The ``paper`` preset's perception on the given DINOv3 directory / DeFM ``.pth``; whichever is
    not given is replaced by random weights of the real architecture saved under ``directory``.

    Returns ``(PerceptionConfig, random_weights)`` where ``random_weights`` is True when either
    encoder is random (timings meaningful, features not)."""
    from stereopatch.core.config import paper_perception

    d = Path(directory)
    random_weights = not (dinov3 and defm)
    dinov3 = dinov3 or str(save_random_dinov3(d / "dinov3", size="vits16"))
    defm = defm or str(save_random_defm(d / "defm.pth", variant="vits14"))
    return paper_perception(dinov3_path=dinov3, defm_path=defm), random_weights
