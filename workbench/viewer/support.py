"""Support panel: draw a target box with two clicks on the image plane; rho (nominal footprint in
cells), coverage, N_eff (cells above the ring's median + k MAD) on every loaded policy's grid."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .. import imaging
from .panel import BLANK, Panel, md_table

if TYPE_CHECKING:
    from .context import PanelContext
    from .state import ViewState


class SupportPanel(Panel):
    parts = frozenset({"support", "analysis"})

    def __init__(self, v: "PanelContext"):
        gui = v.gui
        self.v = v
        self.draw = gui.add_button("Draw a target box (click two corners on the RGB image)")
        self.clear = gui.add_button("Clear the box")
        self.k = gui.add_number("k (threshold = median + k MAD)", 3.0, min=0.0, max=20.0, step=0.5)
        self.ring = gui.add_number("Ring width (cells)", 1, min=1, max=10, step=1)
        self.msg = gui.add_markdown("No target box yet.")
        self.image = v.pictures.add(gui, label="Saliency response, target cells and hot cells", format="png")
        self.pop = gui.add_button("Pop out the response maps at full size")
        self.pop.on_click(lambda _: v.popout("Support", [("Saliency response, target and hot cells", self.image.image)]))

        @self.draw.on_click
        def _(_) -> None:
            v.update_state(click_mode="support", pending_corner=None)
            self.msg.content = "Click the **first corner** of the target on the RGB image (Images tab or 3-D)."

        @self.clear.on_click
        def _(_) -> None:
            v.update_state(box=None, pending_corner=None, click_mode="attention")
            v.request("support")

        for h in (self.k, self.ring):
            h.on_update(lambda _: v.request("support"))

    def on_pixel(self, px: tuple[float, float]) -> None:
        st = self.v.state
        if st.pending_corner is None:
            self.v.update_state(pending_corner=px)
            self.msg.content = f"First corner at ({px[0]:.0f}, {px[1]:.0f}); click the **opposite corner**."
            self.v.request("support")
            return
        (u0, v0), (u1, v1) = st.pending_corner, px
        # the box of the pixels between the two clicked pixels, inclusive (edge coordinates)
        a0, a1 = sorted((round(u0), round(u1)))
        b0, b1 = sorted((round(v0), round(v1)))
        self.v.update_state(box=(a0 - 0.5, b0 - 0.5, a1 + 0.5, b1 + 0.5), pending_corner=None, click_mode="attention")
        self.v.request("support")

    def update(self, v: "PanelContext", part: str, st: "ViewState") -> None:
        if st.box is None:
            if st.click_mode != "support":
                self.msg.content = "No target box yet."
            v.pictures.show(self.image, BLANK)
            return
        if part == "analysis" and v.analysis is None:
            return
        obs, k, ring = v.obs, float(self.k.value), int(self.ring.value)
        # computed and drawn when the tab is shown (the saliency of every policy's frame analysis)
        v.pictures.show(self.image, lambda: self.compute(v, st, obs, k, ring))

    def compute(self, v: "PanelContext", st: "ViewState", obs, k: float, ring: int) -> np.ndarray:
        """The numbers (into the panel's table) and the picture of the box of ``st`` on frame ``obs``."""
        names = [n for n in v.session.policy_names()
                 if v.session.policy_entry(n).info.get("state_dim") == len(obs.state)]
        results = v.session.support(names, st.episode, st.frame, st.box, k=k, ring=ring)
        rows = [[r.label, f"{r.footprint.grid[0]}x{r.footprint.grid[1]}", r.footprint.rho,
                 int(r.footprint.cells.sum()), r.n_eff, r.threshold, r.n_hot_ring] for r in results]
        u0, v0, u1, v1 = st.box
        self.msg.content = (f"box ({u0:.1f}, {v0:.1f}) - ({u1:.1f}, {v1:.1f}) px, k = {k}, ring = "
                            f"{ring}\n\n" +
                            md_table(["policy", "grid", "rho", "covered", "N_eff", "threshold", "hot in ring"], rows))
        pics = []
        for r in results:
            resp = r.response / max(float(r.response.max()), 1e-12)
            cell = max(2, 520 // r.response.shape[1])
            img = imaging.upscale(imaging.colormap(resp, 0.0, 1.0, "inferno"), cell)
            for (rr, cc) in zip(*np.nonzero(r.footprint.cells)):
                img[rr * cell:(rr + 1) * cell, cc * cell] = (0, 255, 255)
                img[rr * cell, cc * cell:(cc + 1) * cell] = (0, 255, 255)
            for (rr, cc) in zip(*np.nonzero(r.hot & r.footprint.cells)):
                img[rr * cell + cell // 2 - 1:rr * cell + cell // 2 + 1, cc * cell + 1:(cc + 1) * cell - 1] = (0, 255, 0)
            fs = imaging.font_scale(imaging.TITLE_PX)
            lab = np.full((imaging.line_height(fs) + 2, img.shape[1], 3), 255, np.uint8)
            imaging.text(lab, imaging.fit_text(f"{r.label}: N_eff {r.n_eff}, rho {r.footprint.rho:.2f}",
                                               img.shape[1] - 4, fs), (2, lab.shape[0] - 6), fs)
            pics.append(imaging.with_colorbar(np.concatenate([lab, img], 0), 0.0, 1.0, "inferno",
                                              "response / max"))
        return imaging.stacked(pics)

    def empty(self, v: "PanelContext") -> None:
        v.pictures.show(self.image, BLANK)
