"""Safety for live rollouts: action filter, latched e-stop, watchdog (docs/rollout.md, safety).

- :class:`SafetyFilter` turns the controller's action into the one sent to the robot: non-finite
  actions become a hold, then clip to the action bounds, clip the position to the workspace box,
  limit the change per step. Every rule that changed something is reported, and the runner
  records one ``safety`` event per step that had any (``EpisodeWriter.event``).
- :class:`EStop` latches: ``trigger`` (UI button, API call, Ctrl-C in the CLI) sets it and it
  stays set until ``clear`` is called explicitly; triggering calls the registered hold callbacks
  at once, on the caller's thread.
- :class:`Watchdog` decides when the runner must hold the robot instead of acting: the observation
  is older than ``max_obs_age_s`` or the action was not ready by its deadline.

Units are the robot's (metres for positions, the gripper command in [0, 1]); times are seconds.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from stereopatch.envs.base import EnvSpec

log = logging.getLogger("workbench.rollout")

POSITION_NAMES = ("x", "y", "z")

# the name every front end shows for a rule that intervened (the panel, the recording's events, the
# API's ``interventions_by_rule``): the safety filter's rules and the watchdog's hold reasons
RULE_NAMES = {"bounds": "clip", "workspace": "workspace", "max_delta": "step limit",
              "non_finite": "non-finite action", "stale_observation": "stale observation",
              "inference_deadline": "deadline", "estop": "e-stop"}


def rule_name(rule: str) -> str:
    """The shown name of a safety rule or watchdog reason (``bounds`` -> ``clip``, ...)."""
    return RULE_NAMES.get(rule, rule.replace("_", " "))


@dataclass(frozen=True)
class SafetyConfig:
    """Limits of the safety filter.

    action_low/high   (A,) bounds every action is clipped to (default: the EnvSpec's)
    workspace_low/high (3,) box the position dims are clipped to (default: the EnvSpec's)
    position_dims     indices of the x, y, z target in the action (default: by name)
    max_delta         (A,) largest change per step of each action dim; inf = unlimited. Default:
                      ``max_step_m`` for the position dims, unlimited for the others
    max_step_m        default per-step limit of each position dim (m)
    max_obs_age_s     the watchdog holds when the observation is older (default: 2 control periods)
    deadline_s        the watchdog holds when the action is not ready this long after the
                      observation arrived (default: 1 control period)
    """

    action_low: np.ndarray | None = None
    action_high: np.ndarray | None = None
    workspace_low: np.ndarray | None = None
    workspace_high: np.ndarray | None = None
    position_dims: tuple[int, ...] | None = None
    max_delta: np.ndarray | None = None
    max_step_m: float = 0.03
    max_obs_age_s: float | None = None
    deadline_s: float | None = None

    def to_dict(self) -> dict[str, Any]:
        def lst(x: Any) -> Any:
            return None if x is None else [float(v) if math.isfinite(float(v)) else None for v in np.asarray(x).ravel()]
        return {"action_low": lst(self.action_low), "action_high": lst(self.action_high),
                "workspace_low": lst(self.workspace_low), "workspace_high": lst(self.workspace_high),
                "position_dims": list(self.position_dims) if self.position_dims is not None else None,
                "max_delta": lst(self.max_delta), "max_step_m": self.max_step_m,
                "max_obs_age_s": self.max_obs_age_s, "deadline_s": self.deadline_s}


@dataclass
class Intervention:
    """One rule that changed an action: ``rule`` in non_finite, bounds, workspace, max_delta;
    ``dims`` the action indices it changed."""

    rule: str
    dims: list[int] = field(default_factory=list)


class SafetyFilter:
    """Clip-to-bounds, workspace box and per-step change limit for one environment's actions."""

    def __init__(self, spec: EnvSpec, config: SafetyConfig | None = None):
        cfg = config or SafetyConfig()
        self.spec, self.config = spec, cfg
        A = spec.action_dim
        self.low = np.asarray(cfg.action_low if cfg.action_low is not None else spec.action_low, np.float32).reshape(A)
        self.high = np.asarray(cfg.action_high if cfg.action_high is not None else spec.action_high, np.float32).reshape(A)
        if np.any(self.low > self.high):
            raise ValueError(f"safety: action_low {self.low} exceeds action_high {self.high}")
        if cfg.position_dims is not None:
            self.pos = tuple(int(i) for i in cfg.position_dims)
        elif all(n in spec.action_names for n in POSITION_NAMES):
            self.pos = tuple(spec.action_names.index(n) for n in POSITION_NAMES)
        else:
            self.pos = ()
        self.ws_low = np.asarray(cfg.workspace_low if cfg.workspace_low is not None else spec.workspace_low, np.float32)
        self.ws_high = np.asarray(cfg.workspace_high if cfg.workspace_high is not None else spec.workspace_high,
                                  np.float32)
        if self.pos and (self.ws_low.shape != (len(self.pos),) or self.ws_high.shape != (len(self.pos),)):
            raise ValueError(f"safety: the workspace box needs {len(self.pos)} values per corner")
        if cfg.max_delta is not None:
            self.max_delta = np.asarray(cfg.max_delta, np.float32).reshape(A)
        else:
            self.max_delta = np.full(A, np.inf, np.float32)
            for i in self.pos:
                self.max_delta[i] = cfg.max_step_m
        if np.any(self.max_delta <= 0):
            raise ValueError(f"safety: max_delta must be positive, got {self.max_delta}")
        # action dims that have a measured counterpart in the state (same name): the reference of
        # the change limit before the first action of an episode
        self._state_idx = [(i, spec.state_names.index(n)) for i, n in enumerate(spec.action_names)
                           if n in spec.state_names]
        self.last: np.ndarray | None = None

    def reset(self, state: np.ndarray | None = None) -> None:
        """New episode: the change limit starts from the measured state (dims named in both)."""
        self.last = None
        if state is not None and self._state_idx:
            ref = np.full(self.spec.action_dim, np.nan, np.float32)
            s = np.asarray(state, np.float32).reshape(-1)
            for i, j in self._state_idx:
                if j < s.shape[0]:
                    ref[i] = s[j]
            self.last = ref

    def filter(self, action: np.ndarray, state: np.ndarray | None = None) -> tuple[np.ndarray | None, list[Intervention]]:
        """``(safe action (A,) float32 or None = hold, interventions)``; updates the reference of
        the change limit when an action goes out."""
        a = np.asarray(action, dtype=np.float32).reshape(-1)
        if a.shape[0] != self.spec.action_dim:
            raise ValueError(f"safety: expected {self.spec.action_dim} action values {self.spec.action_names}, "
                             f"got {a.shape[0]}")
        out: list[Intervention] = []
        bad = ~np.isfinite(a)
        if bad.any():
            return None, [Intervention("non_finite", np.flatnonzero(bad).tolist())]
        b = np.clip(a, self.low, self.high)
        if (ch := np.flatnonzero(b != a)).size:
            out.append(Intervention("bounds", ch.tolist()))
        if self.pos:
            p = b[list(self.pos)]
            q = np.clip(p, self.ws_low, self.ws_high)
            if (ch := np.flatnonzero(q != p)).size:
                out.append(Intervention("workspace", [self.pos[i] for i in ch]))
                b[list(self.pos)] = q
        if self.last is not None:
            ref = np.where(np.isfinite(self.last), self.last, b)
            c = np.clip(b, ref - self.max_delta, ref + self.max_delta)
            if (ch := np.flatnonzero(c != b)).size:
                out.append(Intervention("max_delta", ch.tolist()))
                b = c
        self.last = b.copy()
        return b, out


class EStop:
    """A latched emergency stop. ``trigger`` sets it (idempotent) and runs the hold callbacks on
    the caller's thread; only ``clear`` resets it. Thread-safe."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._set = threading.Event()
        self.source: str | None = None
        self.t_trigger: float | None = None  # time.perf_counter() of the first trigger
        self.wall_trigger: float | None = None  # time.time() of the same moment (shown to browsers)
        self.count = 0
        self._callbacks: list[Callable[[str], None]] = []
        self._clear_callbacks: list[Callable[[], None]] = []
        self.listeners: list[threading.Event] = []

    def on_trigger(self, fn: Callable[[str], None]) -> None:
        """Call ``fn(source)`` on the triggering thread when the latch is set (first trigger only)."""
        self._callbacks.append(fn)

    def on_clear(self, fn: Callable[[], None]) -> None:
        """Call ``fn()`` on the clearing thread when the latch is released."""
        self._clear_callbacks.append(fn)

    @property
    def is_set(self) -> bool:
        return self._set.is_set()

    def trigger(self, source: str = "api") -> float:
        """Latch the e-stop; returns the trigger time (``time.perf_counter()``)."""
        now = time.perf_counter()
        with self._lock:
            first = not self._set.is_set()
            if first:
                self.source, self.t_trigger = str(source), now
                self.wall_trigger = time.time()
                self.count += 1
                self._set.set()
        for ev in list(self.listeners):
            ev.set()
        if first:
            for fn in list(self._callbacks):
                try:
                    fn(str(source))
                except Exception:  # a failing hold path must not hide the latch
                    pass
        return now

    def clear(self) -> None:
        """Explicitly release the latch (the runner goes to paused, never straight to running)."""
        with self._lock:
            self._set.clear()
            self.source, self.t_trigger, self.wall_trigger = None, None, None
        for fn in list(self._clear_callbacks):
            try:
                fn()
            except Exception as e:  # a broken listener must not keep the e-stop latched
                log.warning("e-stop: a clear listener failed: %s", e)


@dataclass
class Watchdog:
    """Hold rules: ``max_obs_age_s`` (stale observation), ``deadline_s`` (late action)."""

    max_obs_age_s: float
    deadline_s: float

    def stale(self, obs_age_s: float) -> bool:
        return obs_age_s > self.max_obs_age_s
