"""Scripted experts that generate demonstrations for the tabletop tasks.

An expert reads the simulator's privileged state once per episode (``env.task_state()``), plans a
sequence of phases and then replays it. Every phase has a fixed duration computed when it starts
(distance / speed, plus a small bound), never a stopping tolerance: an expert that waits to be
within a tight tolerance hovers under noise, and a policy trained on it learns to hover. Small
Gaussian noise on the waypoints and on every action makes demonstrations vary.

    expert = make_expert(env, seed=0)
    obs = env.reset(seed); expert.reset()
    while not info.done: action = expert.act(obs, info); obs, info = env.step(action)

Actions are what the env takes: target gripper xyz (m) + gripper command (0 open, 1 closed).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from stereopatch.core.types import Observation
from .base import StepInfo
from .tabletop import TabletopEnv


@dataclass
class Phase:
    """Move the target linearly to ``goal`` over ``steps`` control steps, gripper at ``grip``.
    ``goal=None`` holds the position reached by the previous phase."""

    name: str
    goal: np.ndarray | None
    speed: float  # m/s, sets the duration from the distance
    grip: float
    min_steps: int = 1
    extra_steps: int = 0  # hold the goal this many steps after arriving


class ScriptedExpert:
    """Phase-sequence expert; subclasses implement ``plan(state) -> list[Phase]``."""

    def __init__(self, env: TabletopEnv, seed: int | None = None, noise: float = 1.0) -> None:
        self.env = env
        self.noise = float(noise)
        self.rng = np.random.default_rng(seed)
        self._phases: list[Phase] = []
        self._i = 0
        self._k = 0
        self._n = 0
        self._start = np.zeros(3)
        self._pos = np.zeros(3)
        self.phase_name = ""

    def plan(self, state: dict[str, Any]) -> list[Phase]:  # pragma: no cover - abstract
        raise NotImplementedError

    def reset(self, seed: int | None = None) -> None:
        """Plan a new episode; call after ``env.reset``. ``seed`` reseeds the expert's noise."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        state = self.env.task_state()
        self._phases = self.plan(state)
        self._pos = np.asarray(state["gripper"], dtype=np.float64).copy()
        self._i = -1
        self._next_phase()

    def _next_phase(self) -> None:
        self._i += 1
        self._k = 0
        self._start = self._pos.copy()
        if self._i >= len(self._phases):
            self.phase_name = "done"
            self._n = 1 << 30
            return
        ph = self._phases[self._i]
        goal = self._start if ph.goal is None else ph.goal
        dist = float(np.linalg.norm(goal - self._start))
        rate = self.env.spec.control_hz
        self._n = max(ph.min_steps, int(np.ceil(dist * rate / max(ph.speed, 1e-6))))
        self.phase_name = ph.name

    def _jitter(self, sigma: float, clip: float, size: int = 3) -> np.ndarray:
        return np.clip(self.rng.normal(0.0, sigma * self.noise, size), -clip * self.noise, clip * self.noise)

    def act(self, obs: Observation | None = None, info: StepInfo | None = None) -> np.ndarray:
        """The next action ``(4,) float32``: target xyz (m) + gripper command."""
        if self._i >= len(self._phases):
            return np.array([*self._pos, self._phases[-1].grip if self._phases else 0.0], dtype=np.float32)
        ph = self._phases[self._i]
        total = self._n + ph.extra_steps
        self._k += 1
        goal = self._start if ph.goal is None else ph.goal
        s = min(1.0, self._k / self._n)
        self._pos = self._start + s * (goal - self._start)
        target = self._pos + self._jitter(0.0008, 0.002)
        grip = ph.grip
        if self._k >= total:
            self._next_phase()
        lo, hi = self.env.spec.action_low, self.env.spec.action_high
        return np.clip(np.array([*target, grip], dtype=np.float32), lo, hi)


