"""The viser viewer: one :class:`ViewerApp` per server, one :class:`ClientViewer` per browser tab.

Wiring only: the panels (one module each) build their GUI and draw what the Session (diagnostics
engine + Policy, cached) computes. viser runs callbacks on a thread pool, so callbacks never draw:
they change the client's :class:`~workbench.viewer.state.ViewState` and mark *parts* dirty; a
per-client render thread draws the latest state (superseded requests are merged, latest wins).

Parts: ``lists`` (policy/episode choices changed), ``episode``, ``frame`` (observation panels),
``analysis`` (everything computed from the primary policy's frame analysis), ``patch`` (attention
of the clicked patch), ``compare`` (second policy), ``support`` (box). The status line ends with
``ready t=<frame>`` once every panel shows frame ``t`` (the benchmark and tests wait for it); while
playing, only the panels marked ``during_playback`` draw and the status line reads ``playing t=``.

The selection (patch and pixel) is chosen before any panel draws (``defaults``), changes through
:meth:`ClientViewer.select_pixel` and :meth:`ClientViewer.switch`, and its label is redrawn from the
state at once. Clicks on GUI pictures and plots reach the server through a hidden GUI input that a
script sent to each browser tab fills in (``relay``).
"""

from __future__ import annotations

import os
import threading
import time
import traceback
from typing import Any, Callable

import viser

from ..errors import SessionError
from ..session import Session
from . import attention, compare, controls, data, images, latency, probes, saliency, scene3d, support, swaps
from . import closed_loop, defaults, gallery, hover, links, plots, relay, rollout_panel, studies, timeline
from .panel import Pictures, ShownAnalysis
from .state import ViewState

PROFILE = bool(os.environ.get("WORKBENCH_PROFILE"))
CONTROL_WIDTH = 760  # px of the control column: maps and tables readable at 1600x1000
ORDER = ("lists", "episode", "frame", "analysis", "patch", "compare", "support")
POPOUT = " (pop-out)"  # the tab name of a pop-out window ends with this
READ_AHEAD_IDLE_S = 0.05  # idle time after a frame is drawn before the next one is read ahead


