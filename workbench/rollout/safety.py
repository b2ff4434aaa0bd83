"""Safety for live rollouts: action filter, latched e-stop, watchdog (docs/rollout.md, safety).

- :class:`SafetyFilter` turns the controller's action into the one sent to the robot: non-finite
  actions become a hold, then clip to the action bounds, clip the position to the workspace box,
  limit the change per step. Every rule that changed something is reported, and the runner
  records one ``safety`` event per step that had any (``EpisodeWriter.event``). A clip by no more
  than ``CLIP_TOLERANCE`` of the limit's range is still applied but reported apart, as a *minor
  clip* (``Filtered.minor``), not as an intervention.
- :class:`EStop` is the e-stop latch, a two-state machine (``CLEAR`` / ``LATCHED``, transitions in
  ``EStop.TRANSITIONS``): ``trigger(source, reason)`` (viewer button, API call, Ctrl-C in the CLI,
  the bridge's dead-man) latches it and it stays latched until ``clear`` is called explicitly;
  latching calls the registered hold callbacks at once, on the caller's thread. ``state()`` is
  the one description every front end shows (``text``: :func:`estop_text`).
- :class:`Watchdog` decides when the runner must hold the robot instead of acting: the observation
  is older than ``max_obs_age_s`` or the action was not ready by its deadline.

Units are the robot's (metres for positions, the gripper command in [0, 1]); times are seconds.
"""

from __future__ import annotations

import logging
import math
import re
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
CLIP_TOLERANCE = 0.01  # a clip by at most this fraction of the limit's range is a minor clip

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
    clip_tolerance    a clip (``bounds`` or ``workspace``) that moves a value by no more than this
                      fraction of its limit's range (high - low of that dim or box side) is a
                      *minor clip*: applied, counted apart, not an intervention (default
                      ``CLIP_TOLERANCE``, 1 %: 0.01 of a gripper command in [0, 1])
    clip_tolerance_abs (A,) absolute tolerance per action dim instead (robot units), or None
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
    clip_tolerance: float = CLIP_TOLERANCE
    clip_tolerance_abs: np.ndarray | None = None

    def to_dict(self) -> dict[str, Any]:
        def lst(x: Any) -> Any:
            return None if x is None else [float(v) if math.isfinite(float(v)) else None for v in np.asarray(x).ravel()]
        return {"action_low": lst(self.action_low), "action_high": lst(self.action_high),
                "workspace_low": lst(self.workspace_low), "workspace_high": lst(self.workspace_high),
                "position_dims": list(self.position_dims) if self.position_dims is not None else None,
                "max_delta": lst(self.max_delta), "max_step_m": self.max_step_m,
                "max_obs_age_s": self.max_obs_age_s, "deadline_s": self.deadline_s,
                "clip_tolerance": self.clip_tolerance, "clip_tolerance_abs": lst(self.clip_tolerance_abs)}


@dataclass
class Intervention:
    """One rule that changed an action: ``rule`` in non_finite, bounds, workspace, max_delta;
    ``dims`` the action indices it changed."""

    rule: str
    dims: list[int] = field(default_factory=list)


