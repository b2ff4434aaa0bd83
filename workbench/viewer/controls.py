"""Episode and frame selection, play/pause/step, the primary policy, the status line and progress."""

from __future__ import annotations

import threading
import time
from typing import TYPE_CHECKING

from .panel import NONE, Panel, options

if TYPE_CHECKING:
    from .app import ClientViewer
    from .state import ViewState


class ControlsPanel(Panel):
    parts = frozenset({"lists", "episode"})

    def __init__(self, v: "ClientViewer"):
        gui, s = v.gui, v.state
        self.v = v
        self.status = gui.add_markdown("starting ...")
        self.progress = gui.add_progress_bar(100.0, visible=False)
        self.progress_text = gui.add_markdown("", visible=False)
        self.policy = gui.add_dropdown("Policy", options(v.session.policy_names()),
                                       initial_value=s.policy or NONE)
        self.episode = gui.add_dropdown("Episode", options(v.session.episode_ids()),
                                        initial_value=s.episode or NONE)
        self.frame = gui.add_slider("Frame", min=0, max=1, step=1, initial_value=0)
        self.buttons = gui.add_button_group("Playback", ["|<", "<", "play", ">", ">|"])
        self.fps = gui.add_number("Play fps", 10.0, min=0.5, max=60.0, step=0.5)
        self._syncing = False
        self._play_thread: threading.Thread | None = None

        @self.policy.on_update
        def _(_) -> None:
            if self._syncing or self.policy.value == NONE:
                return
            v.update_state(policy=self.policy.value, patch=None)
            v.request("analysis", "patch", "compare", "support")

        @self.episode.on_update
        def _(_) -> None:
            if self._syncing or self.episode.value == NONE:
                return
            v.update_state(episode=self.episode.value, frame=0, box=None, pending_corner=None)
            v.request("episode")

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
            if b == "play":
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
        self._play_thread = threading.Thread(target=self._play, daemon=True, name="viewer-play")
        self._play_thread.start()

    def stop_play(self) -> None:
        self.v.update_state(playing=False)

    def _play(self) -> None:
        """Advance one frame after each fully drawn frame, at most ``fps`` frames per second."""
        while self.v.state.playing and not self.v._closed:
            t0 = time.monotonic()
            n = int(self.frame.max) + 1
            nxt = (int(self.frame.value) + 1) % max(n, 1)
            self.frame.value = nxt
            self.v.wait_ready(nxt, timeout=30.0)
            rest = 1.0 / max(self.v.state.fps, 0.1) - (time.monotonic() - t0)
            if rest > 0:
                time.sleep(rest)

    # -- drawing ---------------------------------------------------------------------------------

    def show_progress(self, message: str, fraction: float) -> None:
        busy = fraction < 1.0
        self.progress.value = max(0.0, min(100.0, 100.0 * fraction))
        self.progress.visible = busy
        self.progress_text.content = message
        self.progress_text.visible = busy

    def update(self, v: "ClientViewer", part: str, st: "ViewState") -> None:
        sess = v.session
        self._syncing = True
        try:
            if part == "lists":
                self.policy.options = options(sess.policy_names())
                self.policy.value = st.policy or NONE
                self.episode.options = options(sess.episode_ids())
                self.episode.value = st.episode or NONE
            if part == "episode" and st.episode is not None:
                n = sess.frames(st.episode)
                self.frame.max = max(n - 1, 1)
                self.frame.disabled = n <= 1
                self.frame.value = min(st.frame, max(n - 1, 0))
        finally:
            self._syncing = False

    def empty(self, v: "ClientViewer") -> None:
        self._syncing = True
        try:
            self.policy.options = options(v.session.policy_names())
            self.episode.options = options(v.session.episode_ids())
        finally:
            self._syncing = False
