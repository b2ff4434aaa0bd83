"""Shadow mode in the Rollout tab: a policy on a live stream, no action executed, each predicted
chunk drawn in the 3-D scene (engine: ``workbench/rollout/shadow.py``; docs/rollout.md, "Shadow
mode").

The section *Shadow (observe only)* runs the Rollout panel's chosen **Controller** on its chosen
**Environment** (``sim:TASK``: the embedded simulator, its own instance, frozen at the reset of the
panel's **Seed** or moved by the task's scripted expert; ``bridge``: the bridge URL joined with
the observe role, with the panel's bridge token) for **Ticks** observations, on a thread of its
own (never viser's event loop). Each tick, as it is checked (``ShadowRun(on_tick=...)``), is drawn
under the scene layer ``/shadow``:

- ``/shadow/chunk_<k>``: tick k's predicted chunk as a polyline of its end-effector positions
  (the x, y, z action dims), with ``/shadow/chunk_<k>/steps`` a point at each step; **green**
  when the tick is clean, **red** when it is flagged (``shadow.tick_flags``: clip, outside limits,
  jump, overrun, stale);
- only the last :data:`KEEP` chunks are kept (older ones are removed), the newest drawn thicker;
- ``/shadow/workspace``: the safety filter's workspace box (yellow line segments) and
  ``/shadow/limits``: the box of the robot's declared position limits (blue), drawn once per run.

A status line counts the ticks and the flags so far; when the run ends it gives the verdict, the
report's summary (``shadow.report_text``) shows below it and *Download the shadow report (JSON)*
sends the whole report to the browser (viser's file download). A new start clears the layer;
*Stop* ends the run after its current tick; so does the tab closing (:meth:`ShadowPanel.close`,
called from the Rollout panel's close), and the layer then stays until the next start.
"""

from __future__ import annotations

import html
import threading
from typing import TYPE_CHECKING, Any

import numpy as np

from workbench.rollout import shadow

if TYPE_CHECKING:
    from .context import PanelContext

LAYER = "/shadow"
KEEP = 12  # chunks kept in the scene (the older ones are removed)
CLEAN = (40, 190, 60)
FLAGGED = (230, 40, 40)
WORKSPACE = (230, 190, 0)
LIMITS = (60, 90, 230)
THICK, THIN = 4.0, 2.0  # the newest chunk's line, the older ones' (screen pixels)
POINT_M = 0.0015  # the step points' size (m)
START, STOP = "Start shadow", "Stop shadow"
DOWNLOAD = "Download the shadow report (JSON)"
REPORT_NAME = "shadow_report.json"


def segments(p: np.ndarray) -> np.ndarray:
    """``(N, 3)`` points -> ``(N - 1, 2, 3)`` segments of their polyline (one zero-length segment for one point)."""
    p = np.asarray(p, np.float32).reshape(-1, 3)
    return np.stack([p[:-1], p[1:]], axis=1) if len(p) > 1 else np.stack([p, p], axis=1)


def box_segments(lo: Any, hi: Any) -> np.ndarray:
    """The 12 edges of the axis-aligned box ``lo``..``hi`` as ``(12, 2, 3)`` segments."""
    lo, hi = np.asarray(lo, np.float64)[:3], np.asarray(hi, np.float64)[:3]
    c = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    return np.array([(c[i], c[j]) for i in range(8) for j in range(i + 1, 8) if np.sum(c[i] != c[j]) == 1],
                    np.float32).reshape(-1, 2, 3)


def status_line(ticks: list[dict[str, Any]], total: int, report: dict[str, Any] | None = None,
                error: str | None = None) -> str:
    """``**shadow running** · tick 3/5 · flagged 1 (jump 1) · no action executed``; finished:
    ``**shadow finished** · 5/5 ticks · ... · verdict **CLEAR**``."""
    by: dict[str, int] = {}
    for t in ticks:
        for f in shadow.tick_flags(t):
            by[f] = by.get(f, 0) + 1
    bad = sum(bool(shadow.tick_flags(t)) for t in ticks)
    flags = f"flagged {bad}" + (f" ({', '.join(f'{k} {n}' for k, n in by.items())})" if by else "")
    if error is not None:
        return f"**shadow failed** · {html.escape(error)}"
    if report is None:
        return f"**shadow running** · tick {len(ticks)}/{total} · {flags} · no action executed"
    s = report["summary"]
    return (f"**shadow finished** · {s['ticks']}/{total} ticks · {flags} · no action executed · "
            f"verdict **{s['verdict'].upper()}**")


