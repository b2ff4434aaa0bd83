"""Perception: frozen encoders + trainable projections + StereoPatch fusion or a control variant.

Split in two so frozen work can be cached (docs/data.md, the frozen-feature cache):

- ``features(rgb, depth)`` runs only frozen, parameter-free-to-train parts and returns a dict of
  feature tensors (``{"rgb": (B, N_p, C_R), "depth": (B, N_p, C_D)}``, or ``{"raw": ...}`` for the raw
  RGB-D control); it is deterministic in its inputs, so its output can be cached on disk.
- ``tokens(feats, capture)`` runs the trainable part and returns ``(T (B, N_out, C), Trace | None)``.

``forward(rgb, depth, capture)`` does both. Inputs are torch tensors: ``rgb (B, H, W, 3) uint8``,
``depth (B, H, W) float32`` metres with 0 / non-finite = invalid.
"""

from __future__ import annotations

import time

import torch
from torch import nn

from stereopatch.core.config import PerceptionConfig
from stereopatch.core.device import sync
from stereopatch.core.linear import check_backend, dense, use_onednn
from stereopatch.model.controls import AppearanceOnly, GeometryOnly, LateConcat, PatchMLP, RawRGBDEmbed, RawRGBDPatches
from stereopatch.encoders import FrozenEncoder, build_encoder
from stereopatch.model.fusion import StereoPatchFusion
from stereopatch.core.types import ShapeError, Trace

_USES = {  # variant -> (uses RGB encoder, uses depth encoder)
    "stereopatch": (True, True),
    "appearance": (True, False),
    "geometry": (False, True),
    "rgbd": (False, False),
    "late_concat": (True, True),
    "patch_mlp": (True, True),
}


def uses_encoders(variant: str) -> tuple[bool, bool]:
    """Whether a perception variant runs the frozen ``(RGB, depth)`` encoders."""
    if variant not in _USES:
        raise ValueError(f"unknown perception variant {variant!r}; known: {', '.join(_USES)}")
    return _USES[variant]


