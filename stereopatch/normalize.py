"""State and action normalisation from dataset statistics (stored beside a checkpoint in stats.json).

Two schemes, chosen per policy by ``PolicyConfig.normalization`` (``"auto"`` picks the head's own):

- ``meanstd`` (ACT, as in Zhao et al.): ``x_n = (x - mean) / std`` with ``std`` clamped to >= 1e-2
  so a constant dimension cannot blow up;
- ``minmax`` (Diffusion Policy, as in Chi et al.): ``[min, max]`` mapped linearly to ``[-1, 1]``; a
  dimension whose range is below 1e-4 maps its midpoint to 0 with scale 1. DP clips its predicted
  x0 to ``[-1, 1]``, so sampled actions stay inside the demonstrated range.

State and actions always use the same scheme. The statistics record all four moments (mean, std,
min, max), so either scheme can be used from the same ``stats.json``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

STATS_SCHEMA = 1
STD_MIN = 1e-2
RANGE_MIN = 1e-4
MODES = ("meanstd", "minmax")


@dataclass(frozen=True)
class FieldStats:
    """Per-dimension statistics of one quantity (``(D,)`` float64 lists, robot units)."""

    mean: tuple[float, ...]
    std: tuple[float, ...]
    min: tuple[float, ...]
    max: tuple[float, ...]

    @property
    def dim(self) -> int:
        return len(self.mean)

    @classmethod
    def from_array(cls, x: np.ndarray) -> "FieldStats":
        """Statistics over every leading axis of ``x (..., D)``; non-finite rows are an error."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim < 1 or x.size == 0:
            raise ValueError(f"statistics need a non-empty (..., D) array, got shape {x.shape}")
        x = x.reshape(-1, x.shape[-1])
        if not np.isfinite(x).all():
            raise ValueError("statistics: the data contain NaN or inf")
        return cls(tuple(x.mean(0)), tuple(x.std(0)), tuple(x.min(0)), tuple(x.max(0)))

    @classmethod
    def identity(cls, dim: int) -> "FieldStats":
        """Statistics that make both schemes the identity (mean 0, std 1, range [-1, 1])."""
        return cls((0.0,) * dim, (1.0,) * dim, (-1.0,) * dim, (1.0,) * dim)

    def to_dict(self) -> dict[str, list[float]]:
        return {k: [float(v) for v in getattr(self, k)] for k in ("mean", "std", "min", "max")}

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str) -> "FieldStats":
        try:
            vals = {k: tuple(float(v) for v in d[k]) for k in ("mean", "std", "min", "max")}
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{where}: needs lists 'mean', 'std', 'min', 'max' of numbers ({e})") from None
        dims = {len(v) for v in vals.values()}
        if len(dims) != 1:
            raise ValueError(f"{where}: mean/std/min/max have different lengths {sorted(dims)}")
        if not all(np.isfinite(v).all() for v in vals.values()):
            raise ValueError(f"{where}: statistics must be finite")
        return cls(**vals)


@dataclass(frozen=True)
class NormStats:
    """Dataset statistics of robot state ``(S,)`` and actions ``(A,)``."""

    state: FieldStats
    action: FieldStats
    n_samples: int = 0

    @classmethod
    def from_arrays(cls, states: np.ndarray, actions: np.ndarray) -> "NormStats":
        """From ``states (..., S)`` and ``actions (..., A)`` in robot units (every frame of the data)."""
        s = np.asarray(states)
        return cls(FieldStats.from_array(s), FieldStats.from_array(actions), int(s.reshape(-1, s.shape[-1]).shape[0]))

    @classmethod
    def identity(cls, state_dim: int, action_dim: int) -> "NormStats":
        return cls(FieldStats.identity(state_dim), FieldStats.identity(action_dim), 0)

    def to_dict(self) -> dict[str, Any]:
        return {"schema": STATS_SCHEMA, "n_samples": self.n_samples, "state": self.state.to_dict(),
                "action": self.action.to_dict()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "NormStats":
        if not isinstance(d, dict):
            raise ValueError("stats: expected a JSON object")
        if d.get("schema") != STATS_SCHEMA:
            raise ValueError(f"stats: unknown schema {d.get('schema')!r} (this version reads schema {STATS_SCHEMA})")
        for k in ("state", "action"):
            if k not in d:
                raise ValueError(f"stats: missing the {k!r} statistics")
        return cls(FieldStats.from_dict(d["state"], "stats.state"), FieldStats.from_dict(d["action"], "stats.action"),
                   int(d.get("n_samples", 0)))

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> "NormStats":
        return cls.from_dict(json.loads(Path(path).read_text()))


def resolve_mode(normalization: str, head: str) -> str:
    """``auto`` -> ``meanstd`` for ACT, ``minmax`` for DP; explicit modes pass through."""
    if normalization == "auto":
        return "meanstd" if head == "act" else "minmax"
    if normalization not in MODES:
        raise ValueError(f"unknown normalization {normalization!r}; known: auto, {', '.join(MODES)}")
    return normalization


def _affine(fs: FieldStats, mode: str) -> tuple[torch.Tensor, torch.Tensor]:
    """``(offset, scale)`` with ``x_n = (x - offset) * scale``."""
    if mode == "meanstd":
        offset = np.asarray(fs.mean)
        scale = 1.0 / np.maximum(np.asarray(fs.std), STD_MIN)
    else:
        lo, hi = np.asarray(fs.min), np.asarray(fs.max)
        rng = hi - lo
        offset = (lo + hi) / 2
        scale = np.where(rng < RANGE_MIN, 1.0, 2.0 / np.maximum(rng, RANGE_MIN))
    return torch.tensor(offset, dtype=torch.float32), torch.tensor(scale, dtype=torch.float32)


class Normalizer(nn.Module):
    """Affine maps robot units <-> normalised units for state ``(..., S)`` and actions ``(..., A)``.

    The buffers are not persistent: the statistics live in stats.json, not in model.safetensors.
    """

    def __init__(self, stats: NormStats, mode: str):
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"unknown normalization mode {mode!r}; known: {', '.join(MODES)}")
        self.mode = mode
        for name in ("s_off", "s_scale", "a_off", "a_scale"):
            self.register_buffer(name, torch.zeros(0), persistent=False)
        self.set_stats(stats)

    def set_stats(self, stats: NormStats) -> None:
        dev = self.s_off.device
        self.stats = stats
        self.s_off, self.s_scale = (t.to(dev) for t in _affine(stats.state, self.mode))
        self.a_off, self.a_scale = (t.to(dev) for t in _affine(stats.action, self.mode))

    def normalize_state(self, s: torch.Tensor) -> torch.Tensor:
        return (s - self.s_off) * self.s_scale

    def normalize_action(self, a: torch.Tensor) -> torch.Tensor:
        return (a - self.a_off) * self.a_scale

    def unnormalize_action(self, a: torch.Tensor) -> torch.Tensor:
        return a / self.a_scale + self.a_off
