"""Images panel: reference RGB with the patch grid (clicked patch and support box drawn), depth with
a colour bar, the wrist view and the right stereo image."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .. import imaging
from .panel import BLANK, Panel

if TYPE_CHECKING:
    from .app import ClientViewer
    from .state import ViewState


class ImagesPanel(Panel):
    parts = frozenset({"frame", "patch", "support"})

    def __init__(self, v: "ClientViewer"):
        gui = v.gui
        self.rgb = gui.add_image(BLANK, label="Reference RGB + patch grid", format="jpeg")
        self.depth = gui.add_image(BLANK, label="Depth (m)", format="png")
        self.wrist = gui.add_image(BLANK, label="Wrist view", format="jpeg")
        self.right = gui.add_image(BLANK, label="Right image", format="jpeg")
        self.info = gui.add_markdown("")
        self._ranges: dict[str, tuple[float, float]] = {}

    def update(self, v: "ClientViewer", part: str, st: "ViewState") -> None:
        obs = v.obs
        if obs is None:
            return
        grid = v.grid()
        if v.last_part(part, ("frame", "patch", "support")):
            self.rgb.image = self.rgb_with_grid(obs.rgb, grid, st)
        if part != "frame":
            return
        rng = self._ranges.get(st.episode)
        d_img, (lo, hi) = imaging.depth_with_colorbar(obs.depth, rng)
        self._ranges.setdefault(st.episode, (lo, hi))  # one colour scale per episode
        self.depth.image = d_img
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
        return imaging.patch_grid(rgb, grid, scale=2, highlight=st.patch, box=box)

    def empty(self, v: "ClientViewer") -> None:
        for h in (self.rgb, self.depth, self.wrist, self.right):
            h.image = BLANK
        self.info.content = ""
