"""Shadow mode: a policy on a live observation stream whose actions are never executed
(docs/rollout.md, "Shadow mode").

Before the operator arms a robot, ``workbench shadow`` runs the policy on what the robot sees and
checks every predicted chunk against what a live run would do with it:

- **the stream**: a robot bridge joined with the ``observe`` role (it may request observations and
  may never send an action: the bridge refuses ``step`` / ``reset`` / ``release`` / ``stop`` from it
  with a ``forbidden`` error), or the embedded simulator, frozen at its reset state or moved by the
  task's scripted expert (``drive="expert"``, a stand-in for an operator) while the policy only
  watches;
- **each tick** (at the control rate): the newest observation, a fresh chunk predicted from it
  (the controller is re-seeded with ``seed + tick``, so a DP sampler is reproducible), and for each
  of the chunk's actions, in order, starting from the measured state: what the safety filter would
  change (``safety.SafetyFilter``: bounds, workspace box, step limit, non-finite; clips within the
  tolerance counted apart as minor) and whether the bridge would refuse it unfiltered
  (``limits.ActionLimits``: outside the driver's declared action bounds);
- **jumps**: the largest distance (m, position dims) between a chunk and the previous one over the
  steps they share (the previous chunk shifted by one tick); above ``jump_m`` (default the safety
  step limit) it is flagged;
- **latency**: a tick whose controller call took longer than the deadline (default one control
  period) is an overrun; an observation older than ``max_obs_age_s`` (default two periods) is stale.

The report (:meth:`ShadowRun.run`, JSON) holds every tick (chunk, flags, timings) and a summary with
a verdict: ``clear`` when nothing was flagged, else ``review`` with the reasons; :func:`report_text`
is the readable version and :func:`draw_report` draws every chunk in 3-D against the workspace box
(projected through the reference camera onto the newest frame, plus top and side views). The
viewer's Rollout tab (``workbench/viewer/shadow_panel.py``) runs the same engine and draws each
chunk into its interactive 3-D scene as it comes (``ShadowRun(on_tick=...)``); nothing here knows it.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Annotated, Any, Callable

import numpy as np
import tyro

from .limits import ActionLimits, ActionRefused
from .safety import SafetyConfig, SafetyFilter, rule_name

FORMAT = "workbench-shadow-report"
DRIVES = ("none", "expert")


class ShadowError(ValueError):
    """Shadow mode cannot run as asked (the message names the problem)."""


@dataclass(frozen=True)
class ShadowConfig:
    """``ticks`` observations at ``rate_hz`` (None: the stream's control rate; 0: as fast as
    possible); ``jump_m`` (None: the safety step limit); ``deadline_s`` / ``max_obs_age_s`` (None:
    one / two control periods); ``seed`` of the controller's per-tick re-seeding."""

    ticks: int = 20
    rate_hz: float | None = None
    jump_m: float | None = None
    deadline_s: float | None = None
    max_obs_age_s: float | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if self.ticks < 1:
            raise ShadowError(f"ticks must be >= 1, got {self.ticks}")
        if self.rate_hz is not None and not (math.isfinite(self.rate_hz) and self.rate_hz >= 0):
            raise ShadowError(f"rate must be >= 0 Hz, got {self.rate_hz}")
        for name in ("jump_m", "deadline_s", "max_obs_age_s"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ShadowError(f"{name} must be positive, got {v}")


# ----------------------------------------------------------------------------------------------
# streams


class SimStream:
    """The embedded simulator as an observation stream: reset with ``seed``; each ``next()`` is the
    reset frame again (``drive="none"``: nothing moves) or the frame after one step of the task's
    scripted expert (``drive="expert"``). ``steps``: the simulator steps taken (by the expert only)."""

    def __init__(self, task: str, seed: int = 0, drive: str = "none", options: dict[str, Any] | None = None) -> None:
        from stereopatch.evaluation.controllers import ExpertController

        from .drivers import make_sim_env

        if drive not in DRIVES:
            raise ShadowError(f"drive must be one of {', '.join(DRIVES)}, got {drive!r}")
        self.name = f"sim:{task}"
        self.env = make_sim_env(task)
        try:
            self._obs = self.env.reset(seed, options=dict(options or {}))
            self._expert = ExpertController(self.env) if drive == "expert" else None
            if self._expert is not None:
                self._expert.reset(seed)
        except BaseException:
            self.env.close()
            raise
        self._info = None
        self._first = True
        self.steps = 0
        self.ended = False

    @property
    def spec(self) -> Any:
        return self.env.spec

    def next(self) -> Any:
        if self._first or self._expert is None or self.ended:
            self._first = False
            return self._obs
        self._obs, self._info = self.env.step(self._expert.act(self._obs, self._info))
        self.steps += 1
        self.ended = bool(self._info.done)
        return self._obs

    def robot_steps(self) -> int:
        return self.steps

    def close(self) -> None:
        self.env.close()


class BridgeStream:
    """A robot bridge joined with the ``observe`` role: ``next()`` asks for the newest observation.
    ``robot_steps()``: the steps the bridge's robot has taken (its ``status``), which only its
    controlling client can change."""

    def __init__(self, url: str, token: str | None = None, token_file: str | None = None) -> None:
        from .bridge import BridgeEnv
        from .targets import check as check_target

        check_target(url)
        self.name = url
        self.env = BridgeEnv(url, token, role="observe", token_file=token_file, client="workbench-shadow")

    @property
    def spec(self) -> Any:
        return self.env.spec

    def next(self) -> Any:
        from .bridge import BridgeRequestError

        try:
            return self.env.observe()
        except BridgeRequestError as e:
            if e.code == "driver":
                raise ShadowError(f"the bridge has no observation to give ({e}); has its robot been reset?") from None
            raise

    def robot_steps(self) -> int:
        return int(self.env.status().get("steps") or 0)

    def close(self) -> None:
        self.env.close()


def open_stream(source: str, *, seed: int = 0, drive: str = "none", token: str | None = None,
                token_file: str | None = None) -> Any:
    """``sim:TASK`` -> :class:`SimStream`; ``ws://HOST:PORT`` -> :class:`BridgeStream` (observe role)."""
    if source.startswith("sim:"):
        if token or token_file:
            raise ShadowError("--token / --token-file are for a bridge (--source ws://HOST:PORT)")
        from stereopatch.envs.tasks import TASKS

        task = source[4:]
        if task not in TASKS:
            raise ShadowError(f"unknown task {task!r}; known: {', '.join(sorted(TASKS))}")
        return SimStream(task, seed=seed, drive=drive)
    if source.startswith(("ws://", "wss://")):
        if drive != "none":
            raise ShadowError("--drive moves the embedded simulator only; a bridge's robot is moved by its own controller")
        return BridgeStream(source, token, token_file)
    raise ShadowError(f"source {source!r}: expected sim:TASK or ws://HOST:PORT")


# ----------------------------------------------------------------------------------------------
# checks of one chunk


def position_dims(spec: Any) -> list[int]:
    names = list(spec.action_names)
    return [names.index(n) for n in ("x", "y", "z")] if all(n in names for n in ("x", "y", "z")) else []


def check_chunk(chunk: np.ndarray, state: np.ndarray, safety: SafetyFilter, limits: ActionLimits) -> dict[str, Any]:
    """What a live run would make of ``chunk (H, A)`` sent from ``state``: per rule, the chunk steps
    the safety filter would change (``clips``, with the dims' names) and those within the
    tolerance (``minor``); the steps the bridge would refuse unfiltered (``outside_limits``: beyond
    the filter's clip tolerance; ``outside_limits_minor``: within it, which the filter clips anyway)."""
    names = list(limits.names)
    safety.reset(state)
    clips: dict[str, list[int]] = {}
    dims: dict[str, set[str]] = {}
    minor: dict[str, list[int]] = {}
    outside: list[int] = []
    outside_minor: list[int] = []
    outside_dims: set[str] = set()
    tol = np.asarray(safety.tol, np.float64)
    for j, a in enumerate(np.asarray(chunk, np.float64)):
        try:
            limits.check(np.asarray(a, np.float64))
        except ActionRefused as e:
            excess = np.maximum(np.maximum(limits.low - a, a - limits.high), 0.0)
            if e.code == "out_of_bounds" and np.all(excess <= tol):
                outside_minor.append(j)  # by no more than the filter's tolerance (a -0.003 gripper command)
            else:
                outside.append(j)
                outside_dims.update(e.dims or names)
        r = safety.check(a.astype(np.float32), state)
        for v in r.interventions:
            clips.setdefault(v.rule, []).append(j)
            dims.setdefault(v.rule, set()).update(names[i] for i in v.dims)
        for v in r.minor:
            minor.setdefault(v.rule, []).append(j)
    return {"clips": {rule_name(k): v for k, v in clips.items()},
            "clipped_dims": {rule_name(k): sorted(v) for k, v in dims.items()},
            "minor": {rule_name(k): v for k, v in minor.items()},
            "outside_limits": outside, "outside_dims": sorted(outside_dims), "outside_limits_minor": outside_minor}


FLAGS = ("clip", "outside limits", "jump", "overrun", "stale")


def tick_flags(tick: dict[str, Any]) -> list[str]:
    """What was flagged in one tick of the report, in :data:`FLAGS` order: ``clip`` (the safety
    filter would change an action beyond its tolerance), ``outside limits`` (the bridge would refuse
    an action), ``jump`` (from the previous chunk), ``overrun`` (inference past the deadline),
    ``stale`` (an old observation). Empty for a clean tick."""
    got = {"clip": bool(tick["clips"]), "outside limits": bool(tick["outside_limits"]), "jump": bool(tick["jump"]),
           "overrun": bool(tick["overrun"]), "stale": bool(tick["stale"])}
    return [f for f in FLAGS if got[f]]


def chunk_jump(prev: np.ndarray | None, cur: np.ndarray, pos: list[int], shift: int = 1) -> float | None:
    """Largest position distance (m) between ``cur`` and ``prev`` shifted by ``shift`` steps, over
    the steps they share; None without a previous chunk, position dims or a shared step."""
    if prev is None or not pos:
        return None
    a, b = np.asarray(prev, np.float64)[shift:, pos], np.asarray(cur, np.float64)[:, pos]
    n = min(len(a), len(b))
    if n == 0:
        return None
    return float(np.linalg.norm(a[:n] - b[:n], axis=1).max())


# ----------------------------------------------------------------------------------------------
# the run


class ShadowRun:
    """Shadow ``controller`` on ``stream`` (see the module docstring); ``stop()`` from any thread
    ends it after the current tick. ``on_tick(tick)``: called on the run's thread with each tick's
    entry of the report (the same dict, to be read, not changed) as soon as it is checked, before
    the wait for the next tick (its time is in no tick's timings; the viewer draws the chunk
    there)."""

    def __init__(self, stream: Any, controller: Any, config: ShadowConfig | None = None, *,
                 safety: SafetyConfig | None = None, policy_name: str = "",
                 on_tick: Callable[[dict[str, Any]], None] | None = None) -> None:
        self.stream, self.controller, self.on_tick = stream, controller, on_tick
        self.config = cfg = config or ShadowConfig()
        self.spec = spec = stream.spec
        check = getattr(controller, "check", None)
        if check is not None:
            try:
                check(spec)
            except ValueError as e:
                raise ShadowError(str(e)) from None
        self.rate_hz = float(cfg.rate_hz if cfg.rate_hz not in (None, 0) else spec.control_hz)
        self.realtime = cfg.rate_hz != 0
        self.period = 1.0 / self.rate_hz
        self.safety_config = safety or SafetyConfig()
        self.safety = SafetyFilter(spec, self.safety_config)
        self.limits = ActionLimits(spec)
        self.pos = position_dims(spec)
        self.jump_m = float(cfg.jump_m if cfg.jump_m is not None else self.safety_config.max_step_m)
        self.deadline_s = float(cfg.deadline_s if cfg.deadline_s is not None else self.period)
        self.max_age_s = float(cfg.max_obs_age_s if cfg.max_obs_age_s is not None else 2 * self.period)
        self.policy_name = policy_name
        self._stop = threading.Event()
        self.last_obs: Any = None

    def stop(self) -> None:
        self._stop.set()

    def _chunk(self, obs: Any, tick: int) -> tuple[np.ndarray, float, float]:
        """(chunk (H, A), inference ms, whole call ms) of a fresh prediction from ``obs``."""
        ctrl = self.controller
        ctrl.reset(self.config.seed + tick)
        t0 = time.perf_counter()
        action = np.asarray(ctrl.act(obs, None), np.float32)
        act_ms = (time.perf_counter() - t0) * 1e3
        dec = getattr(ctrl, "last", None)
        chunk = getattr(dec, "chunk", None)
        chunk = action[None] if chunk is None else np.asarray(chunk, np.float32)
        return chunk, float(getattr(dec, "infer_ms", 0.0) or act_ms), act_ms

    def run(self) -> dict[str, Any]:
        """Shadow ``config.ticks`` observations; returns the report (module docstring)."""
        cfg, stream = self.config, self.stream
        steps0 = stream.robot_steps()
        ticks: list[dict[str, Any]] = []
        prev = None
        t_start = next_tick = time.perf_counter()
        for k in range(cfg.ticks):
            if self._stop.is_set() or getattr(stream, "ended", False):
                break
            if self.realtime:
                delay = next_tick - time.perf_counter()
                if delay > 0 and self._stop.wait(delay):
                    break
            t_obs = time.perf_counter()
            obs = stream.next()
            self.last_obs = obs
            age = obs.extras.get("age_s", 0.0) if obs.extras else 0.0
            age = float(age) if isinstance(age, (int, float)) else 0.0
            chunk, infer_ms, act_ms = self._chunk(obs, k)
            state = np.asarray(obs.state, np.float32)
            checks = check_chunk(chunk, state, self.safety, self.limits)
            jump = chunk_jump(prev, chunk, self.pos)
            prev = chunk
            ticks.append({"tick": k, "t_s": t_obs - t_start, "obs_age_ms": age * 1e3, "infer_ms": infer_ms,
                          "act_ms": act_ms, "overrun": act_ms > self.deadline_s * 1e3, "stale": age > self.max_age_s,
                          "state": state.tolist(), "chunk": chunk.tolist(), "jump_m": jump,
                          "jump": jump is not None and jump > self.jump_m, **checks})
            if self.on_tick is not None:
                self.on_tick(ticks[-1])
            next_tick += self.period
            if next_tick < time.perf_counter():
                next_tick = time.perf_counter()
        steps1 = stream.robot_steps()
        return self._report(ticks, steps0, steps1, time.perf_counter() - t_start)

    def _report(self, ticks: list[dict[str, Any]], steps0: int, steps1: int, wall_s: float) -> dict[str, Any]:
        spec = self.spec
        by_rule: dict[str, int] = {}
        for t in ticks:
            for rule, js in t["clips"].items():
                by_rule[rule] = by_rule.get(rule, 0) + len(js)
        n_actions = sum(len(t["chunk"]) for t in ticks)
        jumps = [t["jump_m"] for t in ticks if t["jump_m"] is not None]
        infer = [t["infer_ms"] for t in ticks]
        summary = {
            "ticks": len(ticks), "actions_checked": n_actions, "would_clip": by_rule,
            "chunks_with_clips": sum(bool(t["clips"]) for t in ticks),
            "minor_clips": sum(len(js) for t in ticks for js in t["minor"].values()),
            "outside_limits": sum(len(t["outside_limits"]) for t in ticks),
            "chunks_outside_limits": sum(bool(t["outside_limits"]) for t in ticks),
            "outside_limits_minor": sum(len(t["outside_limits_minor"]) for t in ticks),
            "jumps": sum(t["jump"] for t in ticks), "jump_max_m": max(jumps) if jumps else None,
            "overruns": sum(t["overrun"] for t in ticks), "stale": sum(t["stale"] for t in ticks),
            "infer_ms_p50": float(np.percentile(infer, 50)) if infer else None,
            "infer_ms_p95": float(np.percentile(infer, 95)) if infer else None,
        }
        reasons = []
        if summary["chunks_with_clips"]:
            reasons.append(f"{summary['chunks_with_clips']} of {len(ticks)} chunks would be clipped by the safety "
                           f"filter ({', '.join(f'{r} {n}' for r, n in sorted(by_rule.items()))} actions)")
        if summary["outside_limits"]:
            reasons.append(f"{summary['outside_limits']} predicted actions are outside the robot's action limits "
                           f"(beyond the clip tolerance; dims {', '.join(sorted({d for t in ticks for d in t['outside_dims']}))})")
        if summary["jumps"]:
            reasons.append(f"{summary['jumps']} jumps between consecutive chunks above {self.jump_m * 1e3:.0f} mm "
                           f"(largest {summary['jump_max_m'] * 1e3:.0f} mm)")
        if summary["overruns"]:
            reasons.append(f"{summary['overruns']} inference overruns (> {self.deadline_s * 1e3:.0f} ms)")
        if summary["stale"]:
            reasons.append(f"{summary['stale']} stale observations (> {self.max_age_s * 1e3:.0f} ms old)")
        summary["verdict"] = "review" if reasons else "clear"
        summary["reasons"] = reasons
        return {"format": FORMAT, "version": 1, "source": getattr(self.stream, "name", ""),
                "policy": self.policy_name, "task": spec.task, "rate_hz": self.rate_hz, "realtime": self.realtime,
                "deadline_ms": self.deadline_s * 1e3, "max_obs_age_ms": self.max_age_s * 1e3,
                "jump_threshold_m": self.jump_m, "action_names": list(spec.action_names),
                "action_limits": self.limits.to_dict(),
                "workspace": {"low": [float(x) for x in spec.workspace_low],
                              "high": [float(x) for x in spec.workspace_high]},
                "safety": self.safety_config.to_dict(), "executed_actions": 0,
                "robot_steps": {"before": steps0, "after": steps1}, "wall_s": wall_s,
                "summary": summary, "ticks": ticks}


# ----------------------------------------------------------------------------------------------
# the readable report and the drawing


def report_text(report: dict[str, Any]) -> str:
    """A few lines for the operator: the verdict first, then what was flagged."""
    s = report["summary"]
    lines = [f"shadow: {report.get('policy') or 'controller'} on {report.get('source')} "
             f"({s['ticks']} observations at {report['rate_hz']:g} Hz, no action executed)",
             f"verdict: {s['verdict'].upper()}"]
    lines += [f"  - {r}" for r in s["reasons"]]
    p50 = s["infer_ms_p50"]
    lines.append(f"  inference p50 {p50:.1f} ms / p95 {s['infer_ms_p95']:.1f} ms (deadline "
                 f"{report['deadline_ms']:.0f} ms)" if p50 is not None else "  no inference")
    if s["minor_clips"] or s["outside_limits_minor"]:
        lines.append(f"  within the clip tolerance (not flagged): {s['minor_clips']} minor clips, "
                     f"{s['outside_limits_minor']} actions just outside the limits")
    rs = report["robot_steps"]
    moved = rs["after"] - rs["before"]
    lines.append(f"  the robot took {moved} step(s) meanwhile" + (" (moved by its own controller, not by this shadow)"
                                                                 if moved else ""))
    return "\n".join(lines)


def _box_edges(lo: np.ndarray, hi: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    return [(corners[i], corners[j]) for i in range(8) for j in range(i + 1, 8)
            if np.sum(corners[i] != corners[j]) == 1]


def draw_report(report: dict[str, Any], obs: Any = None, size: int = 360) -> np.ndarray:
    """An RGB picture (uint8) of every chunk against the workspace box and the robot's action
    limits: the newest frame with the box and the chunks projected through its camera (when
    calibrated), a top view (x-y), a side view (x-z) and :func:`draw_limits` (every dimension
    against its limits). Chunks with a flag are red, the others green; the workspace box is
    yellow, the position limits blue."""
    import cv2

    names = report["action_names"]
    if not all(n in names for n in ("x", "y", "z")):
        raise ShadowError(f"the actions ({', '.join(names)}) have no x, y, z to draw")
    pos = [names.index(n) for n in ("x", "y", "z")]
    lo, hi = np.asarray(report["workspace"]["low"]), np.asarray(report["workspace"]["high"])
    lim = report["action_limits"]
    a_lo, a_hi = np.asarray(lim["low"], np.float64)[pos], np.asarray(lim["high"], np.float64)[pos]
    chunks = [(np.asarray(t["chunk"])[:, pos], bool(t["clips"] or t["outside_limits"] or t["jump"]))
              for t in report["ticks"]]
    panels = []
    if obs is not None and getattr(obs, "camera", None) is not None:
        from stereopatch.core.geometry import project

        img = np.ascontiguousarray(np.asarray(obs.rgb, np.uint8)).copy()

        def px(p: np.ndarray) -> list[tuple[int, int]] | None:
            uv, z = project(np.atleast_2d(p), obs.camera)
            return None if not np.all(z > 0) else [(int(round(u)), int(round(v))) for u, v in uv]

        for (a, b), colour, width in [(e, (230, 200, 0), 3) for e in _box_edges(lo, hi)] + \
                [(e, (60, 90, 230), 1) for e in _box_edges(a_lo, a_hi)]:
            q = px(np.stack([a, b]))
            if q:
                cv2.line(img, q[0], q[1], colour, width, cv2.LINE_AA)
        for c, bad in chunks:
            q = px(c)
            if q:
                cv2.polylines(img, [np.array(q, np.int32)], False, (230, 40, 40) if bad else (40, 200, 60), 1,
                              cv2.LINE_AA)
        h = size
        panels.append(cv2.resize(img, (int(img.shape[1] * h / img.shape[0]), h), interpolation=cv2.INTER_AREA))

    def view(i: int, j: int, label: str) -> np.ndarray:
        pic = np.full((size, size, 3), 255, np.uint8)
        pts = np.concatenate([np.stack([lo, hi, a_lo, a_hi])] + [c for c, _ in chunks])
        mn, mx = pts.min(0), pts.max(0)
        span = max(mx[i] - mn[i], mx[j] - mn[j], 1e-6) * 1.15
        cx, cy = (mn[i] + mx[i]) / 2, (mn[j] + mx[j]) / 2

        def to(p: np.ndarray) -> np.ndarray:
            return np.stack([(p[:, i] - cx) / span * size + size / 2, size / 2 - (p[:, j] - cy) / span * size],
                            -1).round().astype(np.int32)

        r = to(np.array([[lo[0], lo[1], lo[2]], [hi[0], hi[1], hi[2]]]))
        cv2.rectangle(pic, tuple(int(v) for v in r[0]), tuple(int(v) for v in r[1]), (230, 190, 0), 3)
        r = to(np.stack([a_lo, a_hi]))
        cv2.rectangle(pic, tuple(int(v) for v in r[0]), tuple(int(v) for v in r[1]), (60, 90, 230), 1)
        for c, bad in chunks:
            cv2.polylines(pic, [to(c)], False, (220, 30, 30) if bad else (30, 170, 50), 1, cv2.LINE_AA)
            cv2.circle(pic, tuple(int(v) for v in to(c[:1])[0]), 2, (0, 0, 0), -1)
        cv2.putText(pic, label, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(pic, "yellow: workspace box, blue: action limits", (8, size - 10), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4, (60, 60, 60), 1, cv2.LINE_AA)
        return pic

    panels += [view(0, 1, "top view: x right, y up"), view(0, 2, "side view: x right, z up"),
               draw_limits(report, size)]
    return np.concatenate(panels, axis=1)


def draw_limits(report: dict[str, Any], size: int = 360) -> np.ndarray:
    """One strip per action dimension: every chunk's values over its steps (left to right) against
    the robot's action limits (the band between the two blue lines, its values printed); a chunk
    with a flag is red, the others green."""
    import cv2

    names, lim = report["action_names"], report["action_limits"]
    lo, hi = np.asarray(lim["low"], np.float64), np.asarray(lim["high"], np.float64)
    ticks = [(np.asarray(t["chunk"], np.float64), bool(t["clips"] or t["outside_limits"] or t["jump"]))
             for t in report["ticks"]]
    pic = np.full((size, size, 3), 255, np.uint8)
    strip, left, right = size // max(1, len(names)), 8, size - 8
    font = cv2.FONT_HERSHEY_SIMPLEX
    for d, name in enumerate(names):
        top, bot = d * strip + 18, (d + 1) * strip - 6
        vals = np.concatenate([[lo[d], hi[d]]] + [c[:, d] for c, _ in ticks])
        vals = vals[np.isfinite(vals)]
        span = max(float(vals.max() - vals.min()), 1e-6)
        v0, v1 = float(vals.min()) - 0.1 * span, float(vals.max()) + 0.1 * span

        def y(v: np.ndarray) -> np.ndarray:
            return np.round(bot - (np.asarray(v) - v0) / (v1 - v0) * (bot - top)).astype(np.int32)

        cv2.rectangle(pic, (left, int(y(hi[d]))), (right, int(y(lo[d]))), (235, 240, 255), -1)
        for v in (lo[d], hi[d]):
            cv2.line(pic, (left, int(y(v))), (right, int(y(v))), (60, 90, 230), 1)
        for c, bad in ticks:
            col = c[:, d]
            xs = np.round(np.linspace(left, right, len(col))).astype(np.int32) if len(col) > 1 else np.array([left])
            ok, colour = np.isfinite(col), (220, 30, 30) if bad else (30, 170, 50)
            pts = np.stack([xs[ok], y(col[ok])], -1)
            cv2.polylines(pic, [pts], False, colour, 1, cv2.LINE_AA)
            if len(pts) == 1:  # a one-step chunk (the scripted expert's)
                cv2.circle(pic, (int(pts[0, 0]), int(pts[0, 1])), 3, colour, -1)
        cv2.putText(pic, f"{name}: limits [{lo[d]:.3g}, {hi[d]:.3g}]", (left, d * strip + 13), font, 0.4,
                    (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(pic, "chunk steps ->", (right - 100, size - 4), font, 0.35, (90, 90, 90), 1, cv2.LINE_AA)
    return pic


# ----------------------------------------------------------------------------------------------
# command line


def shadow_cli(policy: str, source: str = "sim:stack_extract", ticks: int = 20, seed: int = 0,
               drive: str = "none", rate: float | None = None, jump_mm: float | None = None,
               deadline_ms: float | None = None, max_step_m: float = 0.03, token: str | None = None,
               token_file: str | None = None, out: str | None = None, device: str = "auto", threads: int = 1,
               json_out: Annotated[bool, tyro.conf.arg(name="json")] = False) -> int:
    """Shadow mode: run a policy on a live observation stream without executing its actions, and
    report what a live run would do with its chunks (safety-filter clips, actions outside the
    robot's limits, jumps between consecutive chunks, inference overruns) before the robot is armed.

    Args:
        policy: a policy checkpoint directory, or ``expert``.
        source: ``ws://HOST:PORT`` (a ``workbench bridge``, joined with the observe role: it cannot
            move the robot) or ``sim:TASK`` (the embedded simulator).
        ticks: observations to shadow.
        seed: simulator reset seed (sim:) and the base of the controller's per-tick seeds.
        drive: sim: only: ``none`` (the scene stays at its reset state) or ``expert`` (the task's
            scripted expert moves the simulated robot while the policy watches).
        rate: observations per second (default: the stream's control rate; 0: as fast as possible).
        jump_mm: flag a jump between consecutive chunks above this (default: the step limit).
        deadline_ms: an inference slower than this is an overrun (default: one control period).
        max_step_m: the safety filter's per-step limit of each position target (m), as in a rollout.
        token: bridge token (default: --token-file, WORKBENCH_BRIDGE_TOKEN, the loopback token file).
        token_file: file holding the bridge token.
        out: write the report to this folder: report.json, summary.txt and chunks.png.
        device: where the policy runs: auto, cpu, cuda, cuda:N or mps.
        threads: torch intra-op threads (0: torch's default).
        json_out: print the report as one JSON line on stdout (else the readable summary).
    """
    import sys

    from stereopatch.core.jsonsafe import dumps

    try:
        cfg = ShadowConfig(ticks=ticks, rate_hz=rate, jump_m=None if jump_mm is None else jump_mm / 1e3,
                           deadline_s=None if deadline_ms is None else deadline_ms / 1e3, seed=seed)
        if policy != "expert":
            import os

            from stereopatch.core.device import resolve_device

            resolve_device(device)  # an unavailable device first, as every model command does
            if not os.path.isdir(policy):
                raise ShadowError(f"policy {policy!r} is neither 'expert' nor a checkpoint directory")
        stream = open_stream(source, seed=seed, drive=drive, token=token, token_file=token_file)
    except (ShadowError, ValueError) as e:
        print(f"workbench shadow: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # the bridge did not answer, refused the token, ...
        print(f"workbench shadow: {e}", file=sys.stderr)
        return 2
    try:
        if policy == "expert":
            from stereopatch.evaluation.controllers import ExpertController

            env = getattr(stream, "env", None)
            if not hasattr(env, "task_state"):
                raise ShadowError("the scripted expert needs the simulator's state: shadow it on sim:TASK")
            ctrl = ExpertController(env)
        else:
            import torch

            from stereopatch.core.device import resolve_device
            from stereopatch.evaluation.controllers import PolicyController
            from stereopatch.checkpoint.store import load_policy
            from pathlib import Path

            if threads > 0:
                torch.set_num_threads(threads)
            ctrl = PolicyController(load_policy(policy, device=resolve_device(device)), name=Path(policy).name)
        run = ShadowRun(stream, ctrl, cfg, safety=SafetyConfig(max_step_m=max_step_m), policy_name=policy)
        report = run.run()
    except ShadowError as e:
        print(f"workbench shadow: {e}", file=sys.stderr)
        return 2
    finally:
        stream.close()
    text = report_text(report)
    if out:
        from pathlib import Path

        import cv2

        d = Path(out)
        d.mkdir(parents=True, exist_ok=True)
        (d / "report.json").write_text(dumps(report, what="shadow report", indent=1))
        (d / "summary.txt").write_text(text + "\n")
        if "x" in report["action_names"]:
            pic = draw_report(report, run.last_obs)
            cv2.imwrite(str(d / "chunks.png"), pic[:, :, ::-1])
    print(dumps(report, what="shadow report") if json_out else text)
    return 0
