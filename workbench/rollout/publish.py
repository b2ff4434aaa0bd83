"""Latest-wins publishing from the control loop to viewers (docs/architecture.md, concurrency).

``Broadcast.publish(item)`` costs the control loop one short lock per subscriber and never
waits: each :class:`Subscription` holds only the newest item, so a slow viewer simply sees fewer
frames (``dropped`` counts them) and never slows control or the other viewers.
"""

from __future__ import annotations

import threading
from typing import Any


class Subscription:
    """A one-slot, latest-wins mailbox. ``get(timeout)`` returns the newest item (or None)."""

    def __init__(self, owner: "Broadcast | None" = None):
        self._cv = threading.Condition()
        self._item: Any = None
        self._has = False
        self._closed = False
        self._owner = owner
        self.received = 0
        self.dropped = 0

    def put(self, item: Any) -> None:
        with self._cv:
            if self._has:
                self.dropped += 1
            self._item, self._has = item, True
            self._cv.notify()

    def get(self, timeout: float | None = None) -> Any:
        with self._cv:
            if not self._has and not self._closed:
                self._cv.wait(timeout)
            if not self._has:
                return None
            item, self._item, self._has = self._item, None, False
            self.received += 1
            return item

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        if self._owner is not None:
            self._owner.unsubscribe(self)

    @property
    def closed(self) -> bool:
        return self._closed


class Broadcast:
    """Fan-out of the newest item to any number of subscriptions."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subs: list[Subscription] = []
        self.published = 0

    def subscribe(self) -> Subscription:
        s = Subscription(self)
        with self._lock:
            self._subs.append(s)
        return s

    def unsubscribe(self, s: Subscription) -> None:
        with self._lock:
            if s in self._subs:
                self._subs.remove(s)

    def publish(self, item: Any) -> None:
        with self._lock:
            subs = list(self._subs)
        for s in subs:
            s.put(item)
        self.published += 1

    def close(self) -> None:
        with self._lock:
            subs, self._subs = list(self._subs), []
        for s in subs:
            s._owner = None
            s.close()
