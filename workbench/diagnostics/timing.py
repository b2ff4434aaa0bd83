"""Latency budget: warm batch-1 latency per stage against a control rate (docs/diagnostics.md, paper RQ5).

Each stage is timed on its own, warm (``warmup`` untimed runs first), at batch 1, ``reps`` times;
a stage reports p50 and p95 in milliseconds. The serial sums ``sum p50`` and ``sum p95`` estimate
the inference budget of one control step (as the paper does: summing percentiles is an estimate,
not the percentile of the sum). Against a control rate ``control_hz`` (default 30 Hz):
``budget_ms = 1000 / control_hz``, ``headroom_ms = budget_ms - serial_p95_ms`` (and the p50 one),
``fits = serial_p95_ms <= budget_ms``.

Stages: ``stereo_depth`` (OpenCV StereoSGBM on the frame's stereo pair through
``stereopatch.data.depth``; skipped for frames without a right image), ``rgb_encoder``,
``depth_encoder``, ``fusion`` (projections + fusion or the control), ``head`` (wrist encoder, state
embedding, observation sequence and the action head; for DP one budget per DDIM step count).

This module holds the generic pieces (timing, budgets, the stereo stage); a policy's profile is
``engine.profile_policy`` (any policy with the per-stage latency capability), the StereoPatch
stages ``stereopatch_paths.stereopatch_profile``.
"""

from __future__ import annotations

import time
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np


def time_ms(fn: Callable[[], Any], reps: int = 20, warmup: int = 3,
            sync: Callable[[], Any] | None = None, hold: AbstractContextManager | None = None) -> list[float]:
    """Wall-clock milliseconds of ``reps`` calls of ``fn`` after ``warmup`` untimed calls; ``sync``
    (e.g. ``torch.cuda.synchronize``) runs before the clock starts and before it stops. ``hold``
    (a re-usable context manager such as a lock) is entered around each call on its own, so that
    others can take it between calls; the time spent waiting for it is not counted."""
    if reps < 1:
        raise ValueError(f"reps must be at least 1, got {reps}")
    gate = hold if hold is not None else nullcontext()
    for _ in range(max(0, warmup)):
        with gate:
            fn()
    out = []
    for _ in range(reps):
        with gate:
            if sync is not None:
                sync()
            t = time.perf_counter()
            fn()
            if sync is not None:
                sync()
            out.append((time.perf_counter() - t) * 1e3)
    return out


@dataclass
class StageTiming:
    """One stage: p50 / p95 / mean milliseconds over ``n`` warm runs; ``source`` says what ran."""

    name: str
    p50_ms: float
    p95_ms: float
    mean_ms: float
    n: int
    source: str = ""

    @classmethod
    def from_samples(cls, name: str, samples: Sequence[float], source: str = "") -> "StageTiming":
        x = np.asarray(samples, dtype=np.float64)
        if x.size == 0:
            raise ValueError(f"stage {name!r}: no timing samples")
        return cls(name=name, p50_ms=float(np.percentile(x, 50)), p95_ms=float(np.percentile(x, 95)),
                   mean_ms=float(x.mean()), n=int(x.size), source=source)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "p50_ms": round(self.p50_ms, 4), "p95_ms": round(self.p95_ms, 4),
                "mean_ms": round(self.mean_ms, 4), "n": self.n, "source": self.source}


@dataclass
class LatencyBudget:
    """Serial sums of the stages of one configuration against the control budget."""

    label: str
    stages: list[StageTiming]
    control_hz: float = 30.0
    extras: dict[str, Any] = field(default_factory=dict)

    @property
    def serial_p50_ms(self) -> float:
        return float(sum(s.p50_ms for s in self.stages))

    @property
    def serial_p95_ms(self) -> float:
        return float(sum(s.p95_ms for s in self.stages))

    @property
    def budget_ms(self) -> float:
        return 1000.0 / self.control_hz

    @property
    def headroom_ms(self) -> float:
        """``budget_ms - serial_p95_ms`` (negative: the configuration misses the control rate)."""
        return self.budget_ms - self.serial_p95_ms

    @property
    def headroom_p50_ms(self) -> float:
        return self.budget_ms - self.serial_p50_ms

    @property
    def fits(self) -> bool:
        return self.serial_p95_ms <= self.budget_ms

    def to_dict(self) -> dict[str, Any]:
        return {"label": self.label, "stages": [s.to_dict() for s in self.stages],
                "serial_p50_ms": round(self.serial_p50_ms, 4), "serial_p95_ms": round(self.serial_p95_ms, 4),
                "control_hz": self.control_hz, "budget_ms": self.budget_ms,
                "headroom_ms": round(self.headroom_ms, 4), "headroom_p50_ms": round(self.headroom_p50_ms, 4),
                "fits": self.fits, **self.extras}


def budget(label: str, samples: Mapping[str, Sequence[float]], control_hz: float = 30.0,
           sources: Mapping[str, str] | None = None) -> LatencyBudget:
    """A :class:`LatencyBudget` from per-stage millisecond samples (stage order is kept)."""
    if not control_hz > 0:
        raise ValueError(f"control rate must be positive, got {control_hz} Hz")
    sources = sources or {}
    return LatencyBudget(label=label, control_hz=float(control_hz),
                         stages=[StageTiming.from_samples(k, v, sources.get(k, "")) for k, v in samples.items()])


# ----------------------------------------------------------------------------------------------
# stereo depth stage


def stereo_depth_stage(obs: Any, baseline: float | None = None) -> tuple[Callable[[], Any], str] | None:
    """A zero-argument callable computing the frame's stereo depth, and what it runs; None when the
    frame has no right image or no camera.

    Uses ``stereopatch.data.depth.StereoSGBMDepth`` (OpenCV StereoSGBM, 3-way, 64 disparities, block 5)
    on ``obs.rgb`` / ``obs.rgb_right``; ``baseline`` (metres) overrides ``obs.extras['stereo_baseline']``
    (stored episodes may not carry it; the stage's cost barely depends on it).
    """
    if getattr(obs, "rgb_right", None) is None or getattr(obs, "camera", None) is None:
        return None
    from stereopatch.data.depth import StereoPair, StereoSGBMDepth

    b = baseline if baseline is not None else obs.extras.get("stereo_baseline", 0.06)
    rng = obs.extras.get("depth_range")
    pair = StereoPair(left=obs.rgb, right=obs.rgb_right, K=obs.camera.K, baseline=float(b),
                      depth_range=None if rng is None else (float(rng[0]), float(rng[1])))
    src = StereoSGBMDepth()
    return (lambda: src.compute(pair)), "stereopatch.data.depth.StereoSGBMDepth (OpenCV SGBM 3-way, 64 disp, block 5)"
