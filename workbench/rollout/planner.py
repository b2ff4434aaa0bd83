"""The runner's inference thread: ``controller.act`` off the control thread, one job at a time,
the newest job wins; the control thread waits for the result of *its* observation with a deadline
(and is woken by e-stop / pause / stop)."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from stereopatch.core.types import Observation

from .controllers import Decision


class Planner:
    """Runs ``controller.act`` on its own thread: one job at a time, the newest job wins."""

    def __init__(self, controller: Any):
        self.controller = controller
        self._cv = threading.Condition()
        self._job: tuple[Observation, int] | None = None
        self._reset: tuple[int | None] | None = None
        self._result: tuple[int, Decision | None, BaseException | None] | None = None
        self._busy = False
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="rollout-inference", daemon=True)
        self._thread.start()

    def reset(self, seed: int | None) -> None:
        with self._cv:
            self._reset = (seed,)
            self._job, self._result = None, None
            self._cv.notify_all()

    def replan(self) -> None:
        """Forget the plan (chunk queue / ensemble) before the next job, keeping the seed."""
        with self._cv:
            if self._reset is None:
                self._reset = (getattr(getattr(self.controller, "executor", None), "seed", None),)
            self._cv.notify_all()

    def submit(self, obs: Observation, key: int) -> None:
        with self._cv:
            self._job = (obs, key)
            self._cv.notify_all()

    def poke(self) -> None:
        with self._cv:
            self._cv.notify_all()

    def wait(self, key: int, until: float, interrupted: Any) -> tuple[str, Decision | None]:
        """(``ok``, decision) | (``late``, None) at ``until`` | (``interrupted``, None)."""
        with self._cv:
            while True:
                r = self._result
                if r is not None and r[0] == key:
                    if r[2] is not None:
                        raise RuntimeError(f"controller failed: {type(r[2]).__name__}: {r[2]}") from r[2]
                    return "ok", r[1]
                if interrupted():
                    return "interrupted", None
                left = until - time.perf_counter()
                if left <= 0:
                    return "late", None
                self._cv.wait(left)

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._closed and self._job is None and self._reset is None:
                    self._cv.wait()
                if self._closed:
                    return
                reset, self._reset = self._reset, None
                job, self._job = self._job, None
                self._busy = True
            err: BaseException | None = None
            dec: Decision | None = None
            try:
                if reset is not None:
                    self.controller.reset(reset[0])
                if job is not None:
                    action = self.controller.act(job[0])
                    dec = self.controller.last or Decision(action=np.asarray(action, np.float32))
            except BaseException as e:  # reported to the control thread, which stops safely
                err = e
            with self._cv:
                self._busy = False
                if job is not None:
                    self._result = (job[1], dec, err)
                elif err is not None:
                    self._result = (-1, None, err)
                self._cv.notify_all()
