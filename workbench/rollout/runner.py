"""The live rollout runner (docs/rollout.md, the runner).

A control thread owns the loop, one tick per control period of the environment::

    observe -> (re)plan (inference thread) -> safety filter -> act -> record -> publish

The action for observation ``o_t`` is computed on the inference thread while the control thread
sleeps until the next tick, so a tick sends its action on time whatever the inference costs, as
long as it fits its deadline. Inference goes through the controller (a Policy through the chunk
executor: chunk queue or temporal ensembling; or a scripted expert). When the observation is
stale or the action is not ready by its deadline the watchdog *holds* the robot (``env.hold()``
where the env has one, e.g. the bridge: ``driver.stop()``; the embedded simulator does not move
between steps, so not stepping holds it) and records why. After a hold the policy re-plans from
a fresh observation (``env.observe()``) when the old one is too old.

Controls (any thread): ``start``, ``pause``, ``resume``, ``step_once`` (one tick while paused),
``stop``, ``estop(source, reason)`` (latched; the robot is held at once: through ``env.hold()`` on
the caller's thread when the env allows it, else at the control thread's next check),
``clear_estop`` (back to paused, never straight to running). The latch is an
:class:`~workbench.rollout.safety.EStop` the runner is given (the rollout service's, which outlives
runs) or makes; it is read before every action, and a run that starts latched waits, held.
``snapshot()`` is a thread-safe copy of the state for viewers; ``subscribe()`` gives a
latest-wins mailbox of :class:`LiveFrame` that never slows control.

Reported (``stats()``): control rate (p50 of 1 / period between consecutive actions), jitter
(|period - nominal period|, p50/p99, ms), inference latency (p50/p95, ms, steps that re-planned),
e-stop latency (trigger -> hold command, ms), interventions by kind, minor clips.

Semantics an Env may add: ``hold()`` (stop now; ``hold_is_threadsafe`` if callable from any
thread), ``estop()`` (a hold latched as an e-stop), ``observe()`` (newest observation without
acting), ``release(estop=False)`` (clear a robot-side latch), ``hold_latches`` (holds latch: the
bridge refuses steps after a stop until a release, so the runner releases its own holds before it
steps again, and clears an e-stop with ``estop=True`` only in ``clear_estop``), ``info``
(StepInfo after reset), ``welcome["latch"]`` (the robot's latch when it connected: ``estop``
latches the runner's e-stop as well, source ``bridge``). An Env without ``observe()`` is taken to
be a simulator whose world does not move between steps.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from stereopatch.envs.base import StepInfo
from stereopatch.core.types import Observation

from .episode_io import episode_meta, episode_prefix, episode_result, outcome_word, recorded_frame  # noqa: F401
from .planner import Planner
from .publish import Broadcast, Subscription
from .runstate import EpisodeState, RunStats
from .safety import EStop, SafetyConfig, SafetyFilter, Watchdog, rule_name

log = logging.getLogger("workbench.rollout")

STATES = ("idle", "resetting", "running", "paused", "estopped", "finished", "stopped", "error")
LONG_DEADLINE_S = 120.0  # deadlines when not running in real time (tests, offline evaluation)
FIRST_DEADLINE_S = 2.0  # deadline of the first action of an episode (the robot is still anyway)
HOLD_GIVE_UP_S = 10.0  # a watchdog hold this long (no fresh observation, no action) ends the run


class _GiveUp(RuntimeError):
    pass


@dataclass
class RunConfig:
    """How a run goes.

    episodes    number of episodes; episode i resets with seed ``seed + i``
    realtime    pace the loop at ``rate_hz`` (False: as fast as possible, deadlines relaxed)
    rate_hz     control rate; None = the environment's ``spec.control_hz``
    options     reset options of every episode (task specific)
    max_steps   end an episode after this many steps (None: the environment's own limit)
    start_paused  begin paused (viewer: reset, show the first frame, wait for start / step)
    name        episode folder prefix; None (default): ``<policy>_<task>_seed<S>``. The folder is
                ``<prefix>_incomplete`` while it runs and ``<prefix>_<outcome>`` once it ends
                (:func:`outcome_word`: success, failure, stopped, unfinished, interrupted)
    """

    episodes: int = 1
    seed: int = 0
    realtime: bool = True
    rate_hz: float | None = None
    options: dict[str, Any] = field(default_factory=dict)
    max_steps: int | None = None
    start_paused: bool = False
    name: str | None = None


@dataclass
class LiveFrame:
    """What viewers get after every executed step (arrays are not copied: do not modify them)."""

    episode: int
    step: int
    obs: Observation  # the observation the action was computed from
    next_obs: Observation  # the observation after the step
    action: np.ndarray  # (A,) executed
    policy_action: np.ndarray  # (A,) before the safety filter
    chunk: np.ndarray | None  # (H_chunk, A) newest predicted chunk
    replanned: bool
    info: StepInfo
    interventions: list[str]  # the safety rules that changed this step's action (raw: bounds, max_delta, ...)
    timing: dict[str, float]
    state: str
    minor: list[str] = field(default_factory=list)  # rules that clipped within the tolerance (bounds, workspace)


class Runner:
    """Drive ``env`` with ``controller`` (see the module docstring).

    Args:
        env: an Env (embedded simulator, BridgeEnv, ...).
        controller: PolicyController / ExpertController (``reset(seed)``, ``act(obs)``, ``last``).
        config: RunConfig.
        safety: SafetyConfig (defaults from the env's spec; deadlines from the control rate).
        recorder: a RolloutRecorder, or None (no recording).
        env_name / policy_name: provenance written to the episode manifests.
        broadcast: where LiveFrames go (default: a new one; ``subscribe()`` reads it).
        latch: the e-stop latch to obey (default: a new one); the rollout service passes its own.
    """

    def __init__(self, env: Any, controller: Any, config: RunConfig | None = None, *,
                 safety: SafetyConfig | None = None, recorder: Any = None, env_name: str = "",
                 policy_name: str = "", broadcast: Broadcast | None = None, latch: EStop | None = None):
        self.env, self.controller = env, controller
        self.config = cfg = config or RunConfig()
        if cfg.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {cfg.episodes}")
        spec = env.spec
        self.spec = spec
        self.rate_hz = float(cfg.rate_hz or spec.control_hz)
        if not self.rate_hz > 0:
            raise ValueError(f"control rate must be positive, got {self.rate_hz}")
        self.period = 1.0 / self.rate_hz
        scfg = safety or SafetyConfig()
        self.safety = SafetyFilter(spec, scfg)
        deadline = scfg.deadline_s if scfg.deadline_s is not None else (self.period if cfg.realtime else LONG_DEADLINE_S)
        max_age = scfg.max_obs_age_s if scfg.max_obs_age_s is not None else (
            2 * self.period if cfg.realtime else LONG_DEADLINE_S)
        self.watchdog = Watchdog(max_obs_age_s=max_age, deadline_s=deadline)
        self.recorder = recorder
        self.env_name, self.policy_name = env_name, policy_name
        self.frozen_world = not hasattr(env, "observe")
        # an env whose holds latch (the bridge) is released before the runner moves it again
        self._release = getattr(env, "release", None) if getattr(env, "hold_latches", False) else None
        self.latch = latch if latch is not None else EStop()
        self._hold_now = bool(getattr(env, "hold_is_threadsafe", False))
        self.broadcast = broadcast if broadcast is not None else Broadcast()
        self.results: list[dict[str, Any]] = []
        self.error: str | None = None
        # control state (guarded by _cv)
        self._cv = threading.Condition()
        self._state = "idle"
        self._paused = bool(cfg.start_paused)
        self._single = 0
        self._stop_req: str | None = None
        self._wake = threading.Event()
        self.latch.on_trigger(self._on_latch)  # removed again when the run ends
        self._thread: threading.Thread | None = None
        self._planner: Planner | None = None
        self.run_stats = RunStats()  # per-step figures (bounded), interventions, holds
        self._snap: dict[str, Any] = {"state": "idle", "episode": -1, "step": 0}
        self._held = False
        self._estop_handled = False
        self._estop_measured: float | None = None
        self._lat_lock = threading.Lock()
        self._watch_reason: str | None = None
        self._give_up: Exception | None = None
        self._watch_since: float | None = None
        self._last_send: float | None = None
        self._episode_i = -1
        self._step = 0

    # -- controls ---------------------------------------------------------------------------------
    def start(self) -> "Runner":
        """Start the run on the control thread (or resume when it is paused)."""
        with self._cv:
            if self._thread is None:
                robot = (getattr(self.env, "welcome", None) or {}).get("latch")
                if robot == "estop" and not self.latch.is_set:  # the robot side is e-stopped already
                    self.latch.trigger("bridge", "the robot's e-stop was latched when the run started")
                self._thread = threading.Thread(target=self._main, name="rollout-control", daemon=True)
                self._state = "paused" if self._paused else "running"
                self._thread.start()
                return self
        self.resume()
        return self

    def pause(self) -> None:
        with self._cv:
            self._paused = True
            self._cv.notify_all()
        self._poke()

    def resume(self) -> None:
        """Continue after pause (an e-stop must be cleared first)."""
        with self._cv:
            self._paused = False
            self._cv.notify_all()

    def step_once(self, n: int = 1) -> None:
        """Run ``n`` ticks, then stay paused (pauses the run if it was running)."""
        with self._cv:
            self._paused = True
            self._single += int(n)
            self._cv.notify_all()

    def stop(self, reason: str = "user") -> None:
        """End the run: the robot is held, the current episode is closed as stopped."""
        with self._cv:
            self._stop_req = self._stop_req or str(reason)
            self._cv.notify_all()
        self._poke()

    def estop(self, source: str = "api", reason: str | None = None) -> float:
        """Latch the e-stop (see the module docstring); returns the trigger time (perf_counter)."""
        t = self.latch.trigger(source, reason)
        self._poke()
        return t

    def clear_estop(self, by: str | None = None) -> bool:
        """Release the e-stop latch: the run goes to paused (resume / step explicitly). Nothing
        happens when it is not latched; True when it was."""
        if not self.latch.is_set:
            return False
        release = getattr(self.env, "release", None)
        if release is not None and getattr(self.env, "hold_latches", False):
            try:
                release(estop=True)  # the robot-side e-stop latch (the bridge's)
            except Exception as e:
                self._event("env_error", {"during": "release", "error": f"{type(e).__name__}: {e}"})
        elif release is not None and self.latch.source == "bridge":
            try:
                release()
            except Exception as e:
                self._event("env_error", {"during": "release", "error": f"{type(e).__name__}: {e}"})
        with self._cv:
            was = self.latch.clear(by)
            self._estop_handled = False
            self._paused = True
            self._cv.notify_all()
        if was:
            self._event("estop_clear", {"by": by})
        return was

    def wait(self, timeout: float | None = None) -> bool:
        """Wait for the run to end; True when it has."""
        t = self._thread
        if t is None:
            return True
        t.join(timeout)
        return not t.is_alive()

    @property
    def state(self) -> str:
        return self._state

    def subscribe(self) -> Subscription:
        """A latest-wins mailbox of LiveFrames (``close()`` it when done)."""
        return self.broadcast.subscribe()

    def snapshot(self) -> dict[str, Any]:
        """A copy of the current state: state, episode, step, seed, last action/chunk, info,
        milestones, estop, stats, results so far, episode path, error."""
        with self._cv:
            snap = dict(self._snap)
            snap["state"] = self._state
        snap["estop"] = self.estop_state()
        snap["stats"] = self.stats()
        snap["results"] = list(self.results)
        snap["error"] = self.error
        return snap

    def estop_state(self) -> dict[str, Any]:
        """The latch's :meth:`~workbench.rollout.safety.EStop.state` (``state``, ``latched``,
        ``source``, ``reason``, ``count``, ``latched_at_ms``, ..., ``text``)."""
        return self.latch.state()

    def stats(self) -> dict[str, Any]:
        """Timing and safety figures of the run so far (see the module docstring)."""
        return self.run_stats.summary(rate_hz=self.rate_hz, period=self.period, realtime=self.config.realtime,
                                      recorder_wait_s=getattr(self.recorder, "wait_s", 0.0))

    # -- helpers ----------------------------------------------------------------------------------
    def _poke(self) -> None:
        self._wake.set()
        if self._planner is not None:
            self._planner.poke()

    def _interrupted(self) -> bool:
        return self._wake.is_set() or self.latch.is_set or self._stop_req is not None

    def _event(self, kind: str, data: dict[str, Any]) -> None:
        if self.recorder is not None and self._episode_i >= 0:
            try:
                self.recorder.event(self._step, kind, data)
            except Exception as e:  # a failing recorder must not stop the robot; it is reported
                log.warning("rollout: could not record the %s event: %s", kind, e)

    def _set(self, **kw: Any) -> None:
        with self._cv:
            if "state" in kw:
                self._state = kw.pop("state")
            self._snap.update(kw)

    def _on_latch(self, source: str) -> None:
        """On the e-stop caller's thread: wake the control thread, and hold through the env at once
        where it allows it (thread-safe envs only; else the control thread holds at its next check)."""
        self._wake.set()
        with self._cv:
            self._cv.notify_all()
        if self._hold_now and self._thread is not None and self._thread.is_alive():
            self._estop_hold_now(source)

    def _estop_hold_now(self, source: str) -> None:
        """On the e-stop caller's thread: hold through the env at once (thread-safe envs only)."""
        t0 = self.latch.t_trigger or time.perf_counter()
        try:
            (getattr(self.env, "estop", None) or self.env.hold)()
            # the server has called driver.stop() when hold() returns: sent and acknowledged
            self.run_stats.estop_ack_ms.append((time.perf_counter() - t0) * 1e3)
            self._estop_latency(t0)
        except Exception as e:  # the control thread will hold again (and stop on a dead env)
            self._event("env_error", {"during": "estop hold", "error": f"{type(e).__name__}: {e}"})

    def _estop_latency(self, t0: float) -> None:
        """Record trigger -> hold command once per trigger (whichever path held first)."""
        with self._lat_lock:
            if self._estop_measured != t0:
                self._estop_measured = t0
                self.run_stats.estop_latency_ms.append((time.perf_counter() - t0) * 1e3)

    def _hold(self, reason: str) -> None:
        """Hold the robot (``env.hold()`` where it exists); consecutive holds send one command."""
        self._last_send = None  # the period chain is broken
        if self._held:
            return
        self._held = True
        self.run_stats.holds += 1
        hold = (getattr(self.env, "estop", None) if reason == "estop" else None) or getattr(self.env, "hold", None)
        if hold is not None:
            try:
                hold()
            except Exception as e:
                self._event("env_error", {"during": f"hold ({reason})", "error": f"{type(e).__name__}: {e}"})
                raise

    def _gate(self, pause_blocks: bool = True) -> str:
        """Block while paused or e-stopped (holding the robot); ``go``, ``single`` or ``stop``.
        ``pause_blocks=False``: only the e-stop blocks (the reset of a run that starts paused)."""
        while True:
            with self._cv:
                stop = self._stop_req
                estopped = self.latch.is_set
                paused, single = self._paused, self._single
                if not estopped and not stop and not pause_blocks:
                    return "go"
                if not estopped and not stop:
                    if single > 0:
                        self._single -= 1
                        self._state = "paused"
                        self._wake.clear()
                        return "single"
                    if not paused:
                        self._state = "running"
                        self._wake.clear()
                        return "go"
            self._watch_since = self._watch_reason = None  # time paused is not time held by the watchdog
            if estopped:
                if not self._estop_handled:  # first: hold and record it, even when a stop follows
                    self._estop_handled = True
                    t0 = self.latch.t_trigger or time.perf_counter()
                    # hold again even when the e-stop caller already did: a step that was in
                    # flight meanwhile may have moved the robot
                    self._held = False
                    self._hold("estop")
                    self._estop_latency(t0)
                    self.run_stats.interventions["estop"] += 1
                    self.run_stats.by_rule[rule_name("estop")] += 1
                    self._event("estop", {"source": self.latch.source, "reason": self.latch.reason,
                                          "latency_ms": self.run_stats.estop_latency_ms[-1] if self.run_stats.estop_latency_ms else None})
                    self._set(state="estopped")
                if stop:
                    return "stop"
            elif stop:
                return "stop"
            else:  # paused (also between single steps: hold after each)
                if not self._held:
                    self._hold("pause")
                if self._state != "paused":
                    self._event("control", {"command": "pause"})
                    self._set(state="paused")
            with self._cv:
                if (self._stop_req is None and (self.latch.is_set or (self._paused and self._single == 0))):
                    self._cv.wait(0.1)

    # -- the loop ---------------------------------------------------------------------------------
    def _main(self) -> None:
        self._planner = Planner(self.controller)
        try:
            for i in range(self.config.episodes):
                if self._stop_req is not None:
                    break
                r = self._episode(i)
                if r is None:
                    break
                self.results.append(r)
                if r.get("error"):
                    break
            final = "error" if self.error else ("stopped" if self._stop_req else "finished")
            self._set(state=final)
        except BaseException as e:  # anything unexpected: hold, report, end
            self.error = self.error or f"{type(e).__name__}: {e}"
            try:
                self._hold("error")
            except Exception as h:  # the run ends either way; the original error is what it reports
                log.error("rollout: holding after %s failed too: %s", self.error, h)
            self._set(state="error")
        finally:
            self.latch.off(self._on_latch)  # a latch that outlives the run no longer wakes or holds it
            self._planner.close()
            if self.recorder is not None:
                self.recorder.drain(timeout=30.0)
            with self._cv:
                self._cv.notify_all()

    def _episode(self, i: int) -> dict[str, Any] | None:
        """Episode ``i``: begin, tick until it ends, end. Returns its result (None when stopped
        before it began)."""
        ep = self._begin(i)
        if not isinstance(ep, EpisodeState):
            return ep
        while True:
            r = self._tick(ep)
            if r == "end":
                return self._end(ep)
            if isinstance(r, dict):  # the environment or the controller broke off the episode
                return r

    def _begin(self, i: int) -> EpisodeState | dict[str, Any] | None:
        """Reset the environment, the planner and the safety filter, open the recording and submit
        the first observation. None when stopped first, a result dict when the reset failed."""
        cfg, env, planner = self.config, self.env, self._planner
        assert planner is not None
        seed = cfg.seed + i
        # a run that starts paused resets first (the viewer shows the first frame), then waits
        if self._gate(pause_blocks=not (i == 0 and cfg.start_paused)) == "stop":
            return None
        self._episode_i, self._step = -1, 0
        self._set(state="resetting", episode=i, seed=seed, step=0)
        try:
            obs = env.reset(seed=seed, options=dict(cfg.options))
        except Exception as e:
            self.error = f"reset failed: {type(e).__name__}: {e}"
            return {"episode": i, "seed": seed, "error": self.error, "steps": 0}
        self._held = False
        info = getattr(env, "info", None) or StepInfo()
        obs_t = time.perf_counter()
        planner.reset(seed)
        self.safety.reset(obs.state)
        path = None
        if self.recorder is not None:
            path = self.recorder.begin(f"{self._prefix(seed)}_incomplete", episode_meta(self, obs, seed, i))
        self._episode_i = i
        self._set(episode=i, seed=seed, step=0, path=str(path) if path else None, info=_info_dict(info),
                  action=None, chunk=None)
        st = self.run_stats
        ep = EpisodeState(index=i, seed=seed, obs=obs, obs_t=obs_t, info=info, path=path,
                          t_start=time.perf_counter(), next_tick=time.perf_counter(),
                          interventions0=sum(st.interventions.values()), rules0=Counter(st.by_rule),
                          clip_minor0=st.clip_minor)
        planner.submit(obs, ep.key)
        self._last_send = None
        self._give_up = None
        return ep

    def _replan(self, ep: EpisodeState) -> None:
        ep.key += 1
        self._planner.replan()
        self._planner.submit(ep.obs, ep.key)

    def _tick(self, ep: EpisodeState) -> str | dict[str, Any] | None:
        """One pass of the control loop: ``"end"`` when the episode is over (done, step limit,
        stop), a result dict when it broke off, None to go round again (waited, held, replanned
        or stepped)."""
        cfg, env, planner = self.config, self.env, self._planner
        i, seed, k = ep.index, ep.seed, ep.step
        g = self._gate()
        if g == "stop":
            ep.stopped = self._stop_req
            self._hold("stop")
            return "end"
        if self._give_up is not None:
            return self._env_failed(i, seed, k, ep.path, ep.info, self._give_up, "watchdog")
        if self._held:
            # after a hold: the plan is stale if the world may have moved
            now = time.perf_counter()
            if self.frozen_world:
                ep.obs_t = now
            elif now - ep.obs_t + _age(ep.obs) > self.watchdog.max_obs_age_s:
                try:
                    ep.obs = env.observe()
                except Exception as e:
                    return self._env_failed(i, seed, k, ep.path, ep.info, e, "observe")
                ep.obs_t = time.perf_counter()
                self._replan(ep)
            ep.next_tick = max(ep.next_tick, now)
        if cfg.realtime and g == "go":
            delay = ep.next_tick - time.perf_counter()
            if delay > 0 and self._wake.wait(delay):
                return None  # interrupted: re-check the gate
        obs = ep.obs
        age = time.perf_counter() - ep.obs_t + _age(obs)
        if not self.frozen_world and age > self.watchdog.max_obs_age_s:
            self._watchdog(k, "stale_observation", {"age_ms": age * 1e3})
            ep.next_tick += self.period
            return None
        # the robot stands still until the first action of an episode: waiting for the first
        # inference (model warm-up, an empty asynchronous plan) is not a missed deadline
        until = ep.obs_t + (max(self.watchdog.deadline_s, FIRST_DEADLINE_S) if k == 0 else self.watchdog.deadline_s)
        try:
            status, dec = planner.wait(ep.key, until, self._interrupted)
        except RuntimeError as e:  # the controller raised: hold, keep the recording, end the run
            return self._env_failed(i, seed, k, ep.path, ep.info, e, "controller")
        if status == "interrupted":
            return None
        if status == "late":
            self._watchdog(k, "inference_deadline", {"deadline_ms": self.watchdog.deadline_s * 1e3,
                                                     "waited_ms": (time.perf_counter() - ep.obs_t) * 1e3})
            ep.next_tick = time.perf_counter() + self.period
            return None
        assert dec is not None
        st = self.run_stats
        checked = self.safety.check(dec.action, obs.state)
        safe, ivs = checked.action, checked.interventions
        if checked.minor:  # within the tolerance: applied, counted apart, not an intervention
            st.clip_minor += 1
            for v in checked.minor:
                st.clip_minor_by_rule[rule_name(v.rule)] += 1
        if ivs:
            st.interventions["safety"] += 1
            for v in ivs:
                st.by_rule[rule_name(v.rule)] += 1
            self._event("safety", {"rules": [v.rule for v in ivs], "names": [rule_name(v.rule) for v in ivs],
                                   "dims": {v.rule: v.dims for v in ivs},
                                   "requested": dec.action.tolist(),
                                   "sent": safe.tolist() if safe is not None else None})
        if safe is None:
            self._watchdog(k, "non_finite_action", {})
            self._replan(ep)
            return None
        if self.latch.is_set or self._stop_req:
            return None
        t_send = time.perf_counter()
        try:
            if self._held and self._release is not None:
                self._release()  # our own hold latched the robot side: lift it, then move
            nxt, info = env.step(safe)
        except Exception as e:
            if _preempted(e) and (self.latch.is_set or self._stop_req):
                self._held = True  # our own e-stop / stop held the robot first: nothing moved
                return None
            return self._env_failed(i, seed, k, ep.path, ep.info, e, "step", action=safe)
        ep.info = info
        t_back = time.perf_counter()
        self._held = False
        self._watch_reason = self._watch_since = None
        if self._last_send is not None:
            st.periods.append(t_send - self._last_send)
        self._last_send = t_send
        env_ms = (t_back - t_send) * 1e3
        st.env_ms.append(env_ms)
        st.act_ms.append(dec.act_ms)
        if dec.replanned:
            st.infer_ms.append(dec.infer_ms)
        timing = {"infer_ms": dec.infer_ms, "env_ms": env_ms, "obs_age_ms": age * 1e3,
                  "cycle_ms": (t_back - ep.obs_t) * 1e3}
        if self.recorder is not None:
            self.recorder.frame(recorded_frame(obs, safe, dec, bool(ivs), timing, t_send - ep.t_start,
                                               getattr(self.controller, "chunk_shape", None)))
        self._step = k + 1
        self.broadcast.publish(LiveFrame(
            episode=i, step=k, obs=obs, next_obs=nxt, action=safe, policy_action=dec.action, chunk=dec.chunk,
            replanned=dec.replanned, info=info, interventions=[v.rule for v in ivs], timing=timing,
            state=self._state, minor=[v.rule for v in checked.minor]))
        self._set(step=k + 1, action=safe.tolist(), chunk=None if dec.chunk is None else dec.chunk.tolist(),
                  info=_info_dict(info))
        ep.obs, ep.obs_t = nxt, t_back
        ep.step = k = k + 1
        if info.done or (cfg.max_steps is not None and k >= cfg.max_steps):
            return "end"
        ep.key += 1
        planner.submit(ep.obs, ep.key)
        ep.next_tick += self.period
        if ep.next_tick < time.perf_counter():
            st.overruns += 1
            ep.next_tick = time.perf_counter()
        return None

    def _end(self, ep: EpisodeState) -> dict[str, Any]:
        """Close the episode: its outcome, the recording renamed after it, the result dict."""
        st, info, stopped, seed = self.run_stats, ep.info, ep.stopped, ep.seed
        n_iv = sum(st.interventions.values()) - ep.interventions0
        by_rule = {k_: v for k_, v in (st.by_rule - ep.rules0).items() if v > 0}
        n_minor = st.clip_minor - ep.clip_minor0
        outcome = {**info.outcome(), "seed": seed, "stopped": stopped, "interventions": n_iv,
                   "interventions_by_rule": by_rule, "clip_minor": n_minor,
                   "run_timing": {k_: v for k_, v in self.stats().items()
                                  if k_ in ("control_hz_p50", "jitter_ms_p99", "inference_ms_p95")}}
        if stopped:
            self._event("control", {"command": "stop", "reason": stopped})
        word = outcome_word(bool(info.success), info.failure, stopped)
        path = ep.path
        if self.recorder is not None:
            path = self.recorder.end(outcome, name=f"{self._prefix(seed)}_{word}")
            self._set(path=str(path))
        self._episode_i = -1
        return episode_result(ep.index, seed, self.policy_name, self.spec.task, word, info, ep.step, stopped, path,
                              None, interventions=n_iv, interventions_by_rule=by_rule, clip_minor=n_minor)

    def _prefix(self, seed: int) -> str:
        return episode_prefix(self.config.name, seed, self.policy_name, self.spec.task)

    def _watchdog(self, k: int, why: str, data: dict[str, Any]) -> None:
        """Hold for ``why``; one event (and one intervention) per hold, not per held tick. A hold
        that lasts ``HOLD_GIVE_UP_S`` ends the run (the robot stays held)."""
        now = time.perf_counter()
        if self._watch_reason != why or not self._held:
            self.run_stats.interventions["watchdog"] += 1
            self.run_stats.watchdog_reasons[why] += 1
            if why != "non_finite_action":  # already counted as the safety filter's non-finite rule
                self.run_stats.by_rule[rule_name(why)] += 1
            self._event("watchdog", {"reason": why, "name": rule_name(why), "held": True, **data})
            self._watch_reason = why
        if self._watch_since is None or not self._held:
            self._watch_since = now
        self._hold(why)
        if now - self._watch_since > HOLD_GIVE_UP_S:
            self._give_up = _GiveUp(f"the watchdog held the robot for {HOLD_GIVE_UP_S:.0f} s "
                                    f"({why.replace('_', ' ')}): ending the run")

    def _env_failed(self, i: int, seed: int, k: int, path: Any, info: StepInfo, e: BaseException, during: str,
                    action: np.ndarray | None = None) -> dict[str, Any]:
        """The environment broke (e.g. the bridge went away): hold if possible, keep the recording
        (incomplete, up to the last executed step), end the run."""
        from .bridge import BridgeHeld

        msg = f"{type(e).__name__}: {e}"
        if isinstance(e, BridgeHeld):
            # the robot side stopped the robot (dead-man, ...): treat it as an e-stop from the robot
            self.latch.trigger("bridge", f"the robot side holds the robot ({getattr(e, 'latch', None) or 'held'})")
        self.error = f"{during} failed at step {k}: {msg}"
        self._event("env_error", {"during": during, "error": msg,
                                  "unconfirmed_action": action.tolist() if action is not None else None})
        try:
            self._held = False
            self._hold("env_error")
        except Exception as h:  # the environment is what failed: its hold may fail the same way
            log.error("rollout: holding after the environment error failed too: %s", h)
        if self.recorder is not None:
            path = self.recorder.abort(self.error, {**info.outcome(), "seed": seed},
                                       name=f"{self._prefix(seed)}_interrupted")
            self._set(path=str(path))
        self._episode_i = -1
        return episode_result(i, seed, self.policy_name, self.spec.task, "interrupted", info, k, None, path,
                              self.error)

def _preempted(e: BaseException) -> bool:
    """A bridge refusal caused by a stop (cancelled, or held by a stop or e-stop), not a failure."""
    code = getattr(e, "code", None)
    return code == "cancelled" or (code == "held" and getattr(e, "latch", None) in ("stop", "estop"))


def _age(obs: Observation) -> float:
    a = obs.extras.get("age_s", 0.0) if obs.extras else 0.0
    return float(a) if isinstance(a, (int, float)) else 0.0


def _info_dict(info: StepInfo) -> dict[str, Any]:
    return {"success": bool(info.success), "milestones": dict(info.milestones), "failure": info.failure,
            "done": bool(info.done), "step": int(info.step)}
