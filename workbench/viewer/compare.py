"""Compare panel: a second policy on the same frame, side by side with the primary one: saliency
overlays, attention of the same pixel (each on its own grid), predicted chunks against the
demonstration (also drawn in 3-D, purple)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from stereopatch.core.geometry import pixel_to_cell
from workbench.diagnostics.swaps import rms

from .. import imaging
from .panel import BLANK, NONE, Panel, md_table

if TYPE_CHECKING:
    from .context import PanelContext
    from .state import ViewState


class ComparePanel(Panel):
    parts = frozenset({"lists", "compare", "patch"})

    def __init__(self, v: "PanelContext"):
        gui = v.gui
        self.v = v
        self.sel = gui.add_dropdown("Second policy", [NONE] + v.session.policy_names(), initial_value=NONE)
        self.summary = gui.add_markdown("Pick a second policy to compare on the same frame.")
        self.sal = v.pictures.add(gui, label="Saliency: primary | second", format="png")  # drawn when shown
        self.att = v.pictures.add(gui, label="Attention of the same pixel (block-mean): primary | second",
                                  format="png")
        self.actions = v.plots.add("Predicted chunks vs demonstration", aspect=1.0)
        self.analysis: Any = None

        @self.sel.on_update
        def _(_) -> None:
            v.update_state(compare=None if self.sel.value == NONE else self.sel.value)
            v.request("compare")

    def update(self, v: "PanelContext", part: str, st: "ViewState") -> None:
        if part == "lists":
            opts = [NONE] + v.session.policy_names()
            if list(self.sel.options) != opts:
                self.sel.options = opts
            return
        if not st.compare or st.policy is None or v.analysis is None or v.obs is None:
            self.analysis = None
            v.pictures.show(self.sal, BLANK)
            v.pictures.show(self.att, BLANK)
            v.plots.clear(self.actions, "pick a second policy")
            self.summary.content = "Pick a second policy to compare on the same frame."
            return
        if part == "compare":
            self.analysis = v.session.analysis(st.compare, st.episode, st.frame)
        a, b = v.analysis, self.analysis
        if b is None:
            return
        obs = v.obs
        if part == "compare":
            maps = [x.saliency.overlay()[0].clip(0, 1) for x in (a, b)]
            v.pictures.show(self.sal, lambda: imaging.with_colorbar(
                imaging.stacked([imaging.overlay(obs.rgb, m, 0.6) for m in maps], axis=1, pad=8),
                0.0, 1.0, "inferno", "saliency / map max"))
            self._actions(v, st, a, b)
            rows = []
            for name, x in ((st.policy, a), (st.compare, b)):
                d = x.saliency.to_dict(include_maps=False)
                g = x.saliency.grid
                rows.append([name, f"{g[0]}x{g[1]}", d["wrist_fraction"], d["objective"],
                             f"({d['peak_cell'][0]}, {d['peak_cell'][1]})", x.timing.get("total", float("nan"))])
            dA = rms(np.asarray(a.actions_normalized) - np.asarray(b.actions_normalized))
            self.summary.content = (md_table(["policy", "grid", "wrist frac.", "0.5‖A‖²", "peak cell", "ms"], rows) +
                                    f"\n\nRMS difference of the normalised chunks: **{dA:.4g}**")
        v.pictures.show(self.att, lambda: self._attention(obs, st, a, b))

    def _attention(self, obs: Any, st: "ViewState", a: Any, b: Any) -> np.ndarray:
        H, W = obs.rgb.shape[:2]
        px = st.pixel
        if px is None and a.attention is not None and st.patch is not None:
            g = a.attention.grid
            px = ((st.patch[1] + 0.5) * W / g[1] - 0.5, (st.patch[0] + 0.5) * H / g[0] - 0.5)
        from .attention import ATT_UNIT, scale_range

        found = []
        for name, x in ((st.policy, a), (st.compare, b)):
            att = x.attention
            if att is None or px is None:
                found.append((name, None, None))
            else:
                r, c = pixel_to_cell(px[0], px[1], (H, W), att.grid)
                found.append((name, att.maps(int(r), int(c)).mean(1), (int(r), int(c))))  # (L, H_p, W_p)
        vr = scale_range(st.scale, [m for _, m, _ in found if m is not None])  # shared: one scale for both
        pics = []
        for name, m, cell in found:
            if m is None:
                pic = np.full((60, 200, 3), 255, np.uint8)
                imaging.text(pic, f"{name}: no attention", (4, 30), 0.4)
            else:
                pic = imaging.mosaic(m, [f"{name} block {l}" for l in range(len(m))], cols=1, marker=cell,
                                     cell_px=max(2, 260 // m.shape[2]), unit=ATT_UNIT, vrange=vr)
            pics.append(pic)
        return imaging.stacked(pics, axis=1, pad=10)

    def _actions(self, v: "PanelContext", st: "ViewState", a: Any, b: Any) -> None:
        ep = v.session.episode(st.episode)
        names = list(ep.manifest.get("action_names") or [])
        full = ep.array("action") if "action" in ep.keys else None
        demo = full[st.frame:st.frame + len(a.actions)] if full is not None else None
        curves = {st.policy: a.actions, st.compare: b.actions}
        colors = {st.policy: "rgb(255,120,0)", st.compare: "rgb(150,60,220)", "demonstrated": "rgb(0,150,60)"}
        if demo is not None and len(demo):
            curves["demonstrated"] = demo
        v.plots.chunks(self.actions, f"Predicted chunks at frame {st.frame} vs demonstration", "compare_chunks",
                       curves, colors, names, "robot", context=full)

    def empty(self, v: "PanelContext") -> None:
        v.pictures.show(self.sal, BLANK)
        v.pictures.show(self.att, BLANK)
        v.plots.clear(self.actions)
