"""Probes panel: counterfactual probes of the current episode / frame.

*Depth edit*: add h mm to the depth of a region of patch cells (``auto``: the target the episode
records) and plot the predicted grasp height against h on the target and on a far-away control
region, with the geometric reference line (a policy that reads metric height); the slopes with
their bootstrap intervals. *Deletion curves*: the action delta as the k most-attended (clicked
patch, chosen block), random or most-salient cells are deleted, depth (solid) and RGB (dashed) on
one plot, and the areas under the curves. Numbers come from the Session (``workbench.diagnostics.probes``).
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING, Any

import numpy as np

from . import plots
from .panel import Panel, md_table

if TYPE_CHECKING:
    from .context import PanelContext
    from .state import ViewState

RANKING_COLOURS = {"attention": "rgb(214,39,40)", "random": "rgb(120,120,120)", "saliency": "rgb(31,119,180)"}


def _num(x: Any) -> float:
    return float("nan") if x is None else float(x)


def depth_edit_figure(d: dict[str, Any]) -> plots.Figure:
    """Readout (mm) against h (mm), mean over frames: target, control, and the geometric line through
    the target's h = 0 value (a policy that reads metric height)."""
    h = np.asarray(d["h_mm"], np.float64)
    y = np.array([_num(v) for v in d["y_mean"]])
    yc = np.array([_num(v) for v in d["y_control_mean"]])
    fig = plots.subplots(1, [], 360, f"Depth edit: predicted {d['readout']} vs h (mean over {len(d['frames'])} frames)",
                         "depth_edit")
    plots.line(fig, 0, h, y, f"target region (slope {_fmt(d['slope'])})", "rgb(214,39,40)", mode="lines+markers")
    plots.line(fig, 0, h, yc, f"control region (slope {_fmt(d['control_slope'])})", "rgb(120,120,120)",
               mode="lines+markers")
    geo = d.get("geometric_slope")
    if geo is not None and 0.0 in d["h_mm"]:
        y0 = y[list(d["h_mm"]).index(0.0)]
        plots.line(fig, 0, h, y0 + float(geo) * h, f"geometric ({_fmt(geo)})", "rgb(44,160,44)", dash="dash")
    plots.axes(fig, 0, x={"title": {"text": "depth edit h (mm, + = farther)"}},
               y={"title": {"text": f"{d['readout']} (mm)"}})
    return fig


def deletion_figure(d: dict[str, Any]) -> plots.Figure:
    """delta(k) against k for every ranking: depth solid, RGB dashed."""
    k = np.asarray(d["k"], np.float64)
    fig = plots.subplots(1, [], 380, "Deletion curves: action delta vs deleted cells (depth solid, RGB dashed)",
                         "deletion")
    for pre, dash, label in (("", "solid", "depth"), ("rgb_", "dash", "RGB")):
        for name, c in d[f"{pre}curves"].items():
            plots.line(fig, 0, k, np.array([_num(v) for v in c]), f"{label} {name}",
                       RANKING_COLOURS.get(name, "rgb(0,0,0)"), dash=dash, mode="lines+markers")
    plots.axes(fig, 0, x={"title": {"text": "k (cells deleted)"}, **plots.int_ticks(int(d["k_max"])),
                                "range": [0.5, int(d["k_max"]) + 0.5]},
               y={"title": {"text": f"RMS action delta ({d['units']})"}, "rangemode": "tozero"})
    return fig


def _fmt(x: Any) -> str:
    return "—" if x is None else f"{x:+.3f}"


def depth_edit_markdown(d: dict[str, Any]) -> str:
    ci, cci = d["slope_ci95"], d["control_slope_ci95"]
    f0 = d["frames"][0]
    reg = f0["region"]
    return (f"**{len(d['frames'])} frames**, readout `{d['readout']}`, region rows {reg['r0']}..{reg['r1']} cols "
            f"{reg['c0']}..{reg['c1']} ({reg.get('source', 'given')})\n\n"
            f"- slope **{_fmt(d['slope'])}** mm/mm (95% CI [{_fmt(ci[0])}, {_fmt(ci[1])}])\n"
            f"- control slope **{_fmt(d['control_slope'])}** mm/mm (95% CI [{_fmt(cci[0])}, {_fmt(cci[1])}])\n"
            f"- geometric slope {_fmt(d['geometric_slope'])} mm/mm")


