"""The phase-sequence machinery of the scripted experts (``experts`` for the tabletop tasks,
``robosuite_experts`` for robosuite's): a plan of phases from privileged state, replayed with
fixed durations and small noise (see ``experts``' module docstring)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from stereopatch.core.types import Observation
from .base import StepInfo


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

    def __init__(self, env: Any, seed: int | None = None, noise: float = 1.0) -> None:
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
