"""Images panel: reference RGB with the patch grid (clicked patch and support box drawn), depth with
a colour bar in metres, the wrist view and the right stereo image. Clicking the RGB or the depth
image selects the patch under the click (or places a support-box corner), from any 3-D view."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .. import imaging
from . import relay, saving
from .panel import BLANK, Panel

RGB_LABEL = "Reference RGB + patch grid (click to pick a patch)"
DEPTH_LABEL = "Depth (m) (click to pick a patch)"
SCALE = 2  # the RGB and depth pictures show the image at twice its size

if TYPE_CHECKING:
    from .context import PanelContext
    from .state import ViewState


class ImagesPanel(Panel):
    parts = frozenset({"frame", "patch", "support"})
    during_playback = True

    def __init__(self, v: "PanelContext"):
        gui = v.gui
        self.rgb = gui.add_image(BLANK, label=RGB_LABEL, format="jpeg")
        self.depth = gui.add_image(BLANK, label=DEPTH_LABEL, format="png")
        self._hw: tuple[int, int] | None = None
        v.pickable(RGB_LABEL, lambda p: relay.image_pixel(p.x, p.y, (0, 0), SCALE, self._hw) if self._hw else None)
        v.pickable(DEPTH_LABEL, lambda p: relay.image_pixel(p.x, p.y, (0, 0), SCALE, self._hw) if self._hw else None)
        self.save = gui.add_markdown("")  # the depth map as PNG / SVG with its bar, or CSV (saving.py)
        self.pop = gui.add_button("Pop out the images at full size")
        self.pop.on_click(lambda _: v.popout("Images", [(RGB_LABEL, self.rgb.image), (DEPTH_LABEL, self.depth.image)]))
        self.wrist = gui.add_image(BLANK, label="Wrist view", format="jpeg")
        self.right = gui.add_image(BLANK, label="Right image", format="jpeg")
        self.info = gui.add_markdown("")
        self._ranges: dict[str, tuple[float, float]] = {}

    def update(self, v: "PanelContext", part: str, st: "ViewState") -> None:
        obs = v.obs
        if obs is None:
            return
        grid = v.grid()
        self._hw = obs.rgb.shape[:2]
        rng = self._ranges.get(st.episode)
        if rng is None:  # one colour scale per episode (from its first frame shown)
            rng = self._ranges[st.episode] = imaging.depth_with_colorbar(obs.depth)[1]
        lo, hi = rng
        if v.last_part(part, ("frame", "patch", "support")):
            self.rgb.image = self.rgb_with_grid(obs.rgb, grid, st)
            pic = imaging.upscale(imaging.depth_picture(obs.depth, (lo, hi)), SCALE)
            if grid is not None:
                pic = imaging.patch_grid(pic, grid, scale=1, highlight=st.patch)
            self.depth.image = imaging.with_colorbar(pic, lo, hi, "turbo", "depth (m)")
        if part != "frame":
            return
        self.save.content = saving.markdown(v, "the depth map", "depth", episode=st.episode, frame=st.frame)
        self.wrist.image = imaging.upscale(obs.wrist, max(1, 128 // max(obs.wrist.shape[0], 1)))
        self.right.visible = obs.rgb_right is not None
        if obs.rgb_right is not None:
            self.right.image = obs.rgb_right
        valid = np.isfinite(obs.depth) & (obs.depth > 0)
        cal = "calibrated" if obs.camera is not None else "**uncalibrated** (no point cloud)"
        self.info.content = (f"{obs.rgb.shape[1]}x{obs.rgb.shape[0]} px, {cal}; valid depth "
                             f"{100 * valid.mean():.1f}% ({lo:.3f}-{hi:.3f} m shown); state "
                             f"{np.array2string(np.asarray(obs.state), precision=3)}")

    @staticmethod
    def rgb_with_grid(rgb: np.ndarray, grid: tuple[int, int] | None, st: "ViewState") -> np.ndarray:
        if grid is None:
            return rgb
        box = st.box
        if box is None and st.pending_corner is not None:
            u, v = st.pending_corner
            box = (u - 1, v - 1, u + 1, v + 1)
        return imaging.patch_grid(rgb, grid, scale=SCALE, highlight=st.patch, box=box)

    def empty(self, v: "PanelContext") -> None:
        for h in (self.rgb, self.depth, self.wrist, self.right):
            h.image = BLANK
        self.info.content = self.save.content = ""
