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

from typing import Any, Callable

import numpy as np

from stereopatch.core.types import Observation
from .base import StepInfo
from .phases import Phase, ScriptedExpert
from .tabletop import TabletopEnv

__all__ = ["EXPERTS", "Phase", "ScriptedExpert", "make_expert", "run_expert_episode"]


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


def _register_robosuite_experts() -> None:
    from .robosuite_experts import EXPERTS as RS_EXPERTS

    EXPERTS.update({f"robosuite/{k}": v for k, v in RS_EXPERTS.items()})


_register_robosuite_experts()


def make_expert(env: TabletopEnv, seed: int | None = None, noise: float = 1.0, **kw: Any) -> ScriptedExpert:
    """The scripted expert of ``env``'s task. ``noise`` scales its waypoint/action noise (0 = none);
    ``kw`` goes to the expert class (e.g. ``grasp_dz`` for stack_extract)."""
    name = getattr(env, "task_name", "") or getattr(getattr(env, "spec", None), "task", "")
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
