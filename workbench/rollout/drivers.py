"""Robot drivers: what the bridge server drives (docs/rollout.md, "Writing a driver").

A real robot, or a foreign simulator running in its own Python environment (robosuite 1.5.2 needs
mujoco 3.3, not this process's MuJoCo 4: ``sim:robosuite/TASK``, robosuite_driver.py), plugs into the bridge as a class
that implements :class:`RobotDriver`; the built-in simulator's :class:`SimDriver` is the reference
implementation. ``workbench bridge --driver module.path:Factory`` serves any such class.

Threading contract (the bridge server relies on it):

- ``reset``, ``send_action`` and ``get_observation`` are called from one thread at a time (the
  server serialises them under a lock);
- ``stop`` may be called from any thread at any moment, including while ``send_action`` runs,
  must return quickly (milliseconds) and must leave the robot still: zero velocity / hold the
  current position, gripper as it is. It is called by the dead-man timer, by a stop or e-stop,
  when the controlling client disconnects, when the server shuts down, and once more right after
  a command that was running when a stop arrived. It must be idempotent;
- ``send_action`` only receives finite float32 ``(A,)`` actions inside ``spec.action_low/high``
  (the server refuses the rest, ``limits.py``), and none after a stop until the client releases
  the latch or resets. A ``send_action`` that is running when ``stop`` comes should return soon
  (abort the motion): the server answers the client's ``stop`` with ``stopped`` only once it has
  returned (at most ``settle_timeout_s``, then an ``unsettled`` error);
- an optional ``check_reset_options(options) -> options`` is called before ``reset``; a
  ValueError/TypeError it raises is answered ``bad_request`` with its message, nothing moves.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from typing import Any, Protocol, runtime_checkable

import numpy as np

from stereopatch.envs.base import EnvSpec, StepInfo
from stereopatch.core.types import CameraModel, Observation


@runtime_checkable
class RobotDriver(Protocol):
    """A robot (or simulator) behind the bridge.

    spec              EnvSpec: action bounds/names (robot units), state names, control rate,
                      cameras and image sizes, workspace box, step limit
    cameras()         name -> CameraModel (K, T_world_from_cam) of every camera, the reference first
    reset(seed, options) -> (Observation, StepInfo): start an episode (e.g. move home); may take
                      seconds. ``StepInfo.step == 0``.
    send_action(action (A,) float32) -> StepInfo | None: command the robot for one control period.
                      A simulator advances one control step; a real robot may return at once
                      (the runner paces the loop at ``spec.control_hz``). None: no task verdict
                      (the server counts steps and ends the episode at ``spec.max_steps``).
    get_observation() -> Observation: the newest observation. ``extras["age_s"]`` may say how old
                      it already is (seconds since capture); the server adds its own delay.
    stop()            hold the robot still now (see the module docstring's threading contract)
    close()           release hardware / renderers
    """

    @property
    def spec(self) -> EnvSpec: ...

    def cameras(self) -> dict[str, CameraModel]: ...

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Observation, StepInfo]: ...

    def send_action(self, action: np.ndarray) -> StepInfo | None: ...

    def get_observation(self) -> Observation: ...

    def stop(self) -> None: ...

    def close(self) -> None: ...


class ThreadBoundEnv:
    """Run every call of an environment on one dedicated thread.

    The simulator's renderers hold EGL/OSMesa contexts that belong to the thread that created
    them: a render (or ``close``) from another thread fails with EGL_BAD_ACCESS. The runner's
    control thread, the bridge's per-client workers and the viewer's threads all differ, so the
    embedded simulator and the sim driver go through this wrapper. Attributes and methods are
    forwarded (methods run on the env's thread and block the caller until done).
    """

    def __init__(self, factory: Any, *args: Any, **kw: Any) -> None:
        from concurrent.futures import ThreadPoolExecutor

        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sim-env")
        self._env = self._pool.submit(factory, *args, **kw).result()
        self._closed = False

    def _run(self, fn: Any, *args: Any, **kw: Any) -> Any:
        if threading.current_thread().name.startswith("sim-env"):
            return fn(*args, **kw)  # already on the env's thread (nested call)
        return self._pool.submit(fn, *args, **kw).result()

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        attr = self._run(getattr, self._env, name)
        if callable(attr):
            def call(*args: Any, **kw: Any) -> Any:
                return self._run(attr, *args, **kw)
            call.__name__ = name
            return call
        return attr

    @property
    def spec(self) -> EnvSpec:
        return self._env.spec  # immutable after construction

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> Observation:
        return self._run(self._env.reset, seed, options=options)

    def step(self, action: np.ndarray) -> tuple[Observation, StepInfo]:
        return self._run(self._env.step, action)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._run(self._env.close)
        finally:
            self._pool.shutdown(wait=True)

    def __enter__(self) -> "ThreadBoundEnv":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def make_sim_env(task: str, **kw: Any) -> ThreadBoundEnv:
    """The built-in simulator for ``task`` (``stereopatch.envs.make_env``) on its own thread."""
    from stereopatch.envs import make_env

    return ThreadBoundEnv(make_env, task, **kw)


class SimDriver:
    """The built-in MuJoCo simulator as a robot driver (the reference implementation).

    ``send_action`` advances the simulation one control step and renders; ``get_observation``
    returns that render. The simulated world does not move between control steps, so ``stop``
    only has to make sure no further motion is commanded: it sets ``held``, counts the stop and
    returns at once; the next ``send_action`` (a deliberate new command) clears it.

    ``reset`` adds the simulator's privileged state (``env.task_state()``) to the reset StepInfo's
    ``extras["task_state"]``: it lets the scripted experts run through the bridge (tests compare
    embedded and bridged rollouts with them). A real robot has no such thing.
    """

    def __init__(self, task: str, **env_kw: Any) -> None:
        self.task = task
        self.name = f"sim:{task}"
        self.env = make_sim_env(task, **env_kw)
        self._obs: Observation | None = None
        self._obs_t = 0.0
        self._lock = threading.Lock()
        self.held = False
        self.stops = 0
        self.last_stop_t: float | None = None

    @property
    def spec(self) -> EnvSpec:
        return self.env.spec

    def cameras(self) -> dict[str, CameraModel]:
        return {n: self.env.camera(n) for n in self.env.spec.camera_names}

    def check_reset_options(self, options: dict[str, Any]) -> dict[str, Any]:
        """The task's own check of reset options (pick_place: ``position``, ``anchor``, ``split``);
        the bridge calls it before ``reset`` and answers ``bad_request`` with its message."""
        check = getattr(self.env, "check_options", None)
        if check is not None:
            check(options)  # raises ValueError naming the problem
        return options

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Observation, StepInfo]:
        with self._lock:
            obs = self.env.reset(seed, options=options)
            base = self.env.info
            info = dataclasses.replace(base, extras={**base.extras, "task_state": self.env.task_state()})
            self._obs, self._obs_t = obs, time.monotonic()
            self.held = False
            return obs, info

    def send_action(self, action: np.ndarray) -> StepInfo:
        with self._lock:
            self.held = False
            obs, info = self.env.step(action)
            self._obs, self._obs_t = obs, time.monotonic()
            return info

    def get_observation(self) -> Observation:
        if self._obs is None:
            raise RuntimeError("SimDriver: no observation before the first reset")
        return self._obs

    def stop(self) -> None:
        # lock-free on purpose (see the threading contract): the world is frozen between steps
        self.held = True
        self.stops += 1
        self.last_stop_t = time.monotonic()

    def close(self) -> None:
        self.env.close()
