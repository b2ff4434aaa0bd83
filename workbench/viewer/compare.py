"""Compare panel: a second policy on the same frame, side by side with the primary one: saliency
overlays, attention of the same pixel (each on its own grid), predicted chunks against the
demonstration (also drawn in 3-D, purple)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from stereopatch.geometry import pixel_to_cell
from workbench.diagnostics.swaps import rms

from .. import imaging
from .panel import BLANK, NONE, Panel, md_table

if TYPE_CHECKING:
    from .app import ClientViewer
    from .state import ViewState


class ComparePanel(Panel):
    parts = frozenset({"lists", "compare", "patch"})

    def __init__(self, v: "ClientViewer"):
        gui = v.gui
        self.v = v
        self.sel = gui.add_dropdown("Second policy", [NONE] + v.session.policy_names(), initial_value=NONE)
        self.summary = gui.add_markdown("Pick a second policy to compare on the same frame.")
        self.sal = gui.add_image(BLANK, label="Saliency: primary | second", format="jpeg")
        self.att = gui.add_image(BLANK, label="Attention of the same pixel (block-mean): primary | second",
                                 format="png")
        self.actions = gui.add_image(BLANK, label="Predicted chunks vs demonstration", format="png")
        self.analysis: Any = None

        @self.sel.on_update
        def _(_) -> None:
            v.update_state(compare=None if self.sel.value == NONE else self.sel.value)
            v.request("compare")

    def update(self, v: "ClientViewer", part: str, st: "ViewState") -> None:
        if part == "lists":
            opts = [NONE] + v.session.policy_names()
            if list(self.sel.options) != opts:
                self.sel.options = opts
            return
        if not st.compare or st.policy is None or v.analysis is None or v.obs is None:
            self.analysis = None
            self.sal.image = self.att.image = self.actions.image = BLANK
            self.summary.content = "Pick a second policy to compare on the same frame."
            return
        if part == "compare":
            self.analysis = v.session.analysis(st.compare, st.episode, st.frame)
        a, b = v.analysis, self.analysis
        if b is None:
            return
        obs = v.obs
        if part == "compare":
            self.sal.image = imaging.stacked([imaging.overlay(obs.rgb, x.saliency.overlay()[0].clip(0, 1), 0.6)
                                              for x in (a, b)], axis=1)
            self.actions.image = self._actions(v, st, a, b)
            rows = []
            for name, x in ((st.policy, a), (st.compare, b)):
                d = x.saliency.to_dict(include_maps=False)
                g = x.saliency.grid
                rows.append([name, f"{g[0]}x{g[1]}", d["wrist_fraction"], d["objective"],
                             f"({d['peak_cell'][0]}, {d['peak_cell'][1]})", x.timing.get("total", float("nan"))])
            dA = rms(np.asarray(a.actions_normalized) - np.asarray(b.actions_normalized))
            self.summary.content = (md_table(["policy", "grid", "wrist frac.", "0.5‖A‖²", "peak cell", "ms"], rows) +
                                    f"\n\nRMS difference of the normalised chunks: **{dA:.4g}**")
        self.att.image = self._attention(v, st, a, b)

    def _attention(self, v: "ClientViewer", st: "ViewState", a: Any, b: Any) -> np.ndarray:
        H, W = v.obs.rgb.shape[:2]
        px = st.pixel
        if px is None and a.attention is not None and st.patch is not None:
            g = a.attention.grid
            px = ((st.patch[1] + 0.5) * W / g[1] - 0.5, (st.patch[0] + 0.5) * H / g[0] - 0.5)
        pics = []
        for name, x in ((st.policy, a), (st.compare, b)):
            att = x.attention
            if att is None or px is None:
                pic = np.full((60, 200, 3), 255, np.uint8)
                imaging.text(pic, f"{name}: no attention", (4, 30), 0.38)
            else:
                r, c = pixel_to_cell(px[0], px[1], (H, W), att.grid)
                m = att.maps(int(r), int(c)).mean(1)  # (L, H_p, W_p): head mean per block
                pic = imaging.mosaic(m, [f"{name} b{l}" for l in range(len(m))], cell_px=max(2, 120 // att.grid[1]),
                                     cols=1, marker=(int(r), int(c)))
            pics.append(pic)
        return imaging.stacked(pics, axis=1)

    def _actions(self, v: "ClientViewer", st: "ViewState", a: Any, b: Any) -> np.ndarray:
        ep = v.session.episode(st.episode)
        names = list(ep.manifest.get("action_names") or [])
        demo = ep.array("action", st.frame, st.frame + len(a.actions)) if "action" in ep.keys else None
        plots = []
        for j in range(a.actions.shape[1]):
            series = [(st.policy, np.arange(len(a.actions)), a.actions[:, j]),
                      (st.compare, np.arange(len(b.actions)), b.actions[:, j])]
            if demo is not None and len(demo):
                series.append(("demo", np.arange(len(demo)), demo[:, j]))
            plots.append(imaging.line_plot(series, size=(110, 380), title=names[j] if j < len(names) else f"a{j}",
                                           colors=[(255, 120, 0), (150, 60, 220), (0, 170, 60)]))
        return imaging.stacked(plots)

    def empty(self, v: "ClientViewer") -> None:
        self.sal.image = self.att.image = self.actions.image = BLANK