@dataclass
class Filtered:
    """What :meth:`SafetyFilter.check` made of one action: ``action`` (A,) float32 to send, or None
    (hold); ``interventions``: the rules that changed it; ``minor``: clips within the tolerance
    (``bounds`` / ``workspace`` with the dims they moved by no more than it; applied as well)."""

    action: np.ndarray | None
    interventions: list[Intervention]
    minor: list[Intervention] = field(default_factory=list)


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
        frac = float(cfg.clip_tolerance)
        if not (math.isfinite(frac) and frac >= 0):
            raise ValueError(f"safety: clip_tolerance must be a non-negative fraction, got {cfg.clip_tolerance}")
        if cfg.clip_tolerance_abs is not None:
            self.tol = np.asarray(cfg.clip_tolerance_abs, np.float32).reshape(A)
            if not (np.isfinite(self.tol).all() and (self.tol >= 0).all()):
                raise ValueError(f"safety: clip_tolerance_abs must be finite and >= 0, got {self.tol}")
            self.ws_tol = self.tol[list(self.pos)] if self.pos else np.zeros(0, np.float32)
        else:
            self.tol = _tolerance(self.low, self.high, frac)
            self.ws_tol = _tolerance(self.ws_low, self.ws_high, frac) if self.pos else np.zeros(0, np.float32)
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
        """``(safe action (A,) float32 or None = hold, interventions)`` (minor clips are applied
        but not listed: :meth:`check` has them); updates the reference of the change limit when an
        action goes out."""
        r = self.check(action, state)
        return r.action, r.interventions

    def check(self, action: np.ndarray, state: np.ndarray | None = None) -> Filtered:
        """The safe action, the interventions and the minor clips of ``action`` (see :class:`Filtered`)."""
        a = np.asarray(action, dtype=np.float32).reshape(-1)
        if a.shape[0] != self.spec.action_dim:
            raise ValueError(f"safety: expected {self.spec.action_dim} action values {self.spec.action_names}, "
                             f"got {a.shape[0]}")
        out: list[Intervention] = []
        minor: list[Intervention] = []
        bad = ~np.isfinite(a)
        if bad.any():
            return Filtered(None, [Intervention("non_finite", np.flatnonzero(bad).tolist())])
        b = np.clip(a, self.low, self.high)
        _split("bounds", np.arange(a.shape[0]), a, b, self.tol, out, minor)
        if self.pos:
            p = b[list(self.pos)]
            q = np.clip(p, self.ws_low, self.ws_high)
            _split("workspace", np.asarray(self.pos), p, q, self.ws_tol, out, minor)
            b[list(self.pos)] = q
        if self.last is not None:
            ref = np.where(np.isfinite(self.last), self.last, b)
            c = np.clip(b, ref - self.max_delta, ref + self.max_delta)
            if (ch := np.flatnonzero(c != b)).size:
                out.append(Intervention("max_delta", ch.tolist()))
                b = c
        self.last = b.copy()
        return Filtered(b, out, minor)


def _tolerance(low: np.ndarray, high: np.ndarray, frac: float) -> np.ndarray:
    """``frac`` of each range ``high - low`` (0 where the range is not finite)."""
    w = np.asarray(high, np.float64) - np.asarray(low, np.float64)
    return np.where(np.isfinite(w), frac * w, 0.0).astype(np.float32)


def _split(rule: str, dims: np.ndarray, before: np.ndarray, after: np.ndarray, tol: np.ndarray,
           out: list[Intervention], minor: list[Intervention]) -> None:
    """Report the dims a clip changed: by more than ``tol`` as an intervention, else as minor."""
    moved = np.abs(after.astype(np.float64) - before.astype(np.float64))
    changed = after != before
    big = changed & (moved > tol)
    if big.any():
        out.append(Intervention(rule, dims[big].tolist()))
    if (changed & ~big).any():
        minor.append(Intervention(rule, dims[changed & ~big].tolist()))


SOURCE_RE = re.compile(r"^[a-z][a-z0-9_.:-]{0,39}$")
# who latches the e-stop, by convention (any label matching SOURCE_RE is taken): the viewer's
# button, the HTTP API, the headless CLI (Ctrl-C), the robot side (the bridge's dead-man, or its
# own e-stop found latched when a run starts), the runner's watchdog
SOURCES = ("viewer", "api", "cli", "bridge", "watchdog")
CLEAR_HINT = "nothing moves until it is cleared"


def estop_text(state: dict[str, Any]) -> str:
    """The one line every front end shows for the latch state ``state`` (:meth:`EStop.state`):
    ``E-STOP LATCHED (viewer) at 14:03:12: reason`` or ``e-stop clear``."""
    if not state.get("latched"):
        return "e-stop clear"
    at = state.get("latched_at_ms")
    when = f" at {time.strftime('%H:%M:%S', time.localtime(at / 1e3))}" if at is not None else ""
    why = f": {state['reason']}" if state.get("reason") else ""
    return f"E-STOP LATCHED ({state.get('source') or '?'}){when}{why}"