def deletion_markdown(d: dict[str, Any]) -> str:
    rows = [[label] + [_num(d[f"{pre}auc_{n}"]) for n in ("attention", "random", "saliency")]
            for pre, label in (("", "depth"), ("rgb_", "RGB"))]
    q = d["frames"][0]["query"]
    return (f"query patch ({q[0]}, {q[1]}), block {d['frames'][0]['block']}, k = 1..{d['k_max']}, "
            f"{d['variants']} inputs\n\n" + md_table(["modality", "auc attention", "auc random", "auc saliency"], rows))


class ProbesPanel(Panel):
    parts = frozenset({"episode"})  # results belong to an episode: a new one clears them

    def __init__(self, v: "PanelContext"):
        gui = v.gui
        self.v = v
        self.region = gui.add_text("Depth-edit region (auto or R0,C0,R1,C1)", initial_value="auto")
        self.h = gui.add_text("Depth edits h (mm)", initial_value="-30,-20,-10,0,10,20,30")
        self.run_edit = gui.add_button("Depth edit (this episode)")
        self.edit_md = gui.add_markdown("Press *Depth edit* to probe the current episode.")
        self.edit_plot = v.plots.add("Depth edit: grasp height vs h", aspect=0.6)
        self.block = gui.add_number("Deletion block", 0, min=0, max=16, step=1)
        self.k_max = gui.add_number("Deletion k max", 10, min=1, max=64, step=1)
        self.run_del = gui.add_button("Deletion curves (this frame, clicked patch)")
        self.del_md = gui.add_markdown("Click a patch (or leave the target's centre) and press *Deletion curves*.")
        self.del_plot = v.plots.add("Deletion curves: depth solid, RGB dashed", aspect=0.6)
        self._busy = threading.Lock()

        @self.run_edit.on_click
        def _(_) -> None:
            self._background(self.depth_edit, self.edit_md)

        @self.run_del.on_click
        def _(_) -> None:
            self._background(self.deletion, self.del_md)

    def _background(self, fn: Any, md: Any) -> None:
        def work() -> None:
            if not self._busy.acquire(blocking=False):
                return
            try:
                fn()
            except Exception as e:  # noqa: BLE001 - shown in the panel
                md.content = f"**probe failed:** {e}"
            finally:
                self._busy.release()

        threading.Thread(target=work, daemon=True, name="viewer-probe").start()

    def depth_edit(self) -> None:
        st = self.v.state
        if st.policy is None or st.episode is None:
            self.edit_md.content = "Load a policy and an episode first."
            return
        try:
            h = [float(x) for x in str(self.h.value).replace(";", ",").split(",") if x.strip()]
        except ValueError:
            self.edit_md.content = f"**h must be numbers separated by commas**, got {self.h.value!r}"
            return
        self.edit_md.content = "running the depth edit ..."
        res = self.v.session.depth_edit(st.policy, [st.episode], region=str(self.region.value).strip() or "auto",
                                        h_mm=h)
        d = res.to_dict()
        self.edit_md.content = depth_edit_markdown(d)
        self.v.plots.show(self.edit_plot, depth_edit_figure(d))

    def deletion(self) -> None:
        st = self.v.state
        if st.policy is None or st.episode is None:
            self.del_md.content = "Load a policy and an episode first."
            return
        self.del_md.content = "running the deletion curves ..."
        res = self.v.session.deletion(st.policy, [st.episode], frames=[st.frame], query=st.patch,
                                      block=int(self.block.value), k_max=int(self.k_max.value))
        d = res.to_dict()
        self.del_md.content = deletion_markdown(d)
        self.v.plots.show(self.del_plot, deletion_figure(d))

    def update(self, v: "PanelContext", part: str, st: "ViewState") -> None:
        if not self._busy.locked():
            self.empty(v)
            self.edit_md.content = "Press *Depth edit* to probe the current episode."
            self.del_md.content = "Click a patch (or leave the target's centre) and press *Deletion curves*."

    def empty(self, v: "PanelContext") -> None:
        v.plots.clear(self.edit_plot)
        v.plots.clear(self.del_plot)
