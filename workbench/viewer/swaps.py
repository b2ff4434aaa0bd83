"""Swaps panel: swap the depth or the RGB image of the current frame with a donor frame's (wrist view
and state kept) -> d_depth, d_rgb and their ratio over the first k actions, and plots of the base,
depth-swapped and RGB-swapped chunks; or the automatic stack_extract pairs over all episodes."""

from __future__ import annotations

import math
import threading
from typing import TYPE_CHECKING, Any

import numpy as np

from .. import imaging
from .panel import BLANK, NONE, Panel, md_table, options

if TYPE_CHECKING:
    from .app import ClientViewer
    from .state import ViewState


def chunk_plot(chunks: dict[str, np.ndarray], names: list[str], k: int) -> np.ndarray:
    """One small line chart per action dimension: base / depth-swapped / RGB-swapped chunks."""
    base = chunks["base"]
    H, A = base.shape
    x = np.arange(H)
    plots = []
    for j in range(A):
        series = [("base", x, base[:, j]), ("depth swapped", x, chunks["depth_swapped"][:, j]),
                  ("RGB swapped", x, chunks["rgb_swapped"][:, j])]
        plots.append(imaging.line_plot(series, size=(120, 380), title=names[j] if j < len(names) else f"a{j}",
                                       vline=k - 0.5 if k < H else None,
                                       colors=[(40, 40, 40), (214, 39, 40), (31, 119, 180)],
                                       styles=["solid", "solid", "dashed"]))
    return imaging.stacked(plots)


class SwapsPanel(Panel):
    parts = frozenset({"lists", "episode"})

    def __init__(self, v: "ClientViewer"):
        gui = v.gui
        self.v = v
        eps = v.session.episode_ids()
        self.donor = gui.add_dropdown("Donor episode", options(eps), initial_value=v.state.donor_episode or NONE)
        self.donor_frame = gui.add_slider("Donor frame", min=0, max=1, step=1, initial_value=0)
        self.k = gui.add_number("k (leading actions)", 10, min=1, max=100, step=1)
        self.run = gui.add_button("Swap with the donor frame")
        self.auto = gui.add_button("Automatic pairs (stack_extract, all episodes)")
        self.result = gui.add_markdown("Pick a donor frame and press *Swap*.")
        self.plot = gui.add_image(BLANK, label="Predicted chunks: base / depth-swapped / RGB-swapped", format="png")
        self.auto_md = gui.add_markdown("")
        self._busy = threading.Lock()

        @self.donor.on_update
        def _(_) -> None:
            if self.donor.value == NONE:
                return
            v.update_state(donor_episode=self.donor.value)
            self._donor_range()

        @self.donor_frame.on_update
        def _(_) -> None:
            v.update_state(donor_frame=int(self.donor_frame.value))

        @self.run.on_click
        def _(_) -> None:
            self._background(self.run_swap)

        @self.auto.on_click
        def _(_) -> None:
            self._background(self.run_auto)

    def _donor_range(self) -> None:
        eid = self.v.state.donor_episode
        if eid is None:
            return
        n = self.v.session.frames(eid)
        self.donor_frame.max = max(n - 1, 1)
        self.donor_frame.value = min(int(self.donor_frame.value), max(n - 1, 0))

    def _background(self, fn: Any) -> None:
        def work() -> None:
            if not self._busy.acquire(blocking=False):
                return
            try:
                fn()
            except Exception as e:  # noqa: BLE001 - shown in the panel
                self.result.content = f"**swap failed:** {e}"
            finally:
                self._busy.release()

        threading.Thread(target=work, daemon=True, name="viewer-swap").start()

    def run_swap(self) -> None:
        st = self.v.state
        if st.policy is None or st.episode is None or st.donor_episode is None:
            self.result.content = "Load a policy and episodes first."
            return
        k = int(self.k.value)
        self.result.content = "running the swap ..."
        out = self.v.session.swap(st.policy, (st.episode, st.frame), (st.donor_episode, st.donor_frame), k=k)
        r = out["result"]
        ratio = "undefined (both 0)" if math.isnan(r.ratio) else ("inf" if math.isinf(r.ratio) else f"{r.ratio:.3f}")
        self.result.content = (f"base **{st.episode}@{st.frame}**, donor **{st.donor_episode}@{st.donor_frame}**, "
                               f"first {r.k} actions ({r.units} units):\n\n"
                               f"- d_depth = RMS(A(I, Z') - A(I, Z)) = **{r.d_depth:.4g}**\n"
                               f"- d_rgb = RMS(A(I', Z) - A(I, Z)) = **{r.d_rgb:.4g}**\n"
                               f"- ratio d_depth / d_rgb = **{ratio}**")
        names = list(self.v.session.episode(st.episode).manifest.get("action_names") or [])
        self.plot.image = chunk_plot(out["chunks"], names, r.k)

    def run_auto(self) -> None:
        st = self.v.state
        if st.policy is None:
            self.auto_md.content = "Load a policy first."
            return
        self.auto_md.content = "planning and evaluating the automatic pairs ..."
        out = self.v.session.auto_swaps(st.policy, k=int(self.k.value))
        s = out["summary"]
        d = s.to_dict(include_pairs=True)
        rows = [[p["label"], p["d_depth"], p["d_rgb"], p["ratio"] if p["ratio"] is not None else float("nan")]
                for p in d["results"][:24]]
        ci = d["ratio_ci95"]
        ci_s = f"[{ci[0]:.3f}, {ci[1]:.3f}]" if ci[0] is not None else "—"
        med = f"{d['ratio_median']:.3f}" if d["ratio_median"] is not None else "—"
        self.auto_md.content = (f"**{d['pairs']} automatic pairs**: median d_depth {d['d_depth_median']:.4g}, "
                                f"median d_rgb {d['d_rgb_median']:.4g}, median ratio **{med}** (95% CI {ci_s}, "
                                f"{d['finite_ratios']} finite)\n\n" +
                                md_table(["pair", "d_depth", "d_rgb", "ratio"], rows))

    def update(self, v: "ClientViewer", part: str, st: "ViewState") -> None:
        if part == "lists":
            self.donor.options = options(v.session.episode_ids())
            self.donor.value = st.donor_episode or NONE
        self._donor_range()

    def empty(self, v: "ClientViewer") -> None:
        self.plot.image = BLANK
