"""Sharing the CPU between requests: a first-come-first-served compute lock and a bound on long jobs.

The viewer's render threads and the API's worker threads share one Session, and model evaluation is
serialised (one torch computation at a time keeps a small machine responsive). Two pieces make
that fair:

- :class:`FairLock`: the compute lock. Threads get it in the order they asked for it (a plain
  ``threading.Lock`` lets a thread that releases and re-acquires at once, as a profiling loop does,
  starve every waiter). Long computations take it once per *slice* (one timed call of a profile,
  one micro-batch of a swap pass, one frame of an export), so a request that arrives while a long
  one runs waits for at most the slice in progress plus one slice of each request queued before it.
- :class:`JobGate`: at most ``running`` long jobs (profiles, automatic swaps, recording exports) at
  once and ``waiting`` queued behind them; one more is refused at once (the Session raises its
  ``Busy`` error, HTTP 429) instead of occupying a worker thread.

No workbench imports: the Session builds these.
"""

from __future__ import annotations

import threading
from collections import deque
from contextlib import contextmanager
from typing import Callable, Iterator


class FairLock:
    """A non-re-entrant mutex handed to waiters in FIFO order (use as ``with lock:``)."""

    def __init__(self) -> None:
        self._mu = threading.Lock()
        self._held = False
        self._waiters: deque[threading.Event] = deque()

    def acquire(self) -> bool:
        with self._mu:
            if not self._held and not self._waiters:
                self._held = True
                return True
            ev = threading.Event()
            self._waiters.append(ev)
        ev.wait()  # release() hands the lock over directly: it stays held
        return True

    def release(self) -> None:
        with self._mu:
            if not self._held:
                raise RuntimeError("release of an unlocked FairLock")
            if self._waiters:
                self._waiters.popleft().set()
            else:
                self._held = False

    def locked(self) -> bool:
        with self._mu:
            return self._held

    @property
    def waiting(self) -> int:
        """Threads queued for the lock."""
        with self._mu:
            return len(self._waiters)

    def __enter__(self) -> "FairLock":
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


class JobGate:
    """At most ``running`` long jobs at a time and ``waiting`` queued; one more raises ``error(message)``."""

    def __init__(self, running: int = 1, waiting: int = 1, error: Callable[[str], Exception] = RuntimeError):
        if running < 1 or waiting < 0:
            raise ValueError(f"need running >= 1 and waiting >= 0, got {running}, {waiting}")
        self.limit, self.queue, self.error = running, waiting, error
        self._cond = threading.Condition()
        self._running: list[str] = []
        self._queued = 0

    @contextmanager
    def job(self, what: str) -> Iterator[None]:
        with self._cond:
            if len(self._running) >= self.limit and self._queued >= self.queue:
                raise self.error(f"the server is busy with {', '.join(self._running)}; {what} was not started: "
                           "try again when it is done")
            self._queued += 1
            try:
                while len(self._running) >= self.limit:
                    self._cond.wait()
            finally:
                self._queued -= 1
            self._running.append(what)
        try:
            yield
        finally:
            with self._cond:
                self._running.remove(what)
                self._cond.notify()

    def busy(self) -> list[str]:
        """What runs now."""
        with self._cond:
            return list(self._running)
