"""Scripted experts for the robosuite tasks, from privileged state (docs/simulator.md, "robosuite").

The same phase-sequence machinery as the built-in tasks' experts (``phases.ScriptedExpert``: each
phase moves the target linearly to a goal over a duration fixed when it starts, with small noise on
waypoints and actions). Every expert grasps top-down with the Panda's default downward orientation
(the action is target xyz + gripper; OSC holds the orientation):

- ``Lift``: above the cube, descend to its centre, close, lift 15 cm (success: 4 cm above the table).
- ``Stack``: pick cubeA as for Lift, carry it over cubeB, lower it until its bottom is just above
  cubeB's top, open, retreat.
- ``PickPlaceCan``: pick the can from its bin, carry it over its target quadrant of the other bin,
  lower, open, retreat (robosuite counts the can only once the gripper has left it).
- ``NutAssemblySquare`` has no expert: fitting the nut over its peg needs the handle turned to the
  nut's yaw, and these actions do not rotate the gripper; it is not used in a study.

``expert_success(task, seeds)`` rolls episodes without rendering and returns the success rate; the
rates measured here are in docs/simulator.md.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from .phases import Phase, ScriptedExpert

SAFE_DZ = 0.10  # carry height above the object's start / the target (m)


class _RobosuiteExpert(ScriptedExpert):
    def _pick(self, state: dict[str, Any]) -> tuple[list[Phase], np.ndarray]:
        obj = np.asarray(state["object"], dtype=np.float64)
        oxy = obj[:2] + self._jitter(0.001, 0.002, 2)
        zg = obj[2] - 0.005 + float(self._jitter(0.001, 0.002, 1)[0])
        above = np.array([*oxy, obj[2] + SAFE_DZ])
        return [
            Phase("above", above, speed=0.30, grip=0.0, min_steps=6, extra_steps=4),
            Phase("descend", np.array([*oxy, zg]), speed=0.15, grip=0.0, min_steps=4, extra_steps=4),
            Phase("close", None, speed=1.0, grip=1.0, min_steps=10),
        ], above


class LiftExpert(_RobosuiteExpert):
    def plan(self, state: dict[str, Any]) -> list[Phase]:
        phases, above = self._pick(state)
        lift = above + np.array([0.0, 0.0, 0.05])
        return phases + [Phase("lift", lift, speed=0.15, grip=1.0, min_steps=6, extra_steps=20)]


class StackExpert(_RobosuiteExpert):
    def plan(self, state: dict[str, Any]) -> list[Phase]:
        phases, above = self._pick(state)
        tgt = np.asarray(state["target"], dtype=np.float64)
        half = float(state["object_half"])
        txy = tgt[:2] + self._jitter(0.001, 0.002, 2)
        carry_z = max(above[2], tgt[2] + half + SAFE_DZ)
        place_z = tgt[2] + half + 0.008
        return phases + [
            Phase("lift", np.array([*above[:2], carry_z]), speed=0.15, grip=1.0, min_steps=6),
            Phase("carry", np.array([*txy, carry_z]), speed=0.20, grip=1.0, min_steps=6, extra_steps=6),
            Phase("lower", np.array([*txy, place_z]), speed=0.10, grip=1.0, min_steps=4, extra_steps=6),
            Phase("release", None, speed=1.0, grip=0.0, min_steps=8),
            Phase("retreat", np.array([*txy, carry_z]), speed=0.20, grip=0.0, min_steps=4, extra_steps=10),
        ]


class PickPlaceCanExpert(_RobosuiteExpert):
    def plan(self, state: dict[str, Any]) -> list[Phase]:
        phases, above = self._pick(state)
        tgt = np.asarray(state["target"], dtype=np.float64)
        half = float(state["object_half"])
        txy = tgt[:2] + self._jitter(0.003, 0.006, 2)
        carry_z = max(above[2] + 0.05, tgt[2] + 2 * half + SAFE_DZ)
        place_z = tgt[2] + half + 0.03
        return phases + [
            Phase("lift", np.array([*above[:2], carry_z]), speed=0.15, grip=1.0, min_steps=6),
            Phase("carry", np.array([*txy, carry_z]), speed=0.25, grip=1.0, min_steps=6, extra_steps=6),
            Phase("lower", np.array([*txy, place_z]), speed=0.15, grip=1.0, min_steps=4, extra_steps=4),
            Phase("release", None, speed=1.0, grip=0.0, min_steps=8),
            Phase("retreat", np.array([*txy, carry_z]), speed=0.25, grip=0.0, min_steps=4, extra_steps=10),
        ]


EXPERTS: dict[str, Callable[..., ScriptedExpert]] = {
    "Lift": LiftExpert,
    "Stack": StackExpert,
    "PickPlaceCan": PickPlaceCanExpert,
}


def make_robosuite_expert(env: Any, seed: int | None = None, noise: float = 1.0) -> ScriptedExpert:
    """The scripted expert of a :class:`~stereopatch.envs.robosuite_env.RobosuiteEnv`'s task."""
    task = getattr(env, "task", "")
    if task not in EXPERTS:
        raise KeyError(f"no scripted expert for robosuite/{task}; known: "
                       + ", ".join(f"robosuite/{t}" for t in sorted(EXPERTS))
                       + " (NutAssemblySquare needs a gripper rotation these actions do not have)")
    return EXPERTS[task](env, seed=seed, noise=noise)


def expert_success(task: str, seeds: list[int], *, noise: float = 1.0, max_steps: int = 300,
                   progress: Callable[[int, bool], None] | None = None) -> dict[str, Any]:
    """Roll the expert on each reset seed without rendering; ``{"task", "successes", "episodes",
    "rate", "failed_seeds", "steps_mean"}``. Runs in ``.venv-robosuite``."""
    from .robosuite_env import RobosuiteEnv

    env = RobosuiteEnv(task, render=False, max_steps=max_steps)
    try:
        expert = make_robosuite_expert(env, noise=noise)
        ok, failed, steps = 0, [], []
        for s in seeds:
            env.reset(seed=s)
            expert.reset(seed=s)
            info = env.info
            while not info.done:
                _, info = env.step(expert.act(None, info))
            ok += bool(info.success)
            steps.append(info.step)
            if not info.success:
                failed.append(int(s))
            if progress is not None:
                progress(int(s), bool(info.success))
        n = len(seeds)
        return {"task": f"robosuite/{task}", "successes": ok, "episodes": n, "rate": ok / n if n else 0.0,
                "failed_seeds": failed, "steps_mean": float(np.mean(steps)) if steps else 0.0}
    finally:
        env.close()
