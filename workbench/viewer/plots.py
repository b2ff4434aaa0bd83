"""Plots of the viewer as plotly figures (viser's ``add_plotly``): axis titles with units, integer
ticks on action steps and frames, legends above the plot area (outside the data), and one y-range
for the curves being compared (a dimension's range over the whole demonstration, so a 5 mm
difference looks like 5 mm and not like the whole axis).

The figures' ``layout.meta`` names the plot; the browser's click relay sends ``plot:<meta>`` with
the clicked x (a frame) so that timelines can jump to the frame clicked (``ClientViewer.on_pick``).
The figures are plain plotly JSON (:class:`Figure`); viser sends plotly.js itself (the ``plotly``
package must be installed).
"""

from __future__ import annotations

import json
import math
import threading
from typing import Any, Callable, Sequence

import numpy as np

PRED, DEMO, COMP = "rgb(255,120,0)", "rgb(0,150,60)", "rgb(150,60,220)"
SERIES = ["rgb(40,40,40)", "rgb(214,39,40)", "rgb(31,119,180)", "rgb(44,160,44)", "rgb(148,103,189)"]
# the toolbar holds one button: save the plot as a picture (PNG; the SVG beside it is the relay's, relay.py)
CONFIG = {"displayModeBar": True, "modeBarButtons": [["toImage"]], "displaylogo": False, "scrollZoom": False,
          "toImageButtonOptions": {"format": "png", "scale": 2}}


class Figure(dict):
    """A plotly figure as plain JSON data (``{"data": [...], "layout": {...}}``). Building figures
    through plotly's validated objects costs about half a second each on a small CPU; this is what
    viser sends anyway (it only calls ``to_json``)."""

    def to_json(self) -> str:
        return json.dumps(self, allow_nan=False, separators=(",", ":"))

    @property
    def height(self) -> int:
        return int(self["layout"].get("height", 300))


def _num(x: Any) -> Any:
    """Numbers (arrays too) as JSON values; non-finite -> null (a gap in a curve)."""
    a = np.asarray(x, np.float64)
    if a.ndim == 0:
        v = float(a)
        return v if math.isfinite(v) else None
    return [float(v) if math.isfinite(v) else None for v in a.ravel()]


def _ax(i: int) -> str:
    return "" if i == 0 else str(i + 1)


def subplots(rows: int, titles: Sequence[str], height: int, title: str, meta: str, gap_px: int = 34) -> Figure:
    """``rows`` subplots stacked on one shared x axis (tick labels on the bottom one), each titled;
    the figure title on the first line and the legend on the second, above the plot area."""
    t, b = 92, 56
    plot_h = max(height - t - b, 40)
    gap = min(gap_px / plot_h, 0.3 / max(rows - 1, 1)) if rows > 1 else 0.0
    each = (1.0 - gap * (rows - 1)) / rows
    layout: dict[str, Any] = {
        "height": height, "meta": meta, "template": "plotly_white", "hovermode": "closest", "clickmode": "event",
        "font": {"size": 13}, "margin": {"l": 78, "r": 16, "t": t, "b": b},
        "title": {"text": title, "x": 0.01, "xref": "container", "y": 1 - 6 / height, "yref": "container",
                  "yanchor": "top", "font": {"size": 14}},
        "legend": {"orientation": "h", "x": 0.0, "xref": "container", "y": 1 - 30 / height, "yref": "container",
                   "yanchor": "top", "font": {"size": 12}},
        "annotations": [], "shapes": [], "plot_bgcolor": "white"}
    for i in range(rows):
        top = 1.0 - i * (each + gap)
        a = _ax(i)
        layout[f"yaxis{a}"] = {"domain": [max(top - each, 0.0), top], "anchor": f"x{a}", "zeroline": False,
                               "gridcolor": "rgb(230,230,230)", "automargin": True}
        layout[f"xaxis{a}"] = {"anchor": f"y{a}", "showticklabels": i == rows - 1, "gridcolor": "rgb(235,235,235)",
                               **({"matches": "x"} if i else {})}
        if i < len(titles):
            layout["annotations"].append({"text": titles[i], "x": 0.0, "xref": "paper", "y": top, "yref": "paper",
                                          "xanchor": "left", "yanchor": "bottom", "showarrow": False,
                                          "font": {"size": 12}})
    return Figure(data=[], layout=layout)


