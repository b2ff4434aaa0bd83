"""The model run of a frame change, started before the panels draw.

A frame change needs the primary policy's forward (``Session.prediction``) for the panels that show
the analysis (the chunk, the attention), while the pictures, the point cloud and the camera need
only the frame's observation. :class:`ModelAhead` runs the forward on a thread of its own as soon as
the observation is read, so the panels that do not read the analysis draw meanwhile (torch runs its
one intra-op thread; the drawing is numpy, image encoding and viser messages). What the panels show
is the same :meth:`Session.prediction` as before: only when it is computed changes.

One request at a time: a new frame's request cancels a queued one that has not started (a running
forward finishes; its result is cached like any other).
"""

from __future__ import annotations

from concurrent.futures import CancelledError, Future, ThreadPoolExecutor
from typing import Any


class ModelAhead:
    """``start(policy, episode, frame)`` runs ``session.prediction`` on the model thread;
    ``result(...)`` returns it (computing it here when it was not started or was cancelled)."""

    def __init__(self, session: Any, name: str = "viewer-model"):
        self.session = session
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix=name)
        self._key: tuple[str, str, int] | None = None
        self._fut: Future | None = None

    def start(self, policy: str, episode: str, frame: int) -> None:
        key = (policy, episode, int(frame))
        if key == self._key and self._fut is not None:
            return
        if self._fut is not None:
            self._fut.cancel()  # queued and superseded: never runs
        self._key, self._fut = key, self._pool.submit(self.session.prediction, *key)

    def result(self, policy: str, episode: str, frame: int) -> Any:
        """The frame's prediction: the started run's (its errors re-raised here), else computed now."""
        key = (policy, episode, int(frame))
        fut = self._fut if key == self._key else None
        if fut is not None:
            self._key = self._fut = None  # read once: a later call reads the Session's cache
            try:
                return fut.result()
            except CancelledError:
                pass
        return self.session.prediction(*key)

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
