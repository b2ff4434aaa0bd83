"""Episode and frame selection, play/pause/step, the primary policy, the status line, the selected
patch and progress.

Playback keeps the requested rate by the clock: frame ``f0 + k`` is requested at ``t0 + k / fps``
whether or not the previous one has been drawn in full; while playing, the render thread draws only
the panels that follow the frame (images, 3-D scene, timeline) and the others catch up when playback
stops (work is dropped, frames are not). The play button reads "pause" while playing."""

from __future__ import annotations

import threading
import time
from typing import TYPE_CHECKING

from . import links
from .panel import NONE, Panel, options

PLAY, PAUSE = "▶ play", "❚❚ pause"
BUTTONS = ("|<", "<", PLAY, ">", ">|")

if TYPE_CHECKING:
    from .context import PanelContext
    from .state import ViewState


class ControlsPanel(Panel):
    parts = frozenset({"lists", "episode", "patch"})
    during_playback = True

    def __init__(self, v: "PanelContext"):
        gui, s = v.gui, v.state
        self.v = v
        self.status = gui.add_markdown("starting ...")
        self.selection = gui.add_markdown("")  # the selected patch: always drawn from the view state
        self.hover = gui.add_markdown("")  # what lies under the mouse on a picture (hover.py)
        self.progress = gui.add_progress_bar(100.0, visible=False)
        self.progress_text = gui.add_markdown("", visible=False)
        self.policy = gui.add_dropdown("Policy", options(v.session.policy_names()),
                                       initial_value=s.policy or NONE)
        self.episode = gui.add_dropdown("Episode", options(v.session.episode_ids()),
                                        initial_value=s.episode or NONE)
        self.frame = gui.add_slider("Frame", min=0, max=1, step=1, initial_value=0)
        self.buttons = gui.add_button_group("Playback", list(BUTTONS))
        self.fps = gui.add_number("Play fps", 10.0, min=0.5, max=60.0, step=0.5)
        self.keys_hint = gui.add_markdown(links.HINT)  # the page's keys (workbench/viewer/links.py)
        self._syncing = False
        self._play_thread: threading.Thread | None = None

        @self.policy.on_update
        def _(_) -> None:
            if self._syncing or self.policy.value == NONE:
                return
            v.switch(policy=self.policy.value)

        @self.episode.on_update
        def _(_) -> None:
            if self._syncing or self.episode.value == NONE:
                return
            v.switch(episode=self.episode.value)

        @self.frame.on_update
        def _(_) -> None:
            if self._syncing:
                return
            v.update_state(frame=int(self.frame.value))
            v.request("frame")

        @self.fps.on_update
        def _(_) -> None:
            v.update_state(fps=float(self.fps.value))

        @self.buttons.on_click
        def _(ev) -> None:
            b = ev.target.value
            n = int(self.frame.max) + 1
            t = int(self.frame.value)
            if b in (PLAY, PAUSE):
                self.toggle_play()
                return
            self.stop_play()
            t = {"|<": 0, "<": max(t - 1, 0), ">": min(t + 1, n - 1), ">|": n - 1}[b]
            self.frame.value = t  # calls the slider callback

    # -- playback --------------------------------------------------------------------------------

    def toggle_play(self) -> None:
        if self.v.state.playing:
            self.stop_play()
            return
        self.v.update_state(playing=True)
        self.v.drawn = []
        self.buttons.options = [PAUSE if b == PLAY else b for b in BUTTONS]
        self._play_thread = threading.Thread(target=self._play, daemon=True, name="viewer-play")
        self._play_thread.start()

    def stop_play(self) -> None:
        was = self.v.state.playing
        self.v.update_state(playing=False)
        self.buttons.options = list(BUTTONS)
        if was:
            self.v.request("frame")  # every panel catches up with the frame playback stopped on

    def _play(self) -> None:
        """Request frame ``f0 + k`` at ``t0 + k / fps`` (the clock, not the drawing, sets the pace)."""
        t0, f0, k, fps = time.monotonic(), int(self.frame.value), 0, 0.0
        while self.v.state.playing and not self.v.closed:
            if self.v.state.fps != fps:  # a new rate starts a new schedule from here
                t0, f0, k, fps = time.monotonic(), int(self.frame.value), 0, max(self.v.state.fps, 0.1)
            k += 1
            rest = t0 + k / fps - time.monotonic()
            if rest > 0:
                time.sleep(rest)
            if not self.v.state.playing:
                break
            n = int(self.frame.max) + 1
            self.frame.value = (f0 + k) % max(n, 1)  # the slider callback requests the frame

    # -- drawing ---------------------------------------------------------------------------------

    def show_progress(self, message: str, fraction: float) -> None:
        busy = fraction < 1.0
        self.progress.value = max(0.0, min(100.0, 100.0 * fraction))
        self.progress.visible = busy
        self.progress_text.content = message
        self.progress_text.visible = busy

    def show_selection(self, v: "PanelContext", st: "ViewState") -> None:
        """The selection label, from the state being drawn (so it never names an old patch)."""
        grid = v.grid(st.policy)
        if st.patch is None or grid is None:
            self.selection.content = "**Selected patch:** none" + (f" ({st.selection_note})" if st.selection_note else "")
            return
        r, c = st.patch
        px = f" at pixel ({st.pixel[0]:.0f}, {st.pixel[1]:.0f})" if st.pixel else ""
        note = f" · {st.selection_note}" if st.selection_note else ""
        self.selection.content = (f"**Selected patch ({r}, {c})**{px} on the {grid[0]}x{grid[1]} grid of "
                                  f"{st.policy}{note}")

    def sync_choices(self, v: "PanelContext", st: "ViewState", *, lists: bool = False) -> None:
        """The Policy and Episode dropdowns show the state being drawn: a switch made elsewhere (the
        Studies panel's Open, a rollout's episode) selects its policy and episode here too. ``lists``:
        their choices are read again (policies or episodes were added)."""
        sess = v.session
        self._syncing = True
        try:
            for dd, names, want in ((self.policy, sess.policy_names, st.policy),
                                    (self.episode, sess.episode_ids, st.episode)):
                want = want or NONE
                if lists or want not in dd.options:
                    dd.options = options(names())
                if dd.value != want:
                    dd.value = want
        finally:
            self._syncing = False

    def update(self, v: "PanelContext", part: str, st: "ViewState") -> None:
        sess = v.session
        self.sync_choices(v, st, lists=part == "lists")
        if part == "patch":
            self.show_selection(v, st)
            return
        self._syncing = True
        try:
            if part == "episode" and st.episode is not None:
                n = sess.frames(st.episode)
                self.frame.max = max(n - 1, 1)
                self.frame.disabled = n <= 1
                self.frame.value = min(st.frame, max(n - 1, 0))
        finally:
            self._syncing = False

    def empty(self, v: "PanelContext") -> None:
        self._syncing = True
        try:
            self.policy.options = options(v.session.policy_names())
            self.episode.options = options(v.session.episode_ids())
        finally:
            self._syncing = False