class EStop:
    """The e-stop latch: one state machine, ``CLEAR`` <-> ``LATCHED`` (see ``TRANSITIONS``).

    ``trigger(source, reason)`` latches it (the first source, reason and time stay until it is
    cleared; a second trigger changes nothing) and runs the hold callbacks on the caller's thread;
    only ``clear(by)`` releases it. Whoever owns it (the rollout service: one per Session, whether
    or not a run is active; a headless runner: its own) hands it to every runner, which reads it
    before every action. Thread-safe; callbacks run outside the lock."""

    CLEAR, LATCHED = "clear", "latched"
    # (state, event) -> next state; a transition to another state runs that event's callbacks
    TRANSITIONS = {
        (CLEAR, "latch"): LATCHED,  # source, reason, time recorded; count + 1; hold callbacks
        (LATCHED, "latch"): LATCHED,  # already latched: the first source, reason and time stay
        (LATCHED, "clear"): CLEAR,  # cleared_by / cleared_at recorded; clear callbacks
        (CLEAR, "clear"): CLEAR,  # nothing to clear
    }

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._set = threading.Event()
        self._state = self.CLEAR
        self.source: str | None = None
        self.reason: str | None = None
        self.t_trigger: float | None = None  # time.perf_counter() of the latching trigger
        self.wall_trigger: float | None = None  # time.time() of the same moment (shown to browsers)
        self.count = 0  # latches so far
        self.cleared_by: str | None = None  # who cleared the last latch, and when (time.time())
        self.wall_clear: float | None = None
        self._callbacks: list[Callable[[str], None]] = []
        self._clear_callbacks: list[Callable[[], None]] = []
        self.listeners: list[threading.Event] = []  # set on every trigger

    def on_trigger(self, fn: Callable[[str], None]) -> None:
        """Call ``fn(source)`` on the triggering thread when the latch is set (first trigger only)."""
        self._callbacks.append(fn)

    def on_clear(self, fn: Callable[[], None]) -> None:
        """Call ``fn()`` on the clearing thread when the latch is released."""
        self._clear_callbacks.append(fn)

    def off(self, fn: Callable[..., None]) -> None:
        """Remove ``fn`` from the trigger and clear callbacks (a runner that ended)."""
        for lst in (self._callbacks, self._clear_callbacks):
            while fn in lst:
                lst.remove(fn)

    @property
    def is_set(self) -> bool:
        return self._set.is_set()

    @property
    def state_name(self) -> str:
        return self._state

    def _step(self, event: str) -> tuple[str, str]:
        """Apply ``event`` (lock held): ``(before, after)``."""
        before = self._state
        self._state = after = self.TRANSITIONS[(before, event)]
        return before, after

    def trigger(self, source: str = "api", reason: str | None = None) -> float:
        """Latch the e-stop; returns the trigger time (``time.perf_counter()``). ``source`` names
        the caller (``SOURCE_RE``; ``SOURCES`` are the usual ones), ``reason`` is free text."""
        source = str(source)
        if not SOURCE_RE.match(source):
            raise ValueError(f"e-stop source must be a short lower-case label (e.g. {', '.join(SOURCES)}), "
                             f"got {source!r}")
        now = time.perf_counter()
        with self._lock:
            before, after = self._step("latch")
            first = before != after
            if first:
                self.source, self.reason, self.t_trigger = source, (str(reason)[:200] if reason else None), now
                self.wall_trigger = time.time()
                self.count += 1
                self._set.set()
        for ev in list(self.listeners):
            ev.set()
        if first:
            for fn in list(self._callbacks):
                try:
                    fn(source)
                except Exception as e:  # a failing hold path must not hide the latch
                    log.warning("e-stop: a trigger callback failed: %s", e)
        return now

    def clear(self, by: str | None = None) -> bool:
        """Explicitly release the latch (a runner goes to paused, never straight to running);
        True when it was latched."""
        with self._lock:
            before, after = self._step("clear")
            was = before != after
            if was:
                self._set.clear()
                self.source, self.reason, self.t_trigger, self.wall_trigger = None, None, None, None
                self.cleared_by, self.wall_clear = (str(by) if by else None), time.time()
        if was:
            for fn in list(self._clear_callbacks):
                try:
                    fn()
                except Exception as e:  # a broken listener must not keep the e-stop latched
                    log.warning("e-stop: a clear listener failed: %s", e)
        return was

    def state(self) -> dict[str, Any]:
        """What every front end shows: ``state`` (clear / latched), ``latched``, ``source``,
        ``reason``, ``count``, ``latched_at_ms`` (wall clock, ms since the epoch; None when clear),
        ``cleared_by`` / ``cleared_at_ms`` (the last clear), ``text`` (:func:`estop_text`)."""
        with self._lock:
            w, c = self.wall_trigger, self.wall_clear
            out = {"state": self._state, "latched": self._state == self.LATCHED, "source": self.source,
                   "reason": self.reason, "count": self.count,
                   "latched_at_ms": None if w is None else round(w * 1e3, 1),
                   "cleared_by": self.cleared_by, "cleared_at_ms": None if c is None else round(c * 1e3, 1)}
        out["text"] = estop_text(out)
        return out


@dataclass
class Watchdog:
    """Hold rules: ``max_obs_age_s`` (stale observation), ``deadline_s`` (late action)."""

    max_obs_age_s: float
    deadline_s: float

    def stale(self, obs_age_s: float) -> bool:
        return obs_age_s > self.max_obs_age_s