def line(fig: Figure, row: int, x: Any, y: Any, name: str, color: str | None, *, mode: str = "lines",
         dash: str = "solid", legend: bool = True, group: str | None = None, size: int = 5) -> None:
    a = _ax(row)
    tr: dict[str, Any] = {"type": "scatter", "x": _num(x), "y": _num(y), "name": name, "mode": mode,
                          "xaxis": f"x{a}", "yaxis": f"y{a}", "showlegend": legend, "legendgroup": group or name,
                          "line": {"color": color, "dash": dash, "width": 2}, "marker": {"color": color, "size": size}}
    fig["data"].append(tr)


def axes(fig: Figure, row: int, *, x: dict | None = None, y: dict | None = None) -> None:
    a = _ax(row)
    fig["layout"][f"xaxis{a}"].update(x or {})
    fig["layout"][f"yaxis{a}"].update(y or {})


def vline(fig: Figure, x: float, color: str, width: int = 1, dash: str = "solid", label: str = "") -> None:
    fig["layout"]["shapes"].append({"type": "line", "x0": float(x), "x1": float(x), "xref": "x", "y0": 0, "y1": 1,
                                    "yref": "paper", "line": {"color": color, "width": width, "dash": dash}})
    if label:
        fig["layout"]["annotations"].append({"text": label, "x": float(x), "xref": "x", "y": 1.0, "yref": "paper",
                                              "yanchor": "bottom", "showarrow": False, "font": {"size": 11}})


def shade(fig: Figure, row: int, x0: float, x1: float) -> None:
    a = _ax(row)
    fig["layout"]["shapes"].append({"type": "rect", "x0": x0, "x1": x1, "xref": f"x{a}", "y0": 0, "y1": 1,
                                    "yref": f"y{a} domain", "fillcolor": "rgba(0,0,0,0.06)", "line": {"width": 0}})


def unit_of(name: str, units: str) -> str:
    """The unit of an action dimension ``name`` in ``units`` ("robot" | "normalized")."""
    if units != "robot":
        return "normalised"
    return "0 open .. 1 closed" if name.lower() in ("gripper", "grip") else "m"


def shared_range(arrays: Sequence[Any], floor: Sequence[Any] = ()) -> list[float] | None:
    """One y-range over ``arrays`` and the context ``floor`` arrays (padded 6 %); None if empty."""
    vals = [np.asarray(a, np.float64).ravel() for a in (*arrays, *floor) if a is not None and np.size(a)]
    if not vals:
        return None
    v = np.concatenate(vals)
    v = v[np.isfinite(v)]
    if not v.size:
        return None
    lo, hi = float(v.min()), float(v.max())
    pad = 0.06 * (hi - lo) if hi > lo else max(abs(hi) * 0.1, 1e-3)
    return [lo - pad, hi + pad]


def metre_ranges(ranges: list[list[float] | None], units: list[str]) -> list[list[float] | None]:
    """The y-ranges of the dimensions in metres widened to one common span (centred on their own
    data): x, y and z are drawn at the same scale, so millimetres look like millimetres."""
    spans = [r[1] - r[0] for r, u in zip(ranges, units) if r is not None and u == "m"]
    if not spans:
        return ranges
    span = max(spans)
    out = []
    for r, u in zip(ranges, units):
        if r is None or u != "m":
            out.append(r)
        else:
            c = 0.5 * (r[0] + r[1])
            out.append([c - span / 2, c + span / 2])
    return out