class ShadowPanel:
    """The *Shadow (observe only)* section of one client's Rollout tab. ``source()`` gives the
    Rollout panel's choice as ``(source, token or None)``; ``policy()`` / ``seed()`` its controller
    and seed."""

    def __init__(self, v: "PanelContext", source: Any, policy: Any, seed: Any):
        self.v, self.sc = v, v.scene
        self._source, self._policy, self._seed = source, policy, seed
        gui = v.gui
        with gui.add_folder("Shadow (observe only)", expand_by_default=True):
            gui.add_markdown("The **Controller** above on the **Environment** above, no action executed: "
                             "each chunk in the 3-D scene (green clean, red flagged; the yellow box is the "
                             f"workspace, the blue one the position limits; the last {KEEP} chunks kept).")
            self.ticks = gui.add_number("Shadow ticks", 5, min=1, max=10_000, step=1)
            self.drive = gui.add_dropdown("Simulator drive", list(shadow.DRIVES), initial_value="none",
                                          hint="sim: only: none (frozen at the reset) or expert (the scripted "
                                               "expert moves the simulated robot while the policy watches)")
            self.deadline = gui.add_number("Deadline (ms)", 0.0, min=0.0, max=60_000.0, step=0.01,
                                           hint="an inference slower than this is an overrun (flagged); "
                                                "0: one control period")
            self.button = gui.add_button(START)
            self.status = gui.add_markdown("shadow: idle")
            self.summary = gui.add_markdown("")
            self.download = gui.add_button(DOWNLOAD, disabled=True)
        self._lock = threading.Lock()
        self._run: Any = None
        self._thread: threading.Thread | None = None
        self._closed = threading.Event()
        self._want_stop = threading.Event()  # Stop pressed (maybe while the stream or the policy still opens)
        self.report: dict[str, Any] | None = None
        self.ticks_seen: list[dict[str, Any]] = []
        self.chunks: dict[int, tuple[Any, Any]] = {}  # tick -> (polyline, step points) in the scene
        self.boxes: list[Any] = []  # the layer, the workspace box, the limits box
        self._pos: list[int] = []  # the x, y, z action dims of the running stream
        self.button.on_click(lambda _: self.stop() if self.running else self.start())
        self.download.on_click(lambda _: self.send_report())

    @property
    def running(self) -> bool:
        t = self._thread
        return t is not None and t.is_alive()

    # -- controls (viser's thread pool) -----------------------------------------------------------
    def start(self) -> None:
        with self._lock:
            if self.running:
                return
            self.report, self.ticks_seen = None, []
            self._want_stop.clear()
            self.download.disabled = True
            self.summary.content = ""
            self._clear_scene()
            self.status.content = "**shadow starting** · opening the stream and the policy"
            self.button.label = STOP
            total = int(self.ticks.value)
            self._thread = threading.Thread(target=self._work, args=(total,), daemon=True,
                                            name=f"shadow-panel-{self.v.client.client_id}")
            self._thread.start()

    def stop(self) -> None:
        self._want_stop.set()
        run = self._run
        if run is not None:
            run.stop()

    def send_report(self) -> None:
        from stereopatch.core.jsonsafe import dumps

        if self.report is not None:
            self.v.client.send_file_download(REPORT_NAME, dumps(self.report, what="shadow report", indent=1).encode(),
                                             save_immediately=True)

    # -- the run (its own thread) -----------------------------------------------------------------
    def _open(self) -> tuple[Any, Any, str]:
        """(stream, controller, its name) of the Rollout panel's choice; the errors say why not."""
        source, token = self._source()
        name = self._policy()
        stream = shadow.open_stream(source, seed=int(self._seed()), drive=self.drive.value if source.startswith("sim:")
                                    else "none", token=token)
        try:
            return stream, self._controller(name, stream), name
        except BaseException:
            stream.close()
            raise

    def _controller(self, name: str, stream: Any) -> Any:
        from stereopatch.evaluation.controllers import ExpertController, PolicyController

        if name == "expert":
            env = getattr(stream, "env", None)
            if not hasattr(env, "task_state"):
                raise shadow.ShadowError("the scripted expert needs the simulator's state: shadow it on sim:TASK")
            return ExpertController(env)
        from stereopatch.remote import is_remote, open_policy
        from workbench.rollout.service import service_for

        spec = name if is_remote(name) else str(service_for(self.v.session).policy_path(name))
        return PolicyController(open_policy(spec), name=name)

    def _work(self, total: int) -> None:
        stream = ctrl = None
        try:
            stream, ctrl, name = self._open()
            ms = float(self.deadline.value or 0.0)
            cfg = shadow.ShadowConfig(ticks=total, seed=int(self._seed()), deadline_s=ms / 1e3 if ms > 0 else None)
            run = shadow.ShadowRun(stream, ctrl, cfg, policy_name=name, on_tick=lambda t: self._tick(t, total))
            self._run = run
            if self._want_stop.is_set() or self._closed.is_set():  # stopped while it opened: no tick runs
                run.stop()
            self._draw_boxes(run)
            report = run.run()
            self.report = report
            self.status.content = status_line(self.ticks_seen, total, report)
            self.summary.content = "```text\n" + shadow.report_text(report) + "\n```"
            self.download.disabled = False
        except Exception as e:  # noqa: BLE001 - the panel stays alive and says why the shadow did not run
            self.status.content = status_line(self.ticks_seen, total, error=f"{type(e).__name__}: {e}")
        finally:
            self._run = None
            if stream is not None:
                stream.close()
            policy = getattr(ctrl, "policy", None)
            getattr(policy, "close", lambda: None)()  # a policy server's connection
            if not self._closed.is_set():
                self.button.label = START

    def _tick(self, t: dict[str, Any], total: int) -> None:
        """Draw tick ``t``'s chunk (ShadowRun's on_tick: the run's thread)."""
        self.ticks_seen.append(t)
        if self._closed.is_set():
            self.stop()
            return
        pos = self._pos
        if pos:
            k = int(t["tick"])
            p = np.asarray(t["chunk"], np.float32)[:, pos]
            colour = FLAGGED if shadow.tick_flags(t) else CLEAN
            line = self.sc.add_line_segments(f"{LAYER}/chunk_{k}", segments(p), colour, thickness=THICK,
                                             thickness_units="screen")
            steps = self.sc.add_point_cloud(f"{LAYER}/chunk_{k}/steps", p, colour, point_size=POINT_M,
                                            point_shape="circle")
            prev = self.chunks.get(k - 1)
            if prev is not None:
                prev[0].thickness = THIN
            self.chunks[k] = (line, steps)
            for old in [j for j in self.chunks if j <= k - KEEP]:
                for h in reversed(self.chunks.pop(old)):
                    _remove(h)
        self.status.content = status_line(self.ticks_seen, total)

    def _draw_boxes(self, run: Any) -> None:
        names = list(run.spec.action_names)
        self._pos = run.pos
        if not self._pos:
            self.status.content = (f"**shadow running** · the actions ({', '.join(names)}) have no x, y, z: "
                                   "nothing to draw in 3-D")
            return
        a_lo, a_hi = run.limits.low[self._pos], run.limits.high[self._pos]
        layer = self.sc.add_frame(LAYER, show_axes=False)
        ws = self.sc.add_line_segments(f"{LAYER}/workspace", box_segments(run.spec.workspace_low,
                                                                          run.spec.workspace_high),
                                       WORKSPACE, thickness=3.0, thickness_units="screen")
        boxes = [layer, ws]
        if np.all(np.isfinite(a_lo)) and np.all(np.isfinite(a_hi)):
            boxes.append(self.sc.add_line_segments(f"{LAYER}/limits", box_segments(a_lo, a_hi), LIMITS,
                                                   thickness=1.5, thickness_units="screen"))
        self.boxes = boxes

    def _clear_scene(self) -> None:
        chunks, self.chunks = self.chunks, {}
        boxes, self.boxes = self.boxes, []
        for line, steps in chunks.values():
            _remove(steps)
            _remove(line)
        for h in reversed(boxes):
            _remove(h)

    def close(self) -> None:
        """The tab is gone: end the run after its current tick (the thread exits on its own)."""
        self._closed.set()
        self.stop()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout=2.0)


def _remove(h: Any) -> None:
    try:
        h.remove()
    except Exception:  # noqa: BLE001 - already gone with its parent or a closed client: nothing to remove
        pass