class Perception(nn.Module):
    """Observation images -> observation tokens for the policy head (see module docstring)."""

    linear_backend = "aten"  # the projections' and the fusion's linear layers at inference (set_linear_backend)

    def __init__(self, cfg: PerceptionConfig, rgb_encoder: FrozenEncoder | None = None,
                 depth_encoder: FrozenEncoder | None = None):
        super().__init__()
        if cfg.variant not in _USES:
            raise ValueError(f"unknown perception variant {cfg.variant!r}; known: {', '.join(_USES)}")
        self.cfg = cfg
        self.variant = cfg.variant
        self.grid = (int(cfg.grid[0]), int(cfg.grid[1]))
        C = cfg.fusion.width
        self.out_dim = C
        use_rgb, use_depth = _USES[cfg.variant]
        self.rgb_encoder = (rgb_encoder or build_encoder(cfg.rgb, self.grid)) if use_rgb else None
        self.depth_encoder = (depth_encoder or build_encoder(cfg.depth, self.grid)) if use_depth else None
        for name, enc in (("RGB", self.rgb_encoder), ("depth", self.depth_encoder)):
            if enc is not None and tuple(enc.grid) != self.grid:
                raise ShapeError(f"{name} encoder is built for a {enc.grid[0]}x{enc.grid[1]} lattice but the "
                                 f"perception grid is {self.grid[0]}x{self.grid[1]}: both branches must share one grid")
        self.proj_rgb = nn.Linear(self.rgb_encoder.out_dim, C) if use_rgb else None  # Pi_R
        self.proj_depth = nn.Linear(self.depth_encoder.out_dim, C) if use_depth else None  # Pi_D
        self.raw = RawRGBDPatches(self.grid, depth_scale=cfg.depth.depth_scale) if cfg.variant == "rgbd" else None
        self.fusion = StereoPatchFusion(cfg.fusion, self.grid) if cfg.variant == "stereopatch" else None
        makers = {
            "stereopatch": lambda: None,
            "appearance": AppearanceOnly,
            "geometry": GeometryOnly,
            "rgbd": lambda: RawRGBDEmbed(self.raw.out_dim, C),
            "late_concat": lambda: LateConcat(C),
            "patch_mlp": lambda: PatchMLP(C),
        }
        self.control = makers[cfg.variant]()

    @property
    def n_tokens(self) -> int:
        """Number of output tokens: N_p, or 2 N_p for late concat."""
        N = self.grid[0] * self.grid[1]
        return 2 * N if self.variant == "late_concat" else N

    @property
    def token_groups(self) -> int:
        """How many grid-shaped groups of N_p tokens the output holds (2 for late concat)."""
        return 2 if self.variant == "late_concat" else 1

    def set_encoder_precision(self, precision: str) -> None:
        """Set every frozen encoder's precision (``FrozenEncoder.set_precision``; ``int8``: the ViTs'
        dynamically quantised CPU path). The feature-cache and memo keys follow (``precision_used``)."""
        for enc in (self.rgb_encoder, self.depth_encoder):
            if enc is not None:
                enc.set_precision(precision)

    def set_linear_backend(self, backend: str) -> None:
        """``aten`` (the default) or ``onednn``: the projections Pi_R / Pi_D and every StereoPatch fusion
        block's linear layers on oneDNN kernels at inference (``StereoPatchFusion.set_linear_backend``;
        eval mode, autograd off, float32 on the CPU). The controls' own layers keep ``aten``."""
        self.linear_backend = check_backend(backend, "fusion")
        if self.fusion is not None:
            self.fusion.set_linear_backend(backend)

    def _project(self, feats: dict[str, torch.Tensor]) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """``(R0, D0)``: the projected fields (None for a branch the variant does not use)."""
        out = []
        for key, lin in (("rgb", self.proj_rgb), ("depth", self.proj_depth)):
            x = feats[key] if lin is not None else None
            out.append(None if x is None else dense(x, lin, use_onednn(self.linear_backend, x, self.training)))
        return out[0], out[1]

    def trainable_parameters(self):
        return [p for p in self.parameters() if p.requires_grad]

    # -- frozen part -----------------------------------------------------------------------------
    def check_images(self, rgb: torch.Tensor, depth: torch.Tensor) -> None:
        if rgb.ndim != 4 or rgb.shape[-1] != 3:
            raise ShapeError(f"rgb must be (B, H, W, 3), got {tuple(rgb.shape)}")
        if depth.ndim != 3 or tuple(depth.shape) != tuple(rgb.shape[:3]):
            raise ShapeError(f"depth must be (B, H, W) registered to rgb {tuple(rgb.shape[:3])}, "
                             f"got {tuple(depth.shape)}")
        H, W = rgb.shape[1:3]
        H_p, W_p = self.grid
        if abs(H * W_p - W * H_p) > 0.02 * W * H_p:
            raise ShapeError(f"image {W}x{H} does not have the aspect ratio of the {H_p}x{W_p} patch grid; "
                             f"expected width/height = {W_p / H_p:.3f}")

    @torch.no_grad()
    def features(self, rgb: torch.Tensor, depth: torch.Tensor, timing: dict | None = None) -> dict[str, torch.Tensor]:
        """Frozen features (cacheable). ``timing`` (if given) receives ``rgb_encoder`` / ``depth_encoder``
        milliseconds."""
        self.check_images(rgb, depth)
        out: dict[str, torch.Tensor] = {}
        if self.rgb_encoder is not None:
            t = time.perf_counter()
            out["rgb"] = self.rgb_encoder(rgb)  # (B, N_p, C_R)
            if timing is not None:
                sync(rgb.device)  # GPU work is asynchronous: the stage ends when it has run
                timing["rgb_encoder"] = (time.perf_counter() - t) * 1e3
        if self.depth_encoder is not None:
            t = time.perf_counter()
            out["depth"] = self.depth_encoder(depth)  # (B, N_p, C_D)
            if timing is not None:
                sync(depth.device)
                timing["depth_encoder"] = (time.perf_counter() - t) * 1e3
        if self.raw is not None:
            out["raw"] = self.raw(rgb, depth)  # (B, N_p, 5 c^2)
        return out

    # -- trainable part --------------------------------------------------------------------------
    def tokens(self, feats: dict[str, torch.Tensor], capture: bool = False,
               timing: dict | None = None) -> tuple[torch.Tensor, Trace | None]:
        """Trainable part: projections + fusion / control -> ``(T (B, N_out, C), Trace | None)``."""
        t = time.perf_counter()
        R0, D0 = self._project(feats)  # (B, N_p, C) each
        extras = {"alpha": [], "b_row": [], "b_col": []}
        if self.fusion is not None:
            T, extras = self.fusion(R0, D0, capture=capture)
        elif self.raw is not None:
            T = self.control(feats["raw"])
        else:
            T = self.control(R0, D0)
        if timing is not None:
            sync(T.device)
            timing["fusion"] = (time.perf_counter() - t) * 1e3
        trace = None
        if capture:
            trace = Trace(grid=self.grid, alpha=extras["alpha"], b_row=extras["b_row"], b_col=extras["b_col"],
                          R0=None if R0 is None else R0.detach(), D0=None if D0 is None else D0.detach(),
                          T_sp=T.detach())
        return T, trace

    @property
    def splits_modalities(self) -> bool:
        """Whether the frozen features keep RGB and depth apart (all variants but the raw RGB-D
        control), so that :meth:`tokens_indexed` can combine them freely."""
        return self.raw is None

    def tokens_indexed(self, feats: dict[str, torch.Tensor], rgb_index: torch.Tensor,
                       depth_index: torch.Tensor) -> torch.Tensor:
        """Fast-path tokens of rows that combine distinct frozen fields: row b takes the RGB features
        ``feats["rgb"][rgb_index[b]]`` and the depth features ``feats["depth"][depth_index[b]]``.

        Equals ``tokens({"rgb": rgb[rgb_index], "depth": depth[depth_index]})[0]`` up to float rounding
        (``(B, N_out, C)``); projections run once per distinct field, and StereoPatch fusion runs its
        single-modality work once per distinct field too (``StereoPatchFusion.forward_indexed``).
        """
        if not self.splits_modalities:
            raise ValueError("the raw RGB-D control mixes RGB and depth in its frozen features; "
                             "its rows cannot be combined from separate fields")
        R0, D0 = self._project(feats)  # (U_r, N_p, C), (U_d, N_p, C)
        if self.fusion is not None:
            return self.fusion.forward_indexed(R0, D0, rgb_index, depth_index)
        R = None if R0 is None else R0[torch.as_tensor(rgb_index, dtype=torch.long, device=R0.device)]
        D = None if D0 is None else D0[torch.as_tensor(depth_index, dtype=torch.long, device=D0.device)]
        return self.control(R, D)

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor, capture: bool = False,
                timing: dict | None = None) -> tuple[torch.Tensor, Trace | None]:
        return self.tokens(self.features(rgb, depth, timing), capture=capture, timing=timing)