class StackExtractExpert(ScriptedExpert):
    """Side approach: descend beside the stack to the top block's height (the stack top stays in
    view of the top camera while the grasp height is decided), slide in, close, lift.

    ``grasp_dz`` (m) shifts the grasp height: a perturbed expert for failure-class tests and
    negative demonstrations (about -1 block height lifts two blocks, +3 cm closes on air)."""

    def __init__(self, env: TabletopEnv, seed: int | None = None, noise: float = 1.0, grasp_dz: float = 0.0) -> None:
        super().__init__(env, seed=seed, noise=noise)
        self.grasp_dz = float(grasp_dz)

    def plan(self, state: dict[str, Any]) -> list[Phase]:
        top = np.asarray(state["top_pos"], dtype=np.float64)
        hx = float(state["block_half"][0])
        # grasp a little above the top block's centre: the pads (down to 12 mm below the grasp
        # point) then clear the block underneath by >= 8 mm
        z = top[2] + 0.003 + self.grasp_dz + float(self._jitter(0.001, 0.002, 1)[0])
        xy = top[:2] + self._jitter(0.0015, 0.003, 2)
        side = np.array([xy[0] + hx + 0.05 + float(self._jitter(0.005, 0.01, 1)[0]), xy[1], z])
        grasp = np.array([xy[0], xy[1], z])
        lift = grasp + np.array([0.0, 0.0, 0.10])
        return [
            Phase("to_side", side, speed=0.30, grip=0.0, min_steps=4),
            Phase("slide_in", grasp, speed=0.15, grip=0.0, min_steps=4),
            Phase("close", None, speed=1.0, grip=1.0, min_steps=8),
            Phase("lift", lift, speed=0.20, grip=1.0, min_steps=5, extra_steps=10),
        ]


class PickPlaceExpert(ScriptedExpert):
    """Top-down pick: above the object, descend, close, lift, carry over the zone, lower, open, retreat."""

    SAFE_Z = 0.10

    def plan(self, state: dict[str, Any]) -> list[Phase]:
        obj = np.asarray(state["object_pos"], dtype=np.float64)
        tgt = np.asarray(state["target"], dtype=np.float64)
        half = float(state["object_half"])
        oxy = obj[:2] + self._jitter(0.0015, 0.003, 2)
        txy = tgt + self._jitter(0.006, 0.012, 2)
        zg = obj[2] + 0.002 + float(self._jitter(0.001, 0.002, 1)[0])
        zp = half + 0.004  # release with the block's bottom ~2 mm above the table
        return [
            Phase("above", np.array([*oxy, self.SAFE_Z]), speed=0.30, grip=0.0, min_steps=4),
            Phase("descend", np.array([*oxy, zg]), speed=0.20, grip=0.0, min_steps=3),
            Phase("close", None, speed=1.0, grip=1.0, min_steps=8),
            Phase("lift", np.array([*oxy, self.SAFE_Z]), speed=0.25, grip=1.0, min_steps=3),
            Phase("carry", np.array([*txy, self.SAFE_Z]), speed=0.30, grip=1.0, min_steps=4),
            Phase("lower", np.array([*txy, zp]), speed=0.20, grip=1.0, min_steps=3),
            Phase("release", None, speed=1.0, grip=0.0, min_steps=6),
            Phase("retreat", np.array([*txy, self.SAFE_Z + 0.03]), speed=0.30, grip=0.0, min_steps=3, extra_steps=10),
        ]


EXPERTS: dict[str, Callable[..., ScriptedExpert]] = {
    "stack_extract": StackExtractExpert,
    "pick_place": PickPlaceExpert,
}


def make_expert(env: TabletopEnv, seed: int | None = None, noise: float = 1.0, **kw: Any) -> ScriptedExpert:
    """The scripted expert of ``env``'s task. ``noise`` scales its waypoint/action noise (0 = none);
    ``kw`` goes to the expert class (e.g. ``grasp_dz`` for stack_extract)."""
    name = getattr(env, "task_name", "")
    if name not in EXPERTS:
        raise KeyError(f"no scripted expert for task {name!r}; known: {', '.join(sorted(EXPERTS))}")
    return EXPERTS[name](env, seed=seed, noise=noise, **kw)


def run_expert_episode(env: TabletopEnv, expert: ScriptedExpert, seed: int,
                       options: dict[str, Any] | None = None,
                       on_step: Callable[[Observation, np.ndarray, StepInfo], None] | None = None) -> StepInfo:
    """Roll one expert episode; ``on_step(obs_before, action, info_after)`` sees every step.
    Returns the final StepInfo."""
    obs = env.reset(seed, options=options)
    expert.reset(seed)
    info = env.info
    while not info.done:
        action = expert.act(obs, info)
        nxt, info = env.step(action)
        if on_step is not None:
            on_step(obs, action, info)
        obs = nxt
    return info
