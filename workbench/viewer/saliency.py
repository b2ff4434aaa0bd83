"""Saliency panel: action-response saliency of the StereoPatch tokens (over the RGB image) and of the
wrist tokens (over the wrist view), each map normalised independently, and its timeline over the
episode (computed on request in the background, frame by frame, with progress shown)."""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING

import numpy as np

from workbench.diagnostics.saliency import normalize_map, upsample

from .. import imaging
from . import relay, saving
from .panel import BLANK, Panel, start_saliency_timeline

OVERLAY_LABEL = "Scene-token saliency over RGB (click to pick a patch)"
SAL_UNIT = "saliency / map max"

if TYPE_CHECKING:
    from .context import PanelContext
    from .state import ViewState


class SaliencyPanel(Panel):
    parts = frozenset({"analysis", "frame"})

    def __init__(self, v: "PanelContext"):
        gui = v.gui
        self.v = v
        self.summary = gui.add_markdown("")
        # drawn when the tab is shown (panel.Pictures): the saliency's backward pass runs then too
        self.overlay = v.pictures.add(gui, label=OVERLAY_LABEL, format="png")
        self.save = gui.add_markdown("")  # the map as PNG / SVG with its bar, or CSV (saving.py)
        self.wrist = v.pictures.add(gui, label="Wrist-token saliency over the wrist view", format="png")
        self.alpha = gui.add_slider("Overlay opacity", min=0.0, max=1.0, step=0.05, initial_value=0.6)
        self.pop = gui.add_button("Pop out the saliency maps at full size")
        self.run = gui.add_button("Compute the saliency timeline of this episode")
        self.timeline = v.plots.add("Saliency over the episode", aspect=0.6)
        self._running = False
        self._shown: tuple | None = None
        self._hw: tuple[int, int] | None = None
        # the first map of the stacked overlay is the RGB image at scale 2: clicks on it pick a patch
        v.pickable(OVERLAY_LABEL, lambda p: relay.image_pixel(p.x, p.y, (0, 0), 2, self._hw) if self._hw else None)
        v.on_plot_click("saliency_timeline", lambda p: v.jump(int(round(p.x))))

        @self.pop.on_click
        def _(_) -> None:
            v.popout("Saliency", [(OVERLAY_LABEL, self.overlay.image), ("Wrist-token saliency", self.wrist.image)])

        @self.alpha.on_update
        def _(_) -> None:
            v.request("analysis")

        @self.run.on_click
        def _(_) -> None:
            self.start_timeline()

    def start_timeline(self) -> None:
        def failed(msg: str) -> None:
            self.summary.content = msg

        start_saliency_timeline(self, failed, lambda: self.v.request("frame"), "saliency-timeline")

    def update(self, v: "PanelContext", part: str, st: "ViewState") -> None:
        a, obs = v.analysis, v.obs
        if part == "frame":
            self._timeline(v, st)
            return
        if a is None or obs is None:
            return
        self._hw = tuple(obs.rgb.shape[:2])
        alpha = float(self.alpha.value)

        @functools.cache
        def drawn() -> tuple[np.ndarray, np.ndarray, str]:  # once, for whichever picture is drawn first
            return self.draw(a.saliency, obs, alpha)

        def overlay() -> np.ndarray:
            pic, _, summary = drawn()
            self.summary.content = summary
            return pic

        v.pictures.show(self.overlay, overlay)
        v.pictures.show(self.wrist, lambda: drawn()[1])
        self.save.content = saving.markdown(v, "the saliency map", "saliency", policy=st.policy, episode=st.episode,
                                            frame=st.frame)

    @staticmethod
    def draw(s, obs, alpha: float) -> tuple[np.ndarray, np.ndarray, str]:
        """The overlay over RGB, the wrist picture and the summary line of saliency ``s``."""
        heat = s.overlay(mode="bilinear", normalized=True)  # (G, H, W), each map normalised
        pic = imaging.upscale(imaging.stacked([imaging.overlay(obs.rgb, m, alpha) for m in heat]), 2)
        over = imaging.with_colorbar(pic, 0.0, 1.0, "inferno", SAL_UNIT)
        wm = s.wrist_map()
        wh, ww = obs.wrist.shape[:2]
        if wm.shape[0] > 1:
            w_up = normalize_map(upsample(wm, (wh, ww)))
            pic = imaging.upscale(imaging.overlay(obs.wrist, w_up, alpha), max(1, 160 // max(wh, 1)))
        else:  # the wrist tokens have no square grid: their values as a strip
            w = np.asarray(s.wrist, np.float64)
            pic = imaging.upscale(imaging.colormap(normalize_map(w)[None, :], 0.0, 1.0, "inferno"), 24)
        wrist = imaging.with_colorbar(pic, 0.0, 1.0, "inferno", SAL_UNIT)
        d = s.to_dict(include_maps=False)
        summary = (f"objective 0.5‖A‖² = {d['objective']:.4g} ({d['units']} units); perception "
                   f"total {d['perception_total']:.4g}, wrist total {d['wrist_total']:.4g} "
                   f"(**{100 * d['wrist_fraction']:.1f}% wrist**); peak cell "
                   f"({d['peak_cell'][0]}, {d['peak_cell'][1]}) of {s.grid[0]}x{s.grid[1]}")
        return over, wrist, summary

    def _timeline(self, v: "PanelContext", st: "ViewState") -> None:
        if st.policy is None:
            return
        tl = v.session.cached_timeline(st.policy, st.episode)
        key = (st.policy, st.episode, st.frame, tl is not None)
        if key == self._shown:
            return
        self._shown = key
        if tl is None:
            v.plots.clear(self.timeline, "press *Compute the saliency timeline*")
            return
        v.plots.saliency_timeline(self.timeline, tl, st.frame)

    def empty(self, v: "PanelContext") -> None:
        v.pictures.show(self.overlay, BLANK)
        v.pictures.show(self.wrist, BLANK)
        v.plots.clear(self.timeline)
        self._shown = None
        self.summary.content = self.save.content = ""
