"""Swaps panel: swap the depth or the RGB image of the current frame with a donor frame's (wrist view
and state kept) -> d_depth, d_rgb and their ratio over the first k actions, and plots of the base,
depth-swapped and RGB-swapped chunks; or the automatic pairs of the open episode's task over that task's
episodes (``workbench/diagnostics/pairing.plan_pairs``: stack_extract stacks of different heights at
one location, pick_place each episode with the next)."""

from __future__ import annotations

import math
import threading
from typing import TYPE_CHECKING, Any

from .panel import NONE, Panel, id_prefix, md_table, options

if TYPE_CHECKING:
    from .context import PanelContext
    from .state import ViewState


UNITS = {"robot units (m; gripper 0 open .. 1 closed)": "raw", "normalised (per-dimension mean/std)": "normalized"}
COLORS = {"base": "rgb(40,40,40)", "depth swapped": "rgb(214,39,40)", "RGB swapped": "rgb(31,119,180)"}
AUTO_LABEL = "Automatic pairs (the open episode's task, its episodes)"


def auto_label(task: str | None) -> str:
    """The automatic-pairs button's label for an open episode of ``task``."""
    return f"Automatic pairs ({task}, all {task} episodes)" if task else AUTO_LABEL


def episode_task(session: Any, eid: str | None) -> str | None:
    """The task episode ``eid`` was recorded on (the first word of its manifest's task), or None."""
    if eid is None:
        return None
    try:
        words = str((session.episode(eid).manifest or {}).get("task") or "").split()
    except Exception:  # noqa: BLE001 - an unreadable episode has no task to pair by
        return None
    return words[0] if words else None


class SwapsPanel(Panel):
    parts = frozenset({"lists", "episode"})

    def __init__(self, v: "PanelContext"):
        gui = v.gui
        self.v = v
        eps = v.session.episode_ids()
        self.donor = gui.add_dropdown("Donor episode", options(eps), initial_value=v.state.donor_episode or NONE)
        self.donor_frame = gui.add_slider("Donor frame", min=0, max=1, step=1, initial_value=0)
        self.k = gui.add_number("k (leading actions)", 10, min=1, max=100, step=1)
        self.units = gui.add_dropdown("Units", list(UNITS), initial_value=list(UNITS)[0])
        self.run = gui.add_button("Swap with the donor frame")
        self.auto = gui.add_button(AUTO_LABEL)
        self.result = gui.add_markdown("Pick a donor frame and press *Swap*.")
        self.plot = v.plots.add("Predicted chunks: base / depth-swapped / RGB-swapped", aspect=1.0)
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
        units = UNITS[self.units.value]
        self.result.content = "running the swap ..."
        out = self.v.session.swap(st.policy, (st.episode, st.frame), (st.donor_episode, st.donor_frame), k=k,
                                  units=units)
        r = out["result"]
        uname = "robot units (m and gripper command mixed; RMS over all dimensions)" if units == "raw" else \
            "normalised units (each dimension by its training mean/std)"
        ratio = "undefined (both 0)" if math.isnan(r.ratio) else ("inf" if math.isinf(r.ratio) else f"{r.ratio:.3f}")
        self.result.content = (f"base **{st.episode}@{st.frame}**, donor **{st.donor_episode}@{st.donor_frame}**, "
                               f"first {r.k} actions, {uname}:\n\n"
                               f"- d_depth = RMS(A(I, Z') - A(I, Z)) = **{r.d_depth:.4g}**\n"
                               f"- d_rgb = RMS(A(I', Z) - A(I, Z)) = **{r.d_rgb:.4g}**\n"
                               f"- ratio d_depth / d_rgb = **{ratio}**")
        ep = self.v.session.episode(st.episode)
        names = list(ep.manifest.get("action_names") or [])
        norm = units == "normalized"
        ch = out["chunks_normalized" if norm else "chunks"]
        curves = {"base": ch["base"], "depth swapped": ch["depth_swapped"], "RGB swapped": ch["rgb_swapped"]}
        context = None if norm or "action" not in ep.keys else ep.array("action")  # the episode's range
        self.v.plots.chunks(self.plot, f"Swap at frame {st.frame}: predicted chunks (shaded: the first {r.k})",
                            "swap_chunks", curves, COLORS, names, "normalized" if norm else "robot", context=context,
                            k=r.k, dashes={"RGB swapped": "dash"})

    def run_auto(self) -> None:
        st = self.v.state
        if st.policy is None:
            self.auto_md.content = "Load a policy first."
            return
        task = episode_task(self.v.session, st.episode)
        if task is None:
            self.auto_md.content = "Open an episode first: the automatic pairs are those of its task."
            return
        self.auto_md.content = f"planning and evaluating the automatic {task} pairs ..."
        out = self.v.session.auto_swaps(st.policy, k=int(self.k.value), task=task)
        s = out["summary"]
        d = s.to_dict(include_pairs=True)
        pre = id_prefix(self.v.session.episode_ids())
        rows = [[p["label"].replace(pre, "") if pre else p["label"], p["d_depth"], p["d_rgb"],
                 p["ratio"] if p["ratio"] is not None else float("nan")] for p in d["results"][:24]]
        ci = d["ratio_ci95"]
        ci_s = f"[{ci[0]:.3f}, {ci[1]:.3f}]" if ci[0] is not None else "—"
        med = f"{d['ratio_median']:.3f}" if d["ratio_median"] is not None else "—"
        self.auto_md.content = (f"**{d['pairs']} automatic pairs** of {task} episodes (normalised units): median d_depth {d['d_depth_median']:.4g}, "
                                f"median d_rgb {d['d_rgb_median']:.4g}, median ratio **{med}** (95% CI {ci_s}, "
                                f"{d['finite_ratios']} finite)" + (f"; episodes of `{pre}`" if pre else "") + "\n\n" +
                                md_table(["pair", "d_depth", "d_rgb", "ratio"], rows))

    def update(self, v: "PanelContext", part: str, st: "ViewState") -> None:
        if part == "lists":
            self.donor.options = options(v.session.episode_ids())
            self.donor.value = st.donor_episode or NONE
        self.auto.label = auto_label(episode_task(v.session, st.episode))
        self._donor_range()

    def empty(self, v: "PanelContext") -> None:
        v.plots.clear(self.plot)
