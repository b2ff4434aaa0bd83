"""A robosuite task in a child process running ``.venv-robosuite``'s python (docs/simulator.md, "robosuite").

robosuite 1.5.2 needs MuJoCo 3.3 and cannot be imported next to the project's MuJoCo 4, so
``make_env("robosuite/TASK")`` in the project's environment returns a :class:`RobosuiteProcessEnv`:
the same Env protocol (plus ``task_state``, ``camera``, ``eef_pos``, ``object_pos`` for the scripted
experts and recorders) served by a child process that holds the real
:class:`~stereopatch.envs.robosuite_env.RobosuiteEnv`. The two talk over a private socket pair
(``multiprocessing.connection``: pickled calls and results between two copies of this project's own
code; nothing listens on a port). Collection, training and evaluation campaigns use it; the workbench
reaches a robosuite task either this way (``sim:robosuite/TASK``) or through ``workbench bridge``
started in ``.venv-robosuite``, as for a real robot.

The child exits when the socket closes (the parent closed the env or died). Its stderr (robosuite's
log lines) goes to a temporary file whose tail is quoted when the child fails.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

from stereopatch.core.types import CameraModel, Observation
from .base import EnvSpec, StepInfo

ROOT = Path(__file__).resolve().parents[2]
VENV_PY = ROOT / ".venv-robosuite" / "bin" / "python"
BUILD_HINT = "build it with `bash scripts/robosuite_env.sh`"
#: the calls a parent may make (anything else is refused by the child)
CALLS = ("reset", "step", "task_state", "camera", "eef_pos", "object_pos", "step_count")


def robosuite_python() -> Path:
    """``.venv-robosuite``'s python; a ValueError saying how to build it when it is missing."""
    py = Path(os.environ.get("STEREOPATCH_ROBOSUITE_PYTHON", VENV_PY))
    if not py.exists():
        raise ValueError(f"robosuite tasks run in .venv-robosuite ({py} is missing): {BUILD_HINT}")
    return py


class RobosuiteProcessEnv:
    """``RobosuiteEnv(task, **kw)`` in a child process (module docstring); the same methods."""

    def __init__(self, task: str = "Lift", **kw: Any) -> None:
        self._closed = True
        py = robosuite_python()
        parent, child = socket.socketpair()
        self._log = tempfile.TemporaryFile(prefix="robosuite-", suffix=".log")
        env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
        try:
            self._proc = subprocess.Popen([str(py), "-m", "stereopatch.envs.robosuite_proc", str(child.fileno())],
                                          pass_fds=(child.fileno(),), stdin=subprocess.DEVNULL,
                                          stdout=subprocess.DEVNULL, stderr=self._log, env=env, cwd=str(ROOT))
        finally:
            child.close()
        self._conn = Connection(parent.detach())
        self._closed = False
        self.task = str(task)
        try:
            self._spec = EnvSpec.from_dict(self._call("__init__", task, kw))
        except BaseException:
            self.close()
            raise
        self._info = StepInfo()
        self.table_z = float(self._spec.extras.get("table_z", 0.0))

    # ---------------------------------------------------------------------------- protocol
    @property
    def spec(self) -> EnvSpec:
        return self._spec

    @property
    def info(self) -> StepInfo:
        return self._info

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> Observation:
        obs, self._info = self._call("reset", seed, options)
        return obs

    def step(self, action: np.ndarray) -> tuple[Observation, StepInfo]:
        obs, self._info = self._call("step", np.asarray(action))
        return obs, self._info

    def task_state(self) -> dict[str, Any]:
        return self._call("task_state")

    def camera(self, name: str = "agentview") -> CameraModel:
        return self._call("camera", name)

    def eef_pos(self) -> np.ndarray:
        return self._call("eef_pos")

    def object_pos(self) -> np.ndarray:
        return self._call("object_pos")

    def step_count(self) -> int:
        return self._call("step_count")

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._conn.close()
        finally:
            try:
                self._proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
            self._log.close()

    def __enter__(self) -> "RobosuiteProcessEnv":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __del__(self) -> None:  # a forgotten env must not leave its child behind
        try:
            self.close()
        except Exception:  # interpreter exit: the socket or the child may already be gone, nothing to report to
            pass

    # ---------------------------------------------------------------------------- plumbing
    def _call(self, name: str, *args: Any) -> Any:
        if self._closed:
            raise RuntimeError(f"{type(self).__name__} is closed")
        try:
            self._conn.send((name, args))
            status, value = self._conn.recv()
        except (EOFError, OSError):
            raise RuntimeError(f"robosuite/{self.task}: the robosuite process exited "
                               f"(code {self._proc.poll()}):\n{self._log_tail()}") from None
        if status == "ok":
            return value
        kind, msg = value
        raise (ValueError if kind == "ValueError" else RuntimeError)(msg)

    def _log_tail(self, n: int = 3000) -> str:
        self._log.seek(0)
        return self._log.read().decode(errors="replace")[-n:]


def _serve(fd: int) -> None:
    """The child's loop: build the env on ``__init__``, then answer calls until the socket closes."""
    import logging

    logging.disable(logging.WARNING)  # robosuite's controller-config notes
    from .robosuite_env import RobosuiteEnv

    conn = Connection(fd)
    env = None
    try:
        while True:
            try:
                name, args = conn.recv()
            except EOFError:
                return
            try:
                if name == "__init__":
                    env = RobosuiteEnv(args[0], **args[1])
                    value: Any = env.spec.to_dict()
                elif env is None or name not in CALLS:
                    raise ValueError(f"robosuite process: unknown call {name!r}")
                elif name == "reset":
                    value = (env.reset(*args), env.info)
                else:
                    value = getattr(env, name)(*args)
                conn.send(("ok", value))
            except Exception as e:  # answered, not fatal: the parent raises it
                conn.send(("error", (type(e).__name__, f"{e}")))
    finally:
        if env is not None:
            env.close()
        conn.close()


if __name__ == "__main__":
    _serve(int(sys.argv[1]))