def int_ticks(n: int) -> dict:
    """Integer ticks on a 0..n-1 axis of steps or frames (at most ~15 of them)."""
    return {"dtick": max(1, int(math.ceil(n / 15))), "tickformat": "d", "range": [-0.5, n - 0.5]}


def empty(title: str, meta: str = "", note: str = "nothing to show yet", height: int = 200) -> Figure:
    fig = subplots(1, [], height, title, meta)
    axes(fig, 0, x={"visible": False}, y={"visible": False})
    fig["layout"]["annotations"].append({"text": note, "x": 0.5, "y": 0.5, "xref": "paper", "yref": "paper",
                                          "showarrow": False, "font": {"size": 14}})
    return fig


def chunk_figure(title: str, meta: str, curves: dict[str, Any], colors: dict[str, str], names: list[str],
                 units: str, context: Any = None, k: int | None = None, dashes: dict[str, str] | None = None) -> Figure:
    """One subplot per action dimension of chunks ``curves = {label: (H, A)}`` against the action step
    (integer ticks); the compared curves share each dimension's y-range, widened to the ``context``
    (e.g. the episode's demonstrated actions ``(T, A)``). ``k`` shades the leading actions that count."""
    cs = {lab: np.asarray(c, np.float64) for lab, c in curves.items()}
    A = max(c.shape[1] for c in cs.values())
    H = max(c.shape[0] for c in cs.values())
    labels = [names[j] if j < len(names) else f"a{j}" for j in range(A)]
    fig = subplots(A, [f"{n} ({unit_of(n, units)})" for n in labels], 130 + 140 * A, title, meta)
    ctx = None if context is None else np.asarray(context, np.float64)
    yrs = []
    for j in range(A):
        for lab, c in cs.items():
            if j < c.shape[1]:
                line(fig, j, np.arange(len(c)), c[:, j], lab, colors.get(lab), mode="lines+markers",
                     dash=(dashes or {}).get(lab, "solid"), legend=j == 0)
        yrs.append(shared_range([c[:, j] for c in cs.values() if j < c.shape[1]],
                                [ctx[:, j]] if ctx is not None and j < ctx.shape[1] else []))
    yrs = metre_ranges(yrs, [unit_of(n, units) for n in labels])
    for j in range(A):
        axes(fig, j, x=int_ticks(H), y={"range": yrs[j], "title": {"text": unit_of(labels[j], units)}})
        if k is not None and k < H:
            shade(fig, j, -0.5, k - 0.5)
    axes(fig, A - 1, x={"title": {"text": "action step in the chunk"}})
    return fig


