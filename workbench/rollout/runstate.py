"""What the rollout runner keeps between ticks: the run's figures and one episode's loop state.

:class:`RunStats` holds the per-step figures of a whole run (bounded deques of periods and
latencies, intervention counters by kind and by rule, holds and overruns) and computes the
``Runner.stats()`` summary from them. :class:`EpisodeState` is one episode's loop state (the
observation being acted on, its time, the plan key, the next tick, the step count), so the
runner's episode is three short steps: begin, tick (repeated), end.
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from stereopatch.envs.base import StepInfo
from stereopatch.core.types import Observation

STEP_FIGURES = 100_000  # per-step figures kept (the newest), per series


def _pct(x: Any, q: float) -> float | None:
    x = list(x)
    return float(np.percentile(x, q)) if x else None


def _series() -> deque:
    return deque(maxlen=STEP_FIGURES)


@dataclass
class RunStats:
    """Figures of a run (see ``summary`` for what they give)."""

    periods: deque = field(default_factory=_series)  # s between consecutive sent actions
    infer_ms: deque = field(default_factory=_series)  # model time of the steps that re-planned
    act_ms: deque = field(default_factory=_series)  # whole controller call
    env_ms: deque = field(default_factory=_series)  # env.step round trip
    estop_latency_ms: list[float] = field(default_factory=list)  # trigger -> hold command
    estop_ack_ms: list[float] = field(default_factory=list)  # trigger -> robot-side acknowledgement
    interventions: Counter = field(default_factory=Counter)  # by kind: safety, watchdog
    by_rule: Counter = field(default_factory=Counter)  # by the shown rule name (safety.RULE_NAMES)
    watchdog_reasons: Counter = field(default_factory=Counter)
    clip_minor: int = 0  # steps with a clip within the tolerance (applied, not an intervention)
    clip_minor_by_rule: Counter = field(default_factory=Counter)  # by the shown rule name: clip, workspace
    holds: int = 0
    overruns: int = 0

    def summary(self, *, rate_hz: float, period: float, realtime: bool, recorder_wait_s: float = 0.0) -> dict[str, Any]:
        """Control rate (1 / p50 period), jitter (|period - nominal|, p50/p99 ms; nominal is the
        control period in real time, else the p50 period), inference and env latencies, e-stop
        latencies, interventions by kind and rule, watchdog reasons, minor clips (steps, and by
        rule), holds, overruns, steps."""
        periods = list(self.periods)
        p50 = _pct(periods, 50)
        nominal = period if realtime else p50
        jit = [abs(p - nominal) * 1e3 for p in periods] if nominal else []
        return {"control_hz_target": rate_hz if realtime else None,
                "control_hz_p50": (1.0 / p50) if p50 else None,
                "jitter_ms_p50": _pct(jit, 50), "jitter_ms_p99": _pct(jit, 99),
                "inference_ms_p50": _pct(self.infer_ms, 50), "inference_ms_p95": _pct(self.infer_ms, 95),
                "act_ms_p95": _pct(self.act_ms, 95), "env_ms_p50": _pct(self.env_ms, 50),
                "env_ms_p95": _pct(self.env_ms, 95),
                "estop_latency_ms": list(self.estop_latency_ms), "estop_ack_ms": list(self.estop_ack_ms),
                "interventions": int(sum(self.interventions.values())),
                "interventions_by_kind": dict(self.interventions), "interventions_by_rule": dict(self.by_rule),
                "watchdog_by_reason": dict(self.watchdog_reasons),
                "clip_minor": self.clip_minor, "clip_minor_by_rule": dict(self.clip_minor_by_rule),
                "holds": self.holds, "overruns": self.overruns,
                "steps": len(self.env_ms), "recorder_wait_s": recorder_wait_s}


@dataclass
class EpisodeState:
    """One episode's loop state (``Runner._begin`` makes it, ``_tick`` advances it, ``_end`` closes it)."""

    index: int
    seed: int
    obs: Observation
    obs_t: float  # perf_counter time the observation was taken
    info: StepInfo
    path: Any  # the recording's folder, or None
    t_start: float
    next_tick: float
    interventions0: int  # the run's intervention count when the episode began
    rules0: Counter
    clip_minor0: int = 0  # the run's minor-clip count when the episode began
    key: int = 0  # the plan key of the observation being acted on
    step: int = 0  # executed steps
    stopped: str | None = None
