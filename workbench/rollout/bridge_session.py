"""The bridge server's per-connection state: a session (role, liveness, send lock) and its
mailbox (the requests waiting for the session's worker, and frames other threads leave for it).
``bridge.py`` runs them; a stop empties the controller's mailbox at once (``drain``)."""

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
    cancellations), in order. ``drain`` takes every request out at once (what a stop does)."""

    def __init__(self, max_requests: int = MAX_IN_FLIGHT):
        self._cv = threading.Condition()
        self._q: deque[Any] = deque()
        self._requests = 0
        self.max_requests = max_requests

    def put_request(self, kind: str, msg: dict[str, Any], epoch: int) -> bool:
        with self._cv:
            if self._requests >= self.max_requests:
                return False
            self._requests += 1
            self._q.append(("request", kind, msg, epoch))
            self._cv.notify()
            return True

    def put_frame(self, msg: dict[str, Any]) -> None:
        with self._cv:
            self._q.append(("frame", msg))
            self._cv.notify()

    def close(self) -> None:
        with self._cv:
            self._q.append(None)
            self._cv.notify()

    def get(self) -> Any:
        with self._cv:
            while not self._q:
                self._cv.wait()
            job = self._q.popleft()
            if job is not None and job[0] == "request":
                self._requests -= 1
            return job

    def drain(self) -> list[tuple[str, dict[str, Any], int]]:
        """Remove every queued request; (kind, msg, epoch) of each, oldest first."""
        with self._cv:
            out = [j[1:] for j in self._q if j is not None and j[0] == "request"]
            self._q = deque(j for j in self._q if j is None or j[0] != "request")
            self._requests = 0
            return out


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