def bias_tables(b_row: Any, b_col: Any) -> Figure:
    """The learned relative-bias tables ``b_row[dy]`` and ``b_col[dx]`` of every block."""
    fig = subplots(2, ["b_row[dy] (bias logit by row offset)", "b_col[dx] (bias logit by column offset)"], 470,
                   "Relative-bias tables", "bias_tables", gap_px=70)
    for i, tab in enumerate((np.asarray(b_row), np.asarray(b_col))):
        n = (tab.shape[1] + 1) // 2
        x = np.arange(-(n - 1), n)
        for l in range(tab.shape[0]):
            line(fig, i, x, tab[l], f"block {l}", SERIES[(l + 2) % len(SERIES)], mode="lines+markers",
                 legend=i == 0, group=f"b{l}")
        axes(fig, i, x={"title": {"text": "row offset dy (cells)" if i == 0 else "column offset dx (cells)"},
                        "dtick": max(1, n // 6), "tickformat": "d", "showticklabels": True, "matches": None},
             y={"title": {"text": "bias (logit)"}})
    return fig


def saliency_timeline(tl: dict[str, Any], frame: int) -> Figure:
    n = len(tl["perception_total"])
    x = np.arange(n)
    fig = subplots(2, ["total saliency per frame (sum of |dJ/dtoken|)", "wrist fraction of the saliency (0..1)"], 440,
                   "Saliency over the episode (click a frame to go there)", "saliency_timeline")
    line(fig, 0, x, tl["perception_total"], "StereoPatch tokens", SERIES[2], mode="lines+markers")
    line(fig, 0, x, tl["wrist_total"], "wrist tokens", SERIES[1], mode="lines+markers")
    line(fig, 1, x, tl["wrist_fraction"], "wrist fraction", SERIES[0], mode="lines+markers", legend=False)
    axes(fig, 0, x=int_ticks(n), y={"title": {"text": "saliency"}})
    axes(fig, 1, x={**int_ticks(n), "title": {"text": "frame"}}, y={"title": {"text": "fraction"}, "range": [0, 1]})
    vline(fig, frame, "magenta", 2)
    return fig


def episode_timeline(frames: int, names: list[str], demo: Any, pred: Any, metrics: dict[str, Any],
                     milestones: dict[str, int], frame: int, units: str = "robot", policy: str = "") -> Figure:
    """Predicted (first action of each frame's chunk) vs demonstrated actions per dimension and the
    per-frame metrics (``{title (unit): y}``, or ``{title: {series: y}}`` for several series on one
    row), on one frame axis; milestones as dotted lines, the current frame in magenta."""
    demo = None if demo is None else np.asarray(demo, np.float64)
    pred = None if pred is None else np.asarray(pred, np.float64)
    A = demo.shape[1] if demo is not None else (pred.shape[1] if pred is not None else 0)
    rows = max(A + len(metrics), 1)
    labels = [names[j] if j < len(names) else f"a{j}" for j in range(A)]
    titles = [f"action {n} ({unit_of(n, units)})" for n in labels] + list(metrics)
    fig = subplots(rows, titles, 110 + 118 * rows, "Episode timeline (click a frame to go there)", "timeline")
    x = np.arange(frames)
    yrs = []
    for j in range(A):
        if demo is not None:
            line(fig, j, x, demo[:, j], "demonstrated", DEMO, legend=j == 0, group="demo")
        if pred is not None:
            line(fig, j, x, pred[:, j], f"predicted by {policy} (first action of each chunk)", PRED, mode="markers",
                 legend=j == 0, group="pred", size=6)
        yrs.append(shared_range([demo[:, j]] if demo is not None else [], [pred[:, j]] if pred is not None else []))
    yrs = metre_ranges(yrs, [unit_of(n, units) for n in labels])
    for j in range(A):
        axes(fig, j, x=int_ticks(frames), y={"range": yrs[j], "title": {"text": unit_of(labels[j], units)}})
    for i, (name, y) in enumerate(metrics.items()):
        if isinstance(y, dict):  # several series on one row (markers: the frames they exist for)
            for k, (lab, yy) in enumerate(y.items()):
                line(fig, A + i, x, yy, lab, SERIES[(k + 1) % len(SERIES)], mode="markers", size=8)
        else:
            line(fig, A + i, x, y, name, SERIES[(i + 1) % len(SERIES)], mode="lines+markers", legend=False, size=4)
        unit = name.rsplit("(", 1)[-1].rstrip(")") if "(" in name else ""
        axes(fig, A + i, x=int_ticks(frames), y={"title": {"text": unit}})
    for name, t in milestones.items():
        vline(fig, t, "rgba(0,0,0,0.45)", 1, "dot", name)
    vline(fig, frame, "magenta", 2)
    axes(fig, rows - 1, x={"title": {"text": "frame"}})
    return fig


def latency_figure(budgets: list[dict]) -> Figure:
    """Stacked horizontal bars of the stage p50s per configuration, the serial p95 and the budget."""
    fig = subplots(1, [], 170 + 56 * max(len(budgets), 1), "Latency budget (p50 per stage; | serial p95; red: budget)",
                   "latency")
    names: list[str] = []
    for b in budgets:
        for st in b["stages"]:
            if st["name"] not in names:
                names.append(st["name"])
    labels = [b["label"] for b in budgets]
    for i, n in enumerate(names):
        fig["data"].append({"type": "bar", "orientation": "h", "y": labels, "name": n,
                            "x": [next((s["p50_ms"] for s in b["stages"] if s["name"] == n), 0.0) for b in budgets],
                            "marker": {"color": SERIES[i % len(SERIES)]}})
    fig["data"].append({"type": "scatter", "mode": "markers", "y": labels, "x": [b["serial_p95_ms"] for b in budgets],
                        "name": "serial p95", "marker": {"symbol": "line-ns-open", "size": 20, "color": "black"}})
    if budgets:
        fig["layout"]["shapes"].append({"type": "line", "x0": budgets[0]["budget_ms"], "x1": budgets[0]["budget_ms"],
                                        "xref": "x", "y0": 0, "y1": 1, "yref": "paper",
                                        "line": {"color": "red", "width": 2}})
    fig["layout"]["barmode"] = "stack"
    axes(fig, 0, x={"title": {"text": "latency (ms)"}, "rangemode": "tozero"})
    return fig


class LazyPlot:
    """A plot of a tab that the browser has not shown yet: its place (tab, order) is kept and the
    plotly element is added when the tab first opens; ``pending`` is the latest figure (or the
    function that builds it) not yet sent."""

    def __init__(self, title: str, aspect: float, tab: str | None, tab_handle: Any, order: float | None):
        self.title, self.aspect, self.tab, self.tab_handle, self.order = title, aspect, tab, tab_handle, order
        self.handle: Any = None  # viser's GuiPlotlyHandle once added
        self.pending: Any = None  # Figure | Callable[[], Figure] | None
        self.sent: str | None = None  # the JSON of the figure last sent


class Plots:
    """Adds and fills the plotly elements of one client's GUI (``gui`` is the client's viser GUI).

    Plots in a tab are added to the page when that tab is first shown (:meth:`open_tab`, from the
    browser's click relay), and only the shown tab's plots get their figures; the others keep the
    latest one (not even built: a function) until their tab opens. The viewer's first draw sends no
    plotly.js and no figure when it opens on a tab without plots. A figure is sent only when its JSON
    differs from the one last sent."""

    def __init__(self, gui: Any, next_order: Callable[[], float] | None = None):
        self.gui = gui
        self.next_order = next_order or (lambda: None)  # viser's element order counter (a place in the tab)
        self.plots: list[LazyPlot] = []
        self.current_tab: str | None = None  # the tab shown in the browser
        self.building: tuple[str, Any] | None = None  # (name, tab handle) whose panel is being built
        self._lock = threading.RLock()

    def add(self, title: str, aspect: float = 0.6) -> LazyPlot:
        """A plot showing an empty figure; ``aspect`` = height / width in the column."""
        tab, handle = self.building if self.building is not None else (None, None)
        h = LazyPlot(title, aspect, tab, handle, self.next_order())
        h.pending = empty(title)
        with self._lock:
            self.plots.append(h)
            if tab is None or tab == self.current_tab:
                self._realize(h)
        return h

    def open_tab(self, name: str) -> None:
        """The browser shows tab ``name``: its plots are added (the first time) and get their figures."""
        with self._lock:
            self.current_tab = name
            for h in self.plots:
                if h.tab == name:
                    self._realize(h)

    def _realize(self, h: LazyPlot) -> None:
        fig, h.pending = h.pending, None
        fig = None if fig is None else (fig() if callable(fig) else fig)
        if h.handle is None:  # added with its current figure (one message, not an empty one first)
            fig = fig if fig is not None else empty(h.title)
            h._wb_aspect = max(0.2, fig.height / 700.0)
            if h.tab_handle is not None:
                with h.tab_handle:
                    h.handle = self.gui.add_plotly(fig, aspect=h._wb_aspect, order=h.order, config=CONFIG)
            else:
                h.handle = self.gui.add_plotly(fig, aspect=h._wb_aspect, order=h.order, config=CONFIG)
            h.sent = fig.to_json()
            return
        if fig is None:
            return
        self._aspect(h, fig)
        js = fig.to_json()
        if js != h.sent:
            h.handle.figure = fig
            h.sent = js

    @staticmethod
    def _aspect(h: LazyPlot, fig: Figure) -> None:
        aspect = max(0.2, fig.height / 700.0)
        if getattr(h, "_wb_aspect", None) != aspect:
            h.handle.aspect = h._wb_aspect = aspect

    def show(self, h: LazyPlot, fig: "Figure | Callable[[], Figure]") -> None:
        """Show ``fig`` (a figure, or a function that builds it) in ``h``: sent now if its tab is shown,
        else kept until the tab opens."""
        with self._lock:
            h.pending = fig
            if h.tab is None or h.tab == self.current_tab:
                self._realize(h)

    def clear(self, h: LazyPlot, note: str = "nothing to show yet") -> None:
        self.show(h, lambda: empty(h.title, note=note))

    def bias_tables(self, h: Any, b_row: np.ndarray, b_col: np.ndarray) -> None:
        self.show(h, lambda: bias_tables(b_row, b_col))

    def saliency_timeline(self, h: Any, tl: dict[str, np.ndarray], frame: int) -> None:
        self.show(h, lambda: saliency_timeline(tl, frame))

    def chunks(self, h: Any, *args: Any, **kw: Any) -> None:
        self.show(h, lambda: chunk_figure(*args, **kw))

    def latency(self, h: Any, budgets: list[dict]) -> None:
        self.show(h, lambda: latency_figure(budgets))

    def timeline(self, h: Any, *args: Any, **kw: Any) -> None:
        self.show(h, lambda: episode_timeline(*args, **kw))


# tab10: one colour per variant of a study (up to ten)
VARIANT_COLORS = ["rgb(31,119,180)", "rgb(255,127,14)", "rgb(44,160,44)", "rgb(214,39,40)", "rgb(148,103,189)",
                  "rgb(140,86,75)", "rgb(227,119,194)", "rgb(127,127,127)", "rgb(188,189,34)", "rgb(23,190,207)"]
STUDY_META = "study"


def _study_x(g: dict[str, Any]) -> float:
    c = g["coverage"]
    return float(c["demos_per_anchor"] if c.get("n_anchors") else c["demos"])


def _variant(g: dict[str, Any]) -> str:
    return g["variant"] + ("" if g["head"] == "act" else f"-{g['head']}")


def study_figure(rep: dict[str, Any]) -> Figure:
    """A study report's two plots (``stereopatch study report``'s JSON), interactive: success rate
    against coverage per variant (held-out solid, seen dashed; 95% Wilson intervals as error bars;
    hover for k/n and the interval), and the success per variant at each coverage level (seen light,
    held-out dark). One legend entry per variant (clicking it hides the variant in both plots);
    tasks without a seen/held-out split plot their single success rate."""
    groups = rep.get("groups") or []
    split = bool(groups) and "seen" in groups[0]["splits"]
    anchored = bool(groups) and bool(groups[0]["coverage"].get("n_anchors"))
    variants = list(dict.fromkeys(_variant(g) for g in groups))
    color = {v: VARIANT_COLORS[i % len(VARIANT_COLORS)] for i, v in enumerate(variants)}
    keys = (("heldout", "held-out", "solid", "circle"), ("seen", "seen", "dash", "square")) if split \
        else (("all", "all", "solid", "circle"),)
    titles = ["success vs coverage" + (" (solid: held-out, dashed: seen)" if split else ""),
              ("seen (light) vs held-out (dark) per variant" if split else "success per variant")]
    fig = subplots(2, titles, 760, f"Study {rep.get('name', '')} ({rep.get('task') or 'no task'})",
                   STUDY_META, gap_px=96)
    ticks = sorted({_study_x(g) for g in groups})
    step = min([b - a for a, b in zip(ticks, ticks[1:])] or [1.0])

    def hover(s: dict[str, Any], what: str) -> str:
        lo, hi = s["ci95"]
        return f"{what}: {s['successes']}/{s['episodes']} = {s['rate']:.2f} (95% CI {lo:.2f}-{hi:.2f})"

    for vi, v in enumerate(variants):
        gs = sorted((g for g in groups if _variant(g) == v), key=_study_x)
        for si, (k, name, dash, symbol) in enumerate(keys):
            ss = [g["splits"][k] for g in gs]
            off = step * 0.06 * (vi - (len(variants) - 1) / 2 + 0.35 * si)  # interval bars apart
            fig["data"].append({
                "type": "scatter", "mode": "lines+markers", "name": v, "legendgroup": v, "showlegend": si == 0,
                "x": [_study_x(g) + off for g in gs], "y": [s["rate"] for s in ss], "xaxis": "x", "yaxis": "y",
                "line": {"color": color[v], "dash": dash, "width": 2}, "marker": {"color": color[v], "symbol": symbol,
                                                                                  "size": 7},
                "error_y": {"type": "data", "symmetric": False, "array": [max(0.0, s["ci95"][1] - s["rate"]) for s in ss],
                            "arrayminus": [max(0.0, s["rate"] - s["ci95"][0]) for s in ss], "color": color[v],
                            "thickness": 1.2, "width": 3},
                "hovertext": [hover(s, f"{v} {name}, coverage {g['coverage']['label']}") for g, s in zip(gs, ss)],
                "hovertemplate": "%{hovertext}<extra></extra>"})
    labels = sorted({g["coverage"]["label"] for g in groups},
                    key=lambda lb: next(_study_x(g) for g in groups if g["coverage"]["label"] == lb))
    for v in variants:
        for k, name, _, _ in reversed(keys):  # seen first (light), then held-out
            gs = [next((g for g in groups if _variant(g) == v and g["coverage"]["label"] == lb), None) for lb in labels]
            ss = [None if g is None else g["splits"][k] for g in gs]
            fig["data"].append({
                "type": "bar", "name": v, "legendgroup": v, "showlegend": False, "xaxis": "x2", "yaxis": "y2",
                "x": [f"coverage {lb}" for lb in labels], "y": [None if s is None else s["rate"] for s in ss],
                "offsetgroup": f"{v}|{k}", "marker": {"color": color[v], "opacity": 0.45 if k == "seen" else 1.0,
                                                       "line": {"color": "black", "width": 0.5}},
                "error_y": {"type": "data", "symmetric": False, "color": "black", "thickness": 1, "width": 2,
                            "array": [0.0 if s is None else max(0.0, s["ci95"][1] - s["rate"]) for s in ss],
                            "arrayminus": [0.0 if s is None else max(0.0, s["rate"] - s["ci95"][0]) for s in ss]},
                "hovertext": ["" if s is None else hover(s, f"{v} {name}") for s in ss],  # not written on the bars
                "hovertemplate": "%{hovertext}<extra></extra>"})
    fig["layout"]["barmode"] = "group"
    axes(fig, 0, x={"title": {"text": "demonstrations per anchor" if anchored else "demonstrations"},
                    "tickvals": ticks, "ticktext": [f"{t:g}" for t in ticks], "showticklabels": True,
                    **({"range": [ticks[0] - step * 0.5, ticks[-1] + step * 0.5]} if ticks else {})},
         y={"title": {"text": "success rate"}, "range": [-0.02, 1.02]})
    axes(fig, 1, x={"type": "category", "showticklabels": True}, y={"title": {"text": "success rate"}, "range": [0, 1.02]})
    fig["layout"]["xaxis2"].pop("matches", None)  # categories, not the coverage axis above
    return fig