class ClientViewer:
    """The GUI, scene and render thread of one connected client; to its panels, a
    :class:`~workbench.viewer.context.PanelContext` (the part of it they may use)."""

    def __init__(self, app: "ViewerApp", client: viser.ClientHandle):
        self.app, self.client, self.session = app, client, app.session
        self.gui, self.scene = client.gui, client.scene
        self.state = ViewState()
        self._cond = threading.Condition()
        self._dirty: set[str] = set()
        self._closed = False
        self.obs: Any = None
        self.analysis: Any = None
        self.ready_frame: int | None = None
        self._step = 1  # the direction of the last frame change: the frame read ahead is ready_frame + _step
        self.render_parts: set[str] = set()  # the parts of the render in progress
        self.timings: dict[str, float] = {}  # ms per panel part of the last render (for profiling)
        self.drawn: list[tuple[float, int]] = []  # (monotonic time, frame) of frames drawn while playing
        self.browser_fps: tuple[float, float] | None = None  # (rate, monotonic time): what the browser drew
        self.tab_names: list[str] = []
        self.linked = False  # the page's link was read (links.py): from now on the URL follows the view
        self.link_query = ""  # the view's query last written to the page
        self.page_url = ""  # the page's URL as the browser sent it (the base of view_link)
        self._link_note: list[Any] = []  # [note, (policy, episode, frame) asked, shown at that view yet]
        self._pick_default()
        self._story_defaults()  # policy, episode, frame and patch chosen before any panel draws
        from viser._gui_api import _apply_default_order  # viser 1.1.1 (pinned): the GUI's element order counter

        self.plots = plots.Plots(self.gui, lambda: _apply_default_order(None))
        self.pictures = Pictures(lambda: self.plots.current_tab)  # pictures of hidden tabs wait for the tab
        self.pickers: dict[str, Callable[[relay.Pick], tuple[float, float] | None]] = {}
        self.plot_clicks: dict[str, Callable[[relay.Pick], None]] = {}
        self.controls = controls.ControlsPanel(self)
        self.live_bar = rollout_panel.LiveBar(self.gui, order=self.controls.status.order)  # live status, e-stop
        tabs = self.gui.add_tab_group()
        with self._tab(tabs, "Images"):
            self.images = images.ImagesPanel(self)
        with self._tab(tabs, "Attention"):
            self.attention = attention.AttentionPanel(self)
        with self._tab(tabs, "Timeline"):
            self.timeline = timeline.TimelinePanel(self)
        with self._tab(tabs, "Swaps"):
            self.swaps = swaps.SwapsPanel(self)
        with self._tab(tabs, "Probes"):  # depth edit and deletion curves (workbench/viewer/probes.py)
            self.probes = probes.ProbesPanel(self)
        with self._tab(tabs, "Saliency"):
            self.saliency = saliency.SaliencyPanel(self)
        with self._tab(tabs, "Support"):
            self.support = support.SupportPanel(self)
        with self._tab(tabs, "Latency"):
            self.latency = latency.LatencyPanel(self)
        with self._tab(tabs, "Compare"):
            self.compare = compare.ComparePanel(self)
        with self._tab(tabs, "Data"):
            self.data = data.DataPanel(self)
        with self._tab(tabs, "Rollout"):  # live rollouts (workbench/viewer/rollout_panel.py)
            self.rollout = rollout_panel.RolloutPanel(self)
        with self._tab(tabs, "Studies"):  # study tables, plots, a cell's episodes (workbench/viewer/studies.py)
            self.studies = studies.StudiesPanel(self)
        with self._tab(tabs, "Gallery"):  # failure triage across campaigns, cells, recordings (viewer/gallery.py)
            self.gallery = gallery.GalleryPanel(self)
        with self._tab(tabs, "Closed loop"):  # paired control / intervention campaigns (viewer/closed_loop.py)
            self.closed_loop = closed_loop.ClosedLoopPanel(self)
        self.plots.building = self.pictures.building = None
        self.plots.open_tab("Images")  # the tab the browser shows first
        self.scene3d = scene3d.ScenePanel(self)
        self.panels = [self.controls, self.images, self.scene3d, self.attention, self.saliency, self.support,
                       self.compare, self.swaps, self.probes, self.latency, self.data, self.timeline, self.gallery]
        self._install_relay()
        self._thread = threading.Thread(target=self._loop, name=f"viewer-client-{client.client_id}", daemon=True)
        self._thread.start()
        self.request("lists", "episode")

    def _tab(self, tabs: Any, name: str) -> Any:
        """Tab ``name`` of ``tabs`` as the GUI context; its plots are added when it is first shown."""
        tab = tabs.add_tab(name)
        self.tab_names.append(name)
        self.plots.building = (name, tab)
        self.pictures.building = name
        return tab

    # -- clicks on GUI images and plots (workbench/viewer/relay.py) -------------------------------

    def pickable(self, label: str, to_pixel: Callable[[relay.Pick], tuple[float, float] | None]) -> None:
        """Clicks on the GUI image labelled ``label`` select the patch under ``to_pixel(pick)``."""
        self.pickers[label] = to_pixel

    def on_plot_click(self, meta: str, fn: Callable[[relay.Pick], None]) -> None:
        """Clicks on the plotly figure whose ``layout.meta`` is ``meta`` call ``fn(pick)``."""
        self.plot_clicks[meta] = fn

    def _install_relay(self) -> None:
        from viser import _messages  # viser 1.1.1 (pinned): the message that runs a script in the browser

        self.relay = self.gui.add_text(relay.RELAY_LABEL, "", order=1e9)

        self.link_out = self.gui.add_text(links.LINK_LABEL, "", order=1e9 + 1)  # the view's query, for the URL

        @self.relay.on_update
        def _(_) -> None:
            text = str(self.relay.value)
            if text.startswith("url|"):  # the page's query, once on load (links.py)
                self.on_link(text.split("|", 2)[2] if text.count("|") >= 2 else "")
                return
            if text.startswith("key|"):
                self.on_key(text.split("|")[1])
                return
            pick = relay.Pick.parse(text)
            if pick is not None:
                self.on_pick(pick)

        # one script: the click relay, then the deep links and keys (which send through the relay)
        src = (relay.script(self.relay._impl.uuid, list(self.pickers), drawn=images.RGB_LABEL) + "\n"
               + links.script(self.link_out._impl.uuid))
        self.gui._websock_interface.queue_message(_messages.RunJavascriptMessage(source=src))

    # -- deep links and keys (workbench/viewer/links.py) -----------------------------------------

    def on_link(self, q: str) -> None:
        """Restore the view that the page's URL (or query) ``q`` names (what cannot be restored is named on the status line)."""
        sess, st = self.session, self.state

        def frames(eid: str) -> int:
            try:
                return int(sess.frames(eid))
            except SessionError:
                return 0

        self.page_url = q if q.startswith(("http://", "https://")) else ""
        r = links.parse(q, policies=sess.policy_names(), episodes=sess.episode_ids(), frames=frames, grid=self.grid,
                        tabs=self.tab_names, current_policy=st.policy, current_episode=st.episode)
        if r.asked:
            if (r.policy and r.policy != st.policy) or (r.episode and r.episode != st.episode):
                self.switch(policy=r.policy, episode=r.episode if r.episode != st.episode else None)
            changes: dict[str, Any] = {}
            if r.frame is not None:
                changes["frame"] = r.frame
            if r.patch is not None:
                grid, hw = self.grid(), self.image_hw(self.state.episode)
                if grid is not None and hw is not None:
                    changes.update(patch=r.patch, pixel=defaults.cell_centre(r.patch, grid, hw),
                                   selection_note="from the link")
            if r.compare is not None:
                changes["compare"] = r.compare
                self.compare.sel.value = r.compare
            self.update_state(**changes)
            with self.session.lock:
                view = (self.state.policy, self.state.episode, self.state.frame)
            self._link_note = [r.note(), view, False] if r.ignored else []
            self._label_now()
            self.request("episode")
        self.linked = True
        self.write_link()

    def view_link(self, **view: Any) -> str:
        """A deep link to ``view`` (``links.query``'s keys) on this page's viewer URL (the API's viewer URL
        when the page has not said where it is)."""
        base = self.page_url or self.app.links().get("viewer", "") or "/"
        return links.link(base, **view)

    def view_query(self) -> str:
        with self.session.lock:
            st = self.state
            return links.query(policy=st.policy, episode=st.episode, frame=st.frame if st.episode else None,
                               patch=st.patch, tab=self.plots.current_tab, compare=st.compare)

    def write_link(self) -> None:
        """The page's URL shows the current view (once the page's own link was read)."""
        if not self.linked or self.closed:
            return
        q = self.view_query()
        if q != self.link_query:
            self.link_query = q
            self.link_out.value = q

    def on_key(self, name: str) -> None:
        """A key pressed in the page (not in a text field): frame, play/pause, episode, e-stop."""
        c = self.controls
        if name in ("left", "right"):
            if self.state.episode is None:
                return
            c.stop_play()
            n = self.session.frames(self.state.episode)
            t = int(c.frame.value) + (1 if name == "right" else -1)
            c.frame.value = int(min(max(t, 0), max(n - 1, 0)))  # the slider callback requests it
        elif name == "space":
            c.toggle_play()
        elif name in ("prev_episode", "next_episode"):
            eps = self.session.episode_ids()
            if not eps:
                return
            i = eps.index(self.state.episode) if self.state.episode in eps else -1
            c.stop_play()
            self.switch(episode=eps[(i + (1 if name == "next_episode" else -1)) % len(eps)])
        elif name == "estop":
            self.rollout._command("estop")  # source "viewer", run or no run

    def on_pick(self, pick: relay.Pick) -> None:
        if pick.what.startswith("tab:"):  # the browser shows another tab: its plots and pictures are drawn now
            name = pick.what[4:]
            if name.endswith(POPOUT):  # a pop-out window's own tab: the main tab group still shows its tab
                return
            self.plots.open_tab(name)
            self.request("tab")  # the render thread draws the pictures that waited for this tab
            self.write_link()
            return
        if pick.what.startswith("hover:"):  # the mouse over a picture: the read-out line (hover.py)
            fn = self.pickers.get(pick.what[6:])
            px = fn(pick) if fn is not None else None
            if px is not None:
                self.controls.hover.content = hover.readout(self, pick.what[6:], px)
            return
        if pick.what.startswith("fps:"):  # the page's count of RGB pictures drawn per second (relay.py)
            try:
                self.browser_fps = (float(pick.what[4:]), time.monotonic())
            except ValueError:
                pass  # a malformed report: ignored, the server's own count is shown
            return
        if pick.what.startswith("plot:"):
            fn = self.plot_clicks.get(pick.what[5:])
            if fn is not None:
                fn(pick)
            return
        fn = self.pickers.get(pick.what)
        px = fn(pick) if fn is not None else None
        if px is None:
            return
        if self.state.click_mode == "support":
            self.support.on_pixel(px)
        else:
            self.select_pixel(px, note=f"clicked on {pick.what!r}")

    def jump(self, frame: int) -> None:
        """Go to ``frame`` of the current episode (timeline clicks)."""
        if self.state.episode is None:
            return
        n = self.session.frames(self.state.episode)
        self.controls.stop_play()
        self.controls.frame.value = int(min(max(frame, 0), n - 1))  # the slider callback requests it

    def popout(self, title: str, items: list[tuple[str, Any]]) -> None:
        """A floating window with ``items`` (label, picture) at twice their size (full resolution for
        the small maps), closed by its own button; the user can move, dock and resize it."""
        from .. import imaging

        panel = self.gui.add_panel()
        with panel.add_tab(f"{title}{POPOUT}"):
            for label, img in items:
                if img is None or img.shape[0] <= 8:
                    continue
                self.gui.add_image(imaging.upscale(img, 2 if img.shape[1] <= 800 else 1), label=label, format="png")
            close = self.gui.add_button("Close this window")
        close.on_click(lambda _: panel.remove())
        panel.float(x=12, y=12, width=1180, height=900)

    # -- state -----------------------------------------------------------------------------------

    def _pick_default(self) -> None:
        s = self.state
        pols, eps = self.session.policy_names(), self.session.episode_ids()
        good = self.session.loadable_policy_names()  # unloadable ones stay listed, with their reason
        s.policy = s.policy if s.policy in pols else (good[0] if good else None)
        s.episode = s.episode if s.episode in eps else (eps[0] if eps else None)
        s.donor_episode = s.donor_episode if s.donor_episode in eps else (eps[-1] if eps else None)

    def _story_defaults(self) -> None:
        """Open on the main StereoPatch policy, a stack_extract episode just before the grasp and the
        stack's patch (``workbench/viewer/defaults.py``)."""
        s = self.state
        s.policy = defaults.pick_policy(self.session) or s.policy
        eid, t = defaults.pick_episode(self.session)
        if eid is None:
            return
        s.episode, s.frame = eid, t
        grid, hw = self.grid(s.policy), self.image_hw(eid)
        if grid is None or hw is None:
            return
        px = defaults.grasp_pixel(self.session, eid)
        if px is None:
            s.patch = (grid[0] // 2, grid[1] // 2)
            s.pixel = defaults.cell_centre(s.patch, grid, hw)
            s.selection_note = "default: the grid's centre"
        else:
            s.pixel, s.patch = px, self.cell_of(px, grid, hw)
            s.selection_note = defaults.grasp_note(self.session, eid)

    def image_hw(self, eid: str | None) -> tuple[int, int] | None:
        """The reference image size ``(H, W)`` of episode ``eid``."""
        if eid is None:
            return None
        try:
            return tuple(int(x) for x in self.session.observation(eid, 0).rgb.shape[:2])  # type: ignore[return-value]
        except SessionError:
            return None

    @staticmethod
    def cell_of(px: tuple[float, float], grid: tuple[int, int], hw: tuple[int, int]) -> tuple[int, int]:
        from stereopatch.core.geometry import pixel_to_cell

        r, c = pixel_to_cell(px[0], px[1], hw, grid)
        return int(r), int(c)

    def select_pixel(self, px: tuple[float, float], note: str = "") -> None:
        """Select the patch under reference-image pixel ``px`` on the primary policy's grid."""
        grid, hw = self.grid(), self.image_hw(self.state.episode)
        if grid is None or hw is None:
            return
        self.update_state(patch=self.cell_of(px, grid, hw), pixel=px, selection_note=note)
        self._label_now()
        self.request("patch")

    def switch(self, *, policy: str | None = None, episode: str | None = None) -> None:
        """Change the primary policy and/or the episode, carrying the selected patch over when the new
        grid and image allow it (same image size: the same pixel on the new grid), else resetting it
        to the new episode's default patch, and saying which in ``selection_note``."""
        with self.session.lock:
            st = self.state
            old_pol, old_eid, px, patch = st.policy, st.episode, st.pixel, st.patch
        new_pol, new_eid = policy or old_pol, episode or old_eid
        old_grid, new_grid = self.grid(old_pol), self.grid(new_pol)
        old_hw, new_hw = self.image_hw(old_eid), self.image_hw(new_eid)
        changes: dict[str, Any] = {"policy": new_pol, "episode": new_eid}
        if episode is not None and episode != old_eid:
            changes.update(frame=0, box=None, pending_corner=None)
        cell, pixel, note = defaults.carry_selection(
            px, patch, st.selection_note, old_grid, new_grid, old_hw, new_hw,
            lambda: defaults.grasp_pixel(self.session, new_eid) if new_eid else None, new_pol or "",
            new_episode=new_eid != old_eid, default_note=lambda: defaults.grasp_note(self.session, new_eid))
        changes.update(patch=cell, pixel=pixel, selection_note=note)
        self.update_state(**changes)
        self._label_now()
        self.request("episode" if "frame" in changes else "analysis")
        self.request("patch", "compare", "support")

    def _label_now(self) -> None:
        """Redraw the selection label at once (the panels follow on the render thread)."""
        with self.session.lock:
            st = ViewState(**vars(self.state))
        self.controls.show_selection(self, st)
        self.write_link()

    def update_state(self, **changes: Any) -> None:
        """Change the view state (under the session lock: callbacks run on viser's thread pool)."""
        with self.session.lock:
            for k, v in changes.items():
                setattr(self.state, k, v)

    def request(self, *parts: str) -> None:
        """Mark parts dirty; the render thread draws them soon (merged with pending requests)."""
        with self._cond:
            self._dirty.update(parts)
            self._cond.notify()

    def last_part(self, part: str, among: tuple[str, ...]) -> bool:
        """True when ``part`` is the last of ``among`` (in drawing order) in the render in progress: a
        panel that reacts to several parts draws a shared picture only once."""
        present = [p for p in ORDER if p in among and p in self.render_parts]
        return not present or present[-1] == part

    def grid(self, policy: str | None = None) -> tuple[int, int] | None:
        """The patch grid ``(H_p, W_p)`` of ``policy`` (default: the primary one), from its config."""
        name = policy or self.state.policy
        if name is None:
            return None
        g = (self.session.policy_entry(name).info.get("perception") or {}).get("grid")
        return (int(g[0]), int(g[1])) if g else None

    def set_status(self, text: str) -> None:
        self.controls.status.content = text

    def refresh_lists(self) -> None:
        self._pick_default()
        self.request("lists", "episode")

    @property
    def closed(self) -> bool:
        """True once the browser tab is gone (:meth:`close`): the panels' own threads stop."""
        return self._closed

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()
        self.update_state(playing=False)
        self.rollout.close()

    # -- render thread ---------------------------------------------------------------------------

    def _loop(self) -> None:
        while True:
            with self._cond:
                while not self._dirty and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                parts, self._dirty = set(self._dirty), set()
            try:
                self._render(parts)
            except SessionError as e:
                self.set_status(f"**problem:** {e}")
            except Exception as e:  # noqa: BLE001 - show it, keep the viewer alive
                traceback.print_exc()
                self.set_status(f"**error:** {type(e).__name__}: {e}")

    def _render(self, parts: set[str]) -> None:
        t0 = time.perf_counter()
        if "lists" in parts:
            self._pick_default()
        if "episode" in parts:
            parts.add("frame")
        if "frame" in parts:
            parts.update(("analysis", "patch", "compare", "support"))
        grid = hw = None
        if self.state.patch is None and self.state.episode is not None:
            grid, hw = self.grid(self.state.policy), self.image_hw(self.state.episode)
        with self.session.lock:
            if self.state.patch is None and self.state.episode is not None:
                if grid is not None and hw is not None:  # a patch is always selected where there is a grid
                    self.state.patch = (grid[0] // 2, grid[1] // 2)
                    self.state.pixel = defaults.cell_centre(self.state.patch, grid, hw)
                    self.state.selection_note = "default: the grid's centre"
                    parts.add("patch")
            st = ViewState(**vars(self.state))
        self.render_parts = set(parts)
        self.timings = {}
        # while playing, only the panels that follow the frame draw; the rest catch up on stop
        panels = [p for p in self.panels if getattr(p, "during_playback", False)] if st.playing else self.panels
        if st.episode is None:
            for p in self.panels:
                p.empty(self)
            msg = "; ".join(self.session.messages)
            self.set_status("**No episodes loaded.** Start with `workbench serve --episodes DIR` or load a folder "
                            "in the *Data* tab." + (f"\n\n{msg}" if msg else ""))
            return
        if "frame" in parts:
            tp = time.perf_counter()
            if st.frame != self.ready_frame and self.ready_frame is not None:
                self._step = 1 if st.frame > self.ready_frame else -1
            self.obs = self.session.observation(st.episode, st.frame)
            self.analysis = None
            self.timings["observation"] = (time.perf_counter() - tp) * 1e3
        model: dict[str, float] | None = None  # the frame analysis' timing when the model ran here
        for name in ORDER:
            if name not in parts:
                continue
            if name == "analysis" and st.policy is not None:
                cached = self.session.cached_prediction(st.policy, st.episode, st.frame)
                if cached is None and st.playing:
                    self.analysis = None  # playback drops the model run, not the frame (chunk hidden)
                    continue
                if cached is None:
                    self.set_status(f"computing frame {st.frame} with {st.policy} ...")
                tp = time.perf_counter()
                # the forward pass; the saliency's backward runs when a panel drawn reads it
                self.analysis = ShownAnalysis(self.session, st.policy, st.episode, st.frame,
                                              self.session.prediction(st.policy, st.episode, st.frame))
                self.timings["analysis"] = (time.perf_counter() - tp) * 1e3
                model = None if cached is not None else dict(self.analysis.timing or {})
            with self.client.atomic():  # one wake-up of viser's sender per part, not one per message
                for p in panels:
                    if name in p.parts:
                        tp = time.perf_counter()
                        p.update(self, name, st)
                        self.timings[f"{type(p).__name__}.{name}"] = (time.perf_counter() - tp) * 1e3
            if name == "frame" and st.playing:
                self._played(st)
            if name == "frame" and self._superseded():
                return  # a newer frame is waiting: skip the rest of this one
        if "tab" in parts:  # a tab was shown: its pictures that waited (drawn after the panels above)
            tp = time.perf_counter()
            self.pictures.open_tab(self.plots.current_tab or "")
            self.timings["tab"] = (time.perf_counter() - tp) * 1e3
        ms = (time.perf_counter() - t0) * 1e3
        if PROFILE:
            parts_ms = ", ".join(f"{k} {v:.0f}" for k, v in sorted(self.timings.items(), key=lambda kv: -kv[1])[:8])
            inner = "" if not model else " (model: " + ", ".join(
                f"{k} {float(v):.1f}" for k, v in model.items() if isinstance(v, (int, float))) + ")"
            print(f"render {ms:.0f} ms: {parts_ms}{inner}", flush=True)
        self.ready_frame = st.frame
        self.write_link()
        if st.playing:
            return  # not "ready": the panels that only draw when stopped have not drawn this frame
        note = self._link_status(st)
        if "analysis" in parts:  # the Latency tab's breakdown (built when that tab is shown)
            self.latency.show_frame_change(st.frame, ms, dict(self.timings), model)
        if st.policy is None:
            self.set_status(f"{st.episode} frame {st.frame}: no policy loaded (load one in the *Data* tab) "
                            f"· ready t={st.frame}{note}")
        else:
            self.set_status(f"{st.episode} frame {st.frame} · {st.policy} · {ms:.0f} ms · ready t={st.frame}{note}")
        self.client.flush()  # the status line goes out now, not at viser's next message window
        self._read_ahead(st)

    def _read_ahead(self, st: ViewState) -> None:
        """Once the viewer has been idle for ``READ_AHEAD_IDLE_S``: read the next frame's observation
        and stored features (in the direction of the last frame change; ``Session.read_ahead``, no
        model), so a frame change to it after a pause starts its model at once. A request that comes
        sooner (the next frame change of a drag or of a script) is drawn instead, at once: the read
        would only delay it. A read that fails is left for that frame change to report."""
        if st.playing or st.policy is None or st.episode is None:
            return
        with self._cond:
            if not self._dirty and not self._closed:
                self._cond.wait(READ_AHEAD_IDLE_S)  # request() wakes it
            if self._dirty or self._closed:
                return
        try:
            self.session.read_ahead(st.policy, st.episode, st.frame + self._step)
        except Exception:  # noqa: BLE001 - reading ahead is a guess: the frame change to that frame reports any problem
            pass

    def _link_status(self, st: ViewState) -> str:
        """The link's note while the view is the one the link opened (gone once the view moves on)."""
        if not self._link_note:
            return ""
        note, view, seen = self._link_note
        if (st.policy, st.episode, st.frame) == view:
            self._link_note[2] = True
            return f"\n\n**{note}**"
        if seen:
            self._link_note = []
        return ""

    def _played(self, st: ViewState) -> None:
        """A frame was drawn during playback: the status line shows it and the rate achieved."""
        now = time.monotonic()
        self.drawn = [d for d in self.drawn if now - d[0] < 2.0] + [(now, st.frame)]
        span = self.drawn[-1][0] - self.drawn[0][0]
        fps = (len(self.drawn) - 1) / span if span > 0 else 0.0
        b = self.browser_fps
        if b is not None and now - b[1] < 2.5:  # the rate the page reports its RGB picture redrawn at
            self.set_status(f"{st.episode} · {st.policy} · **playing** t={st.frame} at {b[0]:.1f} fps drawn by the "
                            f"browser (sent {fps:.1f}, asked {st.fps:g})")
        else:
            self.set_status(f"{st.episode} · {st.policy} · **playing** t={st.frame} at {fps:.1f} fps (asked {st.fps:g})")

    def _superseded(self) -> bool:
        with self._cond:
            return bool(self._dirty & {"frame", "episode"})


def client_index_html() -> bytes:
    """viser's whole browser client (one self-contained HTML file shipped in the wheel), for the
    token-guarded proxy that the API serves at ``/viewer/``."""
    from pathlib import Path

    return (Path(viser.__file__).resolve().parent / "client" / "build" / "index.html").read_bytes()


class ViewerApp:
    """The viser server and its clients. ``host``/``port`` of the viser server (port 0: any free one;
    read :attr:`port`); ``links`` gives the API/landing-page URLs shown in the Data tab.

    ``access`` (a :class:`workbench.access.AccessPolicy`) checks every websocket connection to viser
    before it gets anything: Host and Origin, and with a token the token or the API proxy's secret.
    viser 1.1.1 has no public hook for this; the check is the first of its internal per-connection
    callbacks, which run after the handshake and before any message is sent or received, and it
    closes the connection (code 4403) when refused. Clients it did not admit never get a GUI.
    (viser's own HTTP answers serve only viser's public client files; all data goes over the websocket.)
    """

    def __init__(self, session: Session, host: str = "127.0.0.1", port: int = 0, *, label: str = "StereoPatch Workbench",
                 links: Callable[[], dict[str, str]] | None = None, verbose: bool = False, access: Any = None):
        self.session = session
        self.links = links or (lambda: {})
        self.access = access
        self._admitted: set[int] = set()
        self.refused = 0  # connections refused by the access check
        self.server = viser.ViserServer(host=host, port=port, label=label, verbose=verbose)
        self._install_gate()
        self.server.gui.configure_theme(control_width="large", dark_mode=False, show_logo=False)
        self.server.gui.main_panel.set_width(CONTROL_WIDTH)  # a wide column (the user can resize it)
        self.clients: dict[int, ClientViewer] = {}
        self.studies: Any = None  # a workbench.studies.StudyLibrary for the Studies panel
        self._lock = threading.Lock()
        scene3d.add_shared_scene(self.server.scene)
        cam = self.server.initial_camera
        cam.position, cam.look_at, cam.up = scene3d.OVERVIEW_POSITION, scene3d.OVERVIEW_LOOK_AT, (0.0, 0.0, 1.0)
        cam.fov, cam.near = 0.75, 0.005
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        session.on_progress(self._progress)

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    def _install_gate(self) -> None:
        ws_server = self.server._websock_server  # viser 1.1.1 internals (the version is pinned)

        async def gate(conn: Any) -> None:
            raw = ws_server._live_connections.get(conn.client_id)
            if raw is None:
                return
            if self.access is not None:
                from ..access import header_map

                headers = header_map(raw.request.headers.raw_items())
                denied = self.access.check_viewer(headers, raw.request.path.partition("?")[2])
                if denied is not None:
                    self.refused += 1
                    await raw.close(4403, denied.detail[:120])
                    return
            self._admitted.add(conn.client_id)

        ws_server._client_connect_cb.insert(0, gate)

        @ws_server.on_client_disconnect
        async def _(conn: Any) -> None:
            self._admitted.discard(conn.client_id)

    def _connect(self, client: viser.ClientHandle) -> None:
        if client.client_id not in self._admitted:
            return  # refused (or connected before the check was in place): no GUI, nothing drawn
        cv = ClientViewer(self, client)
        with self._lock:
            self.clients[client.client_id] = cv

    def _disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            cv = self.clients.pop(client.client_id, None)
        if cv is not None:
            cv.close()

    def _progress(self, message: str, fraction: float) -> None:
        with self._lock:
            cvs = list(self.clients.values())
        for cv in cvs:
            cv.controls.show_progress(message, fraction)

    def refresh_all(self) -> None:
        """Policies or episodes were added: every client updates its choices."""
        with self._lock:
            cvs = list(self.clients.values())
        for cv in cvs:
            cv.refresh_lists()

    def stop(self) -> None:
        with self._lock:
            cvs = list(self.clients.values())
            self.clients.clear()
        for cv in cvs:
            cv.close()
        self.server.stop()
