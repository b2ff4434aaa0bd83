"""``sim:robosuite/TASK``: a robosuite task as a robot driver (docs/simulator.md, "robosuite").

Served by ``workbench bridge --driver sim:robosuite/Lift`` run with ``.venv-robosuite/bin/python``
(``scripts/robosuite_env.sh``); the runner, safety filter, recorder and viewer stay in the
project's own environment and reach it through the bridge, as they reach a real robot.
"""

from __future__ import annotations

import threading
from typing import Any

from .drivers import SimDriver, ThreadBoundEnv

PREFIX = "sim:robosuite/"


class RobosuiteDriver(SimDriver):
    """:class:`SimDriver` over :class:`stereopatch.envs.robosuite_env.RobosuiteEnv` (on its own thread:
    robosuite's offscreen renderer holds a GL context of the thread that made it)."""

    def __init__(self, task: str, **env_kw: Any) -> None:
        from stereopatch.envs.robosuite_env import RobosuiteEnv

        self.task = task
        self.name = f"{PREFIX}{task}"
        self.env = ThreadBoundEnv(RobosuiteEnv, task, **env_kw)
        self._obs = None
        self._obs_t = 0.0
        self._lock = threading.Lock()
        self.held = False
        self.stops = 0
        self.last_stop_t = None
