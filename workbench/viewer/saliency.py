"""Saliency panel: action-response saliency of the StereoPatch tokens (over the RGB image) and of the
wrist tokens (over the wrist view), each map normalised independently, and its timeline over the
episode (computed on request in the background, frame by frame, with progress shown)."""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

import numpy as np

from workbench.diagnostics.saliency import normalize_map, upsample

from .. import imaging
from .panel import BLANK, Panel

if TYPE_CHECKING:
    from .app import ClientViewer
    from .state import ViewState


class SaliencyPanel(Panel):
    parts = frozenset({"analysis", "frame"})

    def __init__(self, v: "ClientViewer"):
        gui = v.gui
        self.v = v
        self.summary = gui.add_markdown("")
        self.overlay = gui.add_image(BLANK, label="StereoPatch-token saliency over RGB", format="jpeg")
        self.wrist = gui.add_image(BLANK, label="Wrist-token saliency over the wrist view", format="jpeg")
        self.alpha = gui.add_slider("Overlay opacity", min=0.0, max=1.0, step=0.05, initial_value=0.6)
        self.run = gui.add_button("Compute the saliency timeline of this episode")
        self.timeline = gui.add_image(BLANK, label="Saliency timeline", format="png")
        self._running = False

        @self.alpha.on_update
        def _(_) -> None:
            v.request("analysis")

        @self.run.on_click
        def _(_) -> None:
            self.start_timeline()

    def start_timeline(self) -> None:
        st = self.v.state
        if self._running or st.policy is None or st.episode is None:
            return
        self._running = True
        self.run.disabled = True
        name, eid = st.policy, st.episode

        def work() -> None:
            try:
                self.v.session.saliency_timeline(name, eid)
            except Exception as e:  # noqa: BLE001 - shown in the panel
                self.summary.content = f"**timeline failed:** {e}"
            finally:
                self._running = False
                self.run.disabled = False
                self.v.request("frame")

        threading.Thread(target=work, daemon=True, name="saliency-timeline").start()

    def update(self, v: "ClientViewer", part: str, st: "ViewState") -> None:
        a, obs = v.analysis, v.obs
        if part == "frame":
            self._timeline(v, st)
            return
        if a is None or obs is None:
            return
        s = a.saliency
        H, W = obs.rgb.shape[:2]
        heat = s.overlay(mode="bilinear", normalized=True)  # (G, H, W), each map normalised
        self.overlay.image = imaging.stacked([imaging.overlay(obs.rgb, m, float(self.alpha.value)) for m in heat])
        wm = s.wrist_map()
        wh, ww = obs.wrist.shape[:2]
        if wm.shape[0] > 1:
            w_up = normalize_map(upsample(wm, (wh, ww)))
            self.wrist.image = imaging.upscale(imaging.overlay(obs.wrist, w_up, float(self.alpha.value)),
                                               max(1, 128 // max(wh, 1)))
        else:
            self.wrist.image = imaging.line_plot([("s_i", np.arange(len(s.wrist)), s.wrist)], size=(120, 300),
                                                 title="wrist tokens", xlabel="token")
        d = s.to_dict(include_maps=False)
        self.summary.content = (f"objective 0.5‖A‖² = {d['objective']:.4g} ({d['units']} units); perception "
                                f"total {d['perception_total']:.4g}, wrist total {d['wrist_total']:.4g} "
                                f"(**{100 * d['wrist_fraction']:.1f}% wrist**); peak cell "
                                f"({d['peak_cell'][0]}, {d['peak_cell'][1]}) of {s.grid[0]}x{s.grid[1]}")

    def _timeline(self, v: "ClientViewer", st: "ViewState") -> None:
        if st.policy is None:
            return
        tl = v.session.cached_timeline(st.policy, st.episode)
        if tl is None:
            self.timeline.image = BLANK
            return
        x = np.arange(len(tl["perception_total"]))
        self.timeline.image = imaging.stacked([
            imaging.line_plot([("StereoPatch tokens", x, tl["perception_total"]),
                               ("wrist tokens", x, tl["wrist_total"])],
                               size=(160, 380), title="total saliency per frame", xlabel="frame", vline=st.frame),
            imaging.line_plot([("wrist fraction", x, tl["wrist_fraction"])], size=(130, 380), xlabel="frame",
                              vline=st.frame, ylim=(0.0, 1.0))])

    def empty(self, v: "ClientViewer") -> None:
        self.overlay.image = self.wrist.image = self.timeline.image = BLANK
        self.summary.content = ""
