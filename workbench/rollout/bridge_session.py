"""The bridge server's per-connection state: a session (role, liveness, send lock) and its
mailbox (the requests waiting for the session's worker, and frames other threads leave for it;
the request the worker is serving, ``current``). ``bridge.py`` runs them; a stop empties the
controller's mailbox at once (``drain``) and waits for ``current`` to be answered (``wait_done``)."""

from __future__ import annotations

import hmac
import itertools
import threading
import time
from collections import deque
from typing import Any

from .codec import pack
from .protocol import MAX_IN_FLIGHT


def token_ok(expected: str | None, given: Any) -> bool:
    """Constant-time token check; no token configured accepts every client."""
    if not expected:
        return True
    if not isinstance(given, str):
        return False
    return hmac.compare_digest(expected.encode("utf-8"), given.encode("utf-8"))


class Mailbox:
    """A session's pending work: requests (at most ``max_requests``) and frames to send (events,
    cancellations), in order. ``drain`` takes every request out at once (what a stop does);
    ``current`` is the request the worker took last, until it calls ``done`` (its reply is sent)."""

    def __init__(self, max_requests: int = MAX_IN_FLIGHT):
        self._cv = threading.Condition()
        self._q: deque[Any] = deque()
        self._requests = 0
        self.max_requests = max_requests
        self.current: tuple[str, dict[str, Any], int] | None = None

    def put_request(self, kind: str, msg: dict[str, Any], epoch: int) -> bool:
        with self._cv:
            if self._requests >= self.max_requests:
                return False
            self._requests += 1
            self._q.append(("request", kind, msg, epoch))
            self._cv.notify_all()  # notify_all: stops may wait on this condition too (wait_done)
            return True

    def put_frame(self, msg: dict[str, Any]) -> None:
        with self._cv:
            self._q.append(("frame", msg))
            self._cv.notify_all()  # notify_all: stops may wait on this condition too (wait_done)

    def close(self) -> None:
        with self._cv:
            self._q.append(None)
            self._cv.notify_all()  # notify_all: stops may wait on this condition too (wait_done)

    def get(self) -> Any:
        with self._cv:
            while not self._q:
                self._cv.wait()
            job = self._q.popleft()
            if job is not None and job[0] == "request":
                self._requests -= 1
                self.current = job[1:]
            return job

    def done(self) -> None:
        """The worker has answered ``current``."""
        with self._cv:
            self.current = None
            self._cv.notify_all()

    def wait_done(self, job: Any, timeout: float) -> bool:
        """Wait until request ``job`` (a ``current`` seen earlier) has been answered; False when
        ``timeout`` seconds passed first."""
        with self._cv:
            return self._cv.wait_for(lambda: self.current is not job, timeout)

    def drain(self) -> tuple[list[tuple[str, dict[str, Any], int]], tuple[str, dict[str, Any], int] | None]:
        """Remove every queued request: ((kind, msg, epoch) of each, oldest first; the request the
        worker is serving or None), both seen at the same instant."""
        with self._cv:
            out = [j[1:] for j in self._q if j is not None and j[0] == "request"]
            self._q = deque(j for j in self._q if j is None or j[0] != "request")
            self._requests = 0
            return out, self.current


class ClientSession:
    _ids = itertools.count(1)

    def __init__(self, ws: Any, role: str, name: str):
        self.id = next(self._ids)
        self.ws, self.role, self.name = ws, role, name
        self.last_seen = time.monotonic()
        self.busy = False  # a request of this client is being served: its silence is not its fault
        self.send_lock = threading.Lock()
        self.mailbox = Mailbox()
        self.worker: threading.Thread | None = None

    def send(self, msg: dict[str, Any]) -> None:
        data = pack(msg)
        with self.send_lock:
            self.ws.send(data)


def held_message(latch: str) -> str:
    if latch == "estop":
        return "the e-stop is latched: only release with estop: true (from the control client) clears it"
    if latch == "deadman":
        return "the dead-man timer stopped the robot; send release (or reset) first"
    return f"the robot was stopped ({latch}) and is held; send release (or reset) first"
