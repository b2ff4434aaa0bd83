"""Action-response saliency of the perception and wrist tokens (docs/diagnostics.md, paper RQ4).

For the predicted (normalised) action chunk ``A_hat (H_chunk, A)`` of one frame and every token
``u_i`` of ``T_sp`` and of the wrist tokens:

    s_i = || u_i * grad_{u_i} (0.5 * ||A_hat||_F^2) ||_1

computed with one backward pass. ``A_hat`` is a differentiable function of the tokens given by the
policy (for Diffusion Policy: the whole DDIM chain run from a fixed initial noise, so the gradient
flows through every denoising step). By default ``A_hat`` is in normalised action units (the head's
own output space, where every action dimension has comparable scale); ``units="raw"`` scores the
chunk in robot units instead.

Maps: the ``G * N_p`` perception scores are reshaped to ``(G, H_p, W_p)`` (``G = 2`` for the late
concat control: its RGB and depth token groups), the wrist scores to a square grid when ``N_w`` is a
square. ``upsample`` brings a grid map to image size, ``bilinear`` (cell values at cell centres,
``align_corners=False``, the default for overlays) or ``nearest`` (constant per cell, exact cell
boundaries). ``normalized`` maps are divided by their own maximum (so each map is independently
normalised to [0, 1] with 0 still meaning no response).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import torch
import torch.nn.functional as F

TokenFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def token_saliency(fn: TokenFn, T_sp: torch.Tensor, wrist: torch.Tensor
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``s_i`` for every perception and wrist token with one backward pass.

    ``fn(T_sp (B, N, C), wrist (B, N_w, C_w)) -> A_hat (B, H_chunk, A)`` must be differentiable.
    Batch items are independent, so the gradient of the summed objective gives each item its own
    scores. Returns ``(s_T (B, N), s_wrist (B, N_w), objective (B,), A_hat (B, H_chunk, A))``.
    """
    # keep float64 inputs float64 (finite-difference checks), lift anything else to float32
    u = T_sp.detach().clone()
    w = wrist.detach().clone()
    u = (u if u.dtype == torch.float64 else u.float()).requires_grad_(True)
    w = (w if w.dtype == torch.float64 else w.float()).requires_grad_(True)
    with torch.enable_grad():
        A = fn(u, w)  # (B, H_chunk, A)
        obj = 0.5 * (A ** 2).flatten(1).sum(1)  # (B,)
        g_u, g_w = torch.autograd.grad(obj.sum(), (u, w), allow_unused=True)
    g_u = torch.zeros_like(u) if g_u is None else g_u
    g_w = torch.zeros_like(w) if g_w is None else g_w
    s_T = (u.detach() * g_u).abs().sum(-1)  # (B, N)
    s_w = (w.detach() * g_w).abs().sum(-1)  # (B, N_w)
    return (s_T.cpu().numpy().astype(np.float64), s_w.cpu().numpy().astype(np.float64),
            obj.detach().cpu().numpy().astype(np.float64), A.detach().cpu().numpy())


def upsample(grid_map: np.ndarray, image_hw: tuple[int, int], mode: str = "bilinear") -> np.ndarray:
    """``(..., h, w)`` map -> ``(..., H, W)`` float32 at image size; ``mode`` bilinear or nearest."""
    if mode not in ("bilinear", "nearest"):
        raise ValueError(f"upsampling mode must be 'bilinear' or 'nearest', got {mode!r}")
    m = np.asarray(grid_map, dtype=np.float32)
    lead = m.shape[:-2]
    x = torch.from_numpy(np.ascontiguousarray(m.reshape(-1, 1, *m.shape[-2:])))
    kw = {"align_corners": False} if mode == "bilinear" else {}
    y = F.interpolate(x, size=tuple(int(s) for s in image_hw), mode=mode, **kw)
    return y.numpy().reshape(*lead, int(image_hw[0]), int(image_hw[1]))


def normalize_map(m: np.ndarray) -> np.ndarray:
    """``m / max(m)`` (each call independently); an all-zero map stays zero."""
    m = np.asarray(m, dtype=np.float64)
    top = float(np.max(m)) if m.size else 0.0
    return (m / top if top > 0 else np.zeros_like(m)).astype(np.float32)


def _wrist_grid(n: int) -> tuple[int, int]:
    r = int(round(math.sqrt(n)))
    return (r, r) if r * r == n else (1, n)


@dataclass
class Saliency:
    """Saliency of one frame.

    perception  (G, H_p, W_p) float64 s_i of the T_sp tokens (G token groups, 1 except late concat)
    wrist       (N_w,) float64 s_i of the wrist tokens
    grid        (H_p, W_p); image_hw (H, W) of the reference image
    objective   0.5 ||A_hat||_F^2 in the chosen units
    """

    perception: np.ndarray
    wrist: np.ndarray
    grid: tuple[int, int]
    image_hw: tuple[int, int]
    objective: float
    units: str = "normalized"
    extras: dict[str, Any] = field(default_factory=dict)

    @property
    def map(self) -> np.ndarray:
        """``(H_p, W_p)``: the perception map summed over token groups (the support response)."""
        return self.perception.sum(0)

    def wrist_map(self) -> np.ndarray:
        """Wrist scores on a square grid ``(r, r)`` when N_w is a square, else ``(1, N_w)``."""
        return self.wrist.reshape(_wrist_grid(len(self.wrist)))

    def overlay(self, mode: str = "bilinear", normalized: bool = True) -> np.ndarray:
        """``(G, H, W)`` perception maps at image size, each independently normalised by default."""
        up = upsample(self.perception, self.image_hw, mode)
        return np.stack([normalize_map(m) for m in up]) if normalized else up

    def to_dict(self, include_maps: bool = True) -> dict[str, Any]:
        total = float(self.perception.sum() + self.wrist.sum())
        d: dict[str, Any] = {
            "grid": list(self.grid), "image_hw": list(self.image_hw), "units": self.units,
            "objective": self.objective, "groups": int(self.perception.shape[0]),
            "perception_total": float(self.perception.sum()), "wrist_total": float(self.wrist.sum()),
            "wrist_fraction": float(self.wrist.sum()) / total if total > 0 else 0.0,
            "peak_cell": [int(i) for i in np.unravel_index(int(np.argmax(self.map)), self.grid)],
        }
        if include_maps:
            d["perception"] = self.perception.tolist()
            d["perception_normalized"] = [normalize_map(m).tolist() for m in self.perception]
            d["wrist"] = self.wrist.tolist()
        d.update(self.extras)
        return d


def saliency_from_tokens(fn: TokenFn, T_sp: torch.Tensor, wrist: torch.Tensor, grid: tuple[int, int],
                         image_hw: tuple[int, int], units: str = "normalized") -> list[Saliency]:
    """:func:`token_saliency` reshaped into one :class:`Saliency` per batch item."""
    s_T, s_w, obj, _ = token_saliency(fn, T_sp, wrist)
    N_p = grid[0] * grid[1]
    if s_T.shape[1] % N_p:
        raise ValueError(f"{s_T.shape[1]} perception tokens do not tile the {grid[0]}x{grid[1]} grid")
    G = s_T.shape[1] // N_p
    out = []
    for b in range(s_T.shape[0]):
        out.append(Saliency(perception=s_T[b].reshape(G, *grid), wrist=s_w[b], grid=tuple(grid),
                            image_hw=tuple(image_hw), objective=float(obj[b]), units=units))
    return out
