"""Latency budget: warm batch-1 latency per stage against a control rate (DESIGN.md 8, paper RQ5).

Each stage is timed on its own, warm (``warmup`` untimed runs first), at batch 1, ``reps`` times;
a stage reports p50 and p95 in milliseconds. The serial sums ``sum p50`` and ``sum p95`` estimate
the inference budget of one control step (as the paper does: summing percentiles is an estimate,
not the percentile of the sum). Against a control rate ``control_hz`` (default 30 Hz):
``budget_ms = 1000 / control_hz``, ``headroom_ms = budget_ms - serial_p95_ms`` (and the p50 one),
``fits = serial_p95_ms <= budget_ms``.

Stages: ``stereo_depth`` (OpenCV StereoSGBM on the frame's stereo pair: through ``stereopatch.depth``
when that module offers it, else the same SGBM setting called here), ``rgb_encoder``,
``depth_encoder``, ``fusion`` (projections + fusion or the control), ``head`` (wrist encoder, state
embedding, observation sequence and the action head; for DP one budget per DDIM step count).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np


def time_ms(fn: Callable[[], Any], reps: int = 20, warmup: int = 3) -> list[float]:
    """Wall-clock milliseconds of ``reps`` calls of ``fn`` after ``warmup`` untimed calls."""
    if reps < 1:
        raise ValueError(f"reps must be at least 1, got {reps}")
    for _ in range(max(0, warmup)):
        fn()
    out = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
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
                "control_hz": self.control_hz, "budget_ms": round(self.budget_ms, 4),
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


def stereo_depth_fn(left: np.ndarray, right: np.ndarray, fx: float, baseline: float,
                    num_disparities: int = 64, block_size: int = 5) -> tuple[Callable[[], Any], str]:
    """A zero-argument callable computing metric depth from a rectified stereo pair, and its source.

    Uses ``stereopatch.depth`` when it provides a stereo depth source, else OpenCV StereoSGBM in
    3-way mode with the setting DESIGN.md section 7 measured (64 disparities, block 5).
    """
    try:  # the library's own depth source, when it exists
        from stereopatch import depth as sp_depth  # type: ignore[attr-defined]

        for name in ("stereo_depth", "sgbm_depth", "StereoSGBMDepth"):
            obj = getattr(sp_depth, name, None)
            if obj is None:
                continue
            if isinstance(obj, type):
                inst = obj()
                return (lambda: inst(left, right, fx, baseline)), f"stereopatch.depth.{name}"
            return (lambda: obj(left, right, fx=fx, baseline=baseline)), f"stereopatch.depth.{name}"
    except ImportError:
        pass
    import cv2

    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=num_disparities, blockSize=block_size,
                                 P1=8 * 3 * block_size ** 2, P2=32 * 3 * block_size ** 2,
                                 mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)

    def run() -> np.ndarray:
        a = cv2.cvtColor(np.ascontiguousarray(left), cv2.COLOR_RGB2GRAY)
        b = cv2.cvtColor(np.ascontiguousarray(right), cv2.COLOR_RGB2GRAY)
        disp = sgbm.compute(a, b).astype(np.float32) / 16.0
        with np.errstate(divide="ignore"):
            return np.where(disp > 0, fx * baseline / disp, 0.0).astype(np.float32)

    return run, "opencv StereoSGBM 3-way (workbench.diagnostics fallback)"
