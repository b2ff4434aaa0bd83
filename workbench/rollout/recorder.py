"""Recording live rollouts into the native episode store while they run (docs/data.md, docs/rollout.md).

:class:`RolloutRecorder` owns one :class:`~stereopatch.data.store.EpisodeWriter` at a time on its
own thread, so compression and fsync never stall the control loop. The runner hands it frames,
events and the outcome through a bounded queue (when the queue is full the runner waits: a
recording is never silently thinned). With a small ``flush_every`` the episode is readable while
it runs (``open_episode(path).refresh()`` follows it), and a killed process leaves every frame up
to the last flush.

Frame keys written by the runner (one frame per executed control step ``t``)::

    rgb, rgb_right, depth, wrist, state   the observation the action was computed from
    action             (A,)  executed action (after the safety filter)
    policy_action      (A,)  what the controller asked for (before the safety filter)
    predicted_actions  (H_chunk, A)  the newest predicted chunk (policies only)
    replanned          ()    bool: a new chunk was predicted at this step
    intervened         ()    bool: the safety filter changed the action
    timestamp          ()    observation time (s, the environment's clock)
    t_wall             ()    seconds since the episode started (monotonic clock)
    infer_ms, env_ms, cycle_ms, obs_age_ms  ()  timings of this step

Events (``events.jsonl``): ``safety`` (rules and actions before/after), ``watchdog`` (stale
observation / missed deadline, robot held), ``estop`` / ``estop_clear``, ``control`` (pause,
resume, stop), ``env_error`` (e.g. the bridge went away), ``deadman`` (reported by the bridge).
"""

from __future__ import annotations

import os
import queue
import threading
import time
from pathlib import Path
from typing import Any, Mapping

from stereopatch.data.store import EpisodeMeta, EpisodeWriter


class RolloutRecorder:
    """Record rollouts under ``root`` (one episode folder each) on a background thread.

    Args:
        root: folder the episodes go to (created).
        flush_every: frames become durable (and visible to readers) at most this many frames late.
        max_delay_s: ... or at most this many seconds late.
        fsync: fsync chunks, manifest and events (keep on for real robots).
        queue_size: frames/events waiting for the writer before the runner has to wait.
    """

    def __init__(self, root: str | os.PathLike, *, flush_every: int = 5, max_delay_s: float = 0.5,
                 fsync: bool = True, queue_size: int = 256):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.flush_every, self.max_delay_s, self.fsync = int(flush_every), float(max_delay_s), bool(fsync)
        self._q: queue.Queue = queue.Queue(maxsize=int(queue_size))
        self._writer: EpisodeWriter | None = None
        self.path: Path | None = None
        self.paths: list[Path] = []
        self.error: str | None = None
        self.frames = 0
        self.events = 0
        self.wait_s = 0.0  # time the runner spent waiting on a full queue
        self.write_ms: list[float] = []
        self._thread = threading.Thread(target=self._run, name="rollout-recorder", daemon=True)
        self._thread.start()

    # -- producer side (the runner's control thread) ------------------------------------------------
    def _put(self, item: tuple) -> None:
        try:
            self._q.put_nowait(item)
        except queue.Full:
            t = time.perf_counter()
            self._q.put(item)
            self.wait_s += time.perf_counter() - t

    def unique_path(self, name: str) -> Path:
        p = self.root / name
        k = 2
        while p.exists() or p in self.paths:
            p = self.root / f"{name}-{k}"
            k += 1
        return p

    def begin(self, name: str, meta: EpisodeMeta) -> Path:
        """Start a new episode folder ``root/name`` (``name-2``, ... when taken); returns its path."""
        path = self.unique_path(name)
        self.paths.append(path)
        self.path = path
        self._put(("begin", path, meta))
        return path

    def frame(self, frame: Mapping[str, Any]) -> None:
        self._put(("frame", frame))

    def event(self, step: int, kind: str, data: Mapping[str, Any] | None = None) -> None:
        self._put(("event", int(step), str(kind), dict(data or {})))

    def _final(self, name: str | None) -> Path | None:
        """The folder the open episode moves to once closed (``name``, made unique), or None."""
        if name is None or self.path is None:
            return None
        old = self.path
        new = self.unique_path(name) if self.root / name != old else old
        if new != old:
            self.paths[self.paths.index(old)] = new
            self.path = new
        return new

    def end(self, outcome: Mapping[str, Any], name: str | None = None) -> Path | None:
        """Close the episode with its outcome (marked complete); with ``name`` its folder is renamed
        to ``root/name`` (made unique) once written. Returns the episode's final folder."""
        self._put(("end", dict(outcome), self._final(name)))
        return self.path

    def abort(self, reason: str, outcome: Mapping[str, Any] | None = None, name: str | None = None) -> Path | None:
        """Flush what was recorded and leave the episode marked incomplete (``interrupted`` =
        ``reason``); ``outcome`` (what was known) goes to an ``outcome`` event; ``name`` as in :meth:`end`."""
        self._put(("abort", str(reason), dict(outcome or {}), self._final(name)))
        return self.path

    def drain(self, timeout: float | None = None) -> bool:
        """Wait until everything queued so far is written; False on timeout."""
        done = threading.Event()
        self._put(("sync", done))
        return done.wait(timeout)

    def close(self, timeout: float = 30.0) -> None:
        """Write everything queued, abort an episode left open, stop the thread."""
        if self._thread.is_alive():
            self._put(("quit",))
            self._thread.join(timeout)

    # -- writer thread ----------------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            item = self._q.get()
            kind = item[0]
            try:
                if kind == "quit":
                    self._finish_open("recorder closed")
                    return
                if kind == "sync":
                    item[1].set()
                    continue
                self._handle(item)
            except Exception as e:  # keep the thread alive; the runner reports the error
                self.error = self.error or f"{type(e).__name__}: {e}"

    def _finish_open(self, reason: str) -> None:
        if self._writer is not None:
            w, self._writer = self._writer, None
            w.abort(reason)

    def _handle(self, item: tuple) -> None:
        kind = item[0]
        if kind == "begin":
            self._finish_open("a new episode began")
            _, path, meta = item
            self._writer = EpisodeWriter(path, meta, flush_every=self.flush_every, max_delay_s=self.max_delay_s,
                                         fsync=self.fsync)
            return
        w = self._writer
        if w is None:
            return  # nothing open (the begin failed; the error is already kept)
        if kind == "frame":
            t = time.perf_counter()
            w.append(item[1])
            self.write_ms.append((time.perf_counter() - t) * 1e3)
            self.frames += 1
        elif kind == "event":
            w.event(item[1], item[2], item[3])
            self.events += 1
        elif kind == "end":
            self._writer = None
            w.close(item[1])
            self._rename(w, item[2])
        elif kind == "abort":
            self._writer = None
            try:
                if item[2]:  # the manifest keeps no outcome for an interrupted episode: log it
                    w.event(len(w), "outcome", item[2])
            finally:
                w.abort(item[1])
                self._rename(w, item[3])

    def _rename(self, w: EpisodeWriter, new: Path | None) -> None:
        """Move a closed episode folder to its final name (chosen by the producer side)."""
        old = Path(w.path)
        if new is not None and new != old and old.is_dir():
            old.rename(new)
