"""State and action normalisation from dataset statistics (stored beside a checkpoint in stats.json).

Two schemes, chosen per policy by ``PolicyConfig.normalization`` (``"auto"`` picks the head's own):

- ``meanstd`` (ACT, as in Zhao et al.): ``x_n = (x - mean) / std`` with ``std`` floored at 1e-2
  so a (nearly) constant dimension cannot blow up;
- ``minmax`` (Diffusion Policy, as in Chi et al.): ``[min, max]`` mapped linearly to ``[-1, 1]``; a
  dimension whose range is below 1e-4 maps its midpoint to 0 with scale 1. DP clips its predicted
  x0 to ``[-1, 1]``, so sampled actions stay inside the demonstrated range.

State and actions always use the same scheme. The statistics record all four moments (mean, std,
min, max), so either scheme can be used from the same ``stats.json``.

Statistics are validated whenever they are built (``__post_init__``: from data, from JSON or by
hand); a violation raises ``StatsError`` naming the field and dimension (``action.std[0]: ...``):
every value finite, the four lists of one length >= 1, ``std >= 0``, ``min <= max``, ``mean``
inside ``[min, max]``. A dimension is *constant* when its recorded ``min == max``; only a constant
dimension may have ``std == 0`` (and it must: up to rounding). A zero or negative ``std`` anywhere
else is an error, never silently clamped.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from stereopatch.core.validation import DataError, check_int, check_keys, check_mapping, check_numbers, shown

STATS_SCHEMA = 1
STD_MIN = 1e-2
RANGE_MIN = 1e-4
MODES = ("meanstd", "minmax")
MOMENTS = ("mean", "std", "min", "max")


class StatsError(DataError):
    """Invalid normalisation statistics; the message names the field (``action.std[0]``)."""


@dataclass(frozen=True)
class FieldStats:
    """Per-dimension statistics of one quantity (``(D,)`` float64 lists, robot units)."""

    mean: tuple[float, ...]
    std: tuple[float, ...]
    min: tuple[float, ...]
    max: tuple[float, ...]

    def __post_init__(self) -> None:
        try:
            vals = {k: check_numbers(getattr(self, k), k, min_length=1) for k in MOMENTS}
        except DataError as e:
            raise StatsError(e.problem, field=e.field) from None
        dims = {k: len(v) for k, v in vals.items()}
        if len(set(dims.values())) != 1:
            raise StatsError(f"mean/std/min/max must have one length, got {dims}")
        for k, v in vals.items():
            object.__setattr__(self, k, v)
        for d, (mu, sd, lo, hi) in enumerate(zip(*(vals[k] for k in MOMENTS))):
            tol = 1e-6 * max(1.0, abs(lo), abs(hi))
            if sd < 0:
                raise StatsError(f"a standard deviation must be >= 0, got {sd}", field=f"std[{d}]")
            if lo > hi:
                raise StatsError(f"min {lo} is above max {hi}", field=f"min[{d}]")
            if not lo - tol <= mu <= hi + tol:
                raise StatsError(f"mean {mu} lies outside [min, max] = [{lo}, {hi}]", field=f"mean[{d}]")
            if sd == 0 and lo < hi:
                raise StatsError(f"std is 0 but min {lo} < max {hi}: only a constant dimension (min == max) may "
                                 f"have std 0", field=f"std[{d}]")
            if lo == hi and sd > tol:
                raise StatsError(f"std is {sd} but min == max == {lo}: a constant dimension has std 0",
                                 field=f"std[{d}]")

    @property
    def dim(self) -> int:
        return len(self.mean)

    @property
    def constant(self) -> tuple[bool, ...]:
        """Per dimension: the data never varied (``min == max``)."""
        return tuple(lo == hi for lo, hi in zip(self.min, self.max))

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
    def from_dict(cls, d: Any, where: str) -> "FieldStats":
        """From ``{"mean": [...], "std": [...], "min": [...], "max": [...]}``; errors name ``where.field``."""
        try:
            check_mapping(d, None)
            check_keys(d, None, MOMENTS, required=MOMENTS)
            return cls(**{k: d[k] for k in MOMENTS})
        except DataError as e:
            raise StatsError(e.problem, field=e.field).locate(prefix=where) from None


@dataclass(frozen=True)
class NormStats:
    """Dataset statistics of robot state ``(S,)`` and actions ``(A,)``."""

    state: FieldStats
    action: FieldStats
    n_samples: int = 0

    def __post_init__(self) -> None:
        for k in ("state", "action"):
            if not isinstance(getattr(self, k), FieldStats):
                raise StatsError(f"expected FieldStats, got {shown(getattr(self, k))}", field=k)
        try:
            object.__setattr__(self, "n_samples", check_int(self.n_samples, "n_samples", min=0))
        except DataError as e:
            raise StatsError(e.problem, field=e.field) from None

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
    def from_dict(cls, d: Any) -> "NormStats":
        """From the ``stats.json`` object; StatsError names the field (``action.std[0]``, ``n_samples``)."""
        if not isinstance(d, dict):
            raise StatsError(f"expected a JSON object, got {shown(d)}")
        if d.get("schema") != STATS_SCHEMA:
            raise StatsError(f"unknown schema {d.get('schema')!r} (this version reads schema {STATS_SCHEMA})",
                             field="schema")
        try:
            check_keys(d, None, ("schema", "n_samples", "state", "action"), required=("state", "action"))
        except DataError as e:
            raise StatsError(e.problem) from None
        return cls(FieldStats.from_dict(d["state"], "state"), FieldStats.from_dict(d["action"], "action"),
                   d.get("n_samples", 0))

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
