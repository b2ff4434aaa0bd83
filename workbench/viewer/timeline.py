"""Timeline panel: the whole episode on one frame axis: per action dimension the demonstrated action
against the primary policy's prediction (the first action of each frame's chunk, robot units), and
per-frame metrics (total saliency, wrist fraction, the input-swap deltas of the frames swapped in
the Swaps tab, the gripper opening), with the moment the
demonstration closes the gripper marked and the current frame in magenta. Clicking the plot jumps to
the clicked frame.

Predictions come from the frame analyses already cached (every frame drawn once), the saliency
metrics from the frames whose saliency was computed (shown in the Saliency tab, or asked for by
another panel); *Compute over the episode* fills the rest in the background (one frame analysis
per frame, which also gives the saliency timeline), with progress in the status bar.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from . import defaults, plots
from .panel import Panel, start_saliency_timeline

if TYPE_CHECKING:
    from .context import PanelContext
    from .state import ViewState


def _kind(a: Any) -> int:
    """0: nothing cached for the frame, 1: its prediction, 2: its full analysis (with saliency)."""
    return 0 if a is None else (1 if a.saliency is None else 2)


class TimelinePanel(Panel):
    parts = frozenset({"episode", "frame", "analysis"})
    during_playback = True

    def __init__(self, v: "PanelContext"):
        gui = v.gui
        self.v = v
        self.note = gui.add_markdown("")
        self.run = gui.add_button("Compute predictions and saliency over the whole episode")
        self.plot = v.plots.add("Episode timeline", aspect=1.2)
        self._running = False
        self._key: tuple | None = None
        v.on_plot_click("timeline", lambda p: v.jump(int(round(p.x))))

        @self.run.on_click
        def _(_) -> None:
            self.start()

    def start(self) -> None:
        def failed(msg: str) -> None:
            self.note.content = msg

        def done() -> None:
            self._key = None
            self.v.request("analysis")

        start_saliency_timeline(self, failed, done, "viewer-timeline")

    def series(self, st: "ViewState") -> dict[str, Any]:
        """What the plot shows (numbers read from the episode and the Session's caches)."""
        sess = self.v.session
        ep = sess.episode(st.episode)
        n = len(ep)
        names = list(ep.manifest.get("action_names") or [])
        demo = ep.array("action") if "action" in ep.keys else None
        pred, sal, frac, have, have_sal = None, np.full(n, np.nan), np.full(n, np.nan), 0, 0
        if st.policy is not None:
            for t in range(n):
                a = sess.cached_prediction(st.policy, st.episode, t)  # the full analysis, or the forward pass
                if a is None:
                    continue
                if pred is None:
                    pred = np.full((n, np.asarray(a.actions).shape[1]), np.nan)
                pred[t] = np.asarray(a.actions)[0]
                have += 1
                if a.saliency is None:  # no saliency computed for this frame yet: a gap
                    continue
                p, w = float(a.saliency.perception.sum()), float(a.saliency.wrist.sum())
                sal[t], frac[t] = p + w, (w / (p + w) if p + w > 0 else 0.0)
                have_sal += 1
        metrics: dict[str, np.ndarray] = {}
        if have_sal:
            metrics["total saliency (sum |dJ/dtoken|)"] = sal
            metrics["wrist fraction of saliency (0..1)"] = frac
        swaps = sess.cached_swap_deltas(st.policy, st.episode) if st.policy is not None else {}
        if swaps:
            units = max({u for *_, u in swaps.values()}, key=lambda u: sum(x[2] == u for x in swaps.values()))
            dd, dr = np.full(n, np.nan), np.full(n, np.nan)
            for t, (a_d, a_r, u) in swaps.items():
                if u == units and 0 <= t < n:
                    dd[t], dr[t] = a_d, a_r
            uname = "robot units" if units == "raw" else "normalised"
            metrics[f"input-swap deltas, Swaps tab ({uname})"] = {"d_depth": dd, "d_rgb": dr}
        snames = [s.lower() for s in (ep.manifest.get("state_names") or [])]
        if "opening" in snames and "state" in ep.keys:
            metrics["gripper opening (m)"] = np.asarray(ep.array("state"), np.float64)[:, snames.index("opening")]
        g = defaults.grasp_frame(demo, names)
        milestones = {"gripper closes": g} if g is not None else {}
        return {"frames": n, "names": names, "demo": demo, "pred": pred, "metrics": metrics,
                "milestones": milestones, "have": have}

    def update(self, v: "PanelContext", part: str, st: "ViewState") -> None:
        if st.episode is None or not v.last_part(part, ("episode", "frame", "analysis")):
            return
        kinds = [] if st.policy is None else [_kind(v.session.cached_prediction(st.policy, st.episode, t))
                                              for t in range(v.session.frames(st.episode))]
        cached = (kinds.count(1), kinds.count(2))  # frames with a prediction, frames with saliency too
        swaps = len(v.session.cached_swap_deltas(st.policy, st.episode)) if st.policy is not None else 0
        key = (st.policy, st.episode, cached, swaps)
        if key != self._key:  # new predictions: the whole figure; else only the frame marker moves
            self._key = key
            self._data = {}  # the series, read when the plot is drawn (its tab shown)
            have, n = cached[0] + cached[1], v.session.frames(st.episode)
            self.note.content = (f"Predictions of **{st.policy}** for {have}/{n} frames (the first "
                                 "action of each frame's chunk, robot units); click the plot to go to a frame.")
        box, frame = self._data, st.frame

        def figure() -> plots.Figure:
            if "d" not in box:
                box["d"] = self.series(st)
            d = box["d"]
            return plots.episode_timeline(d["frames"], d["names"], d["demo"], d["pred"], d["metrics"],
                                          d["milestones"], frame, policy=st.policy or "")

        v.plots.show(self.plot, figure)

    def empty(self, v: "PanelContext") -> None:
        self._key = None
        v.plots.clear(self.plot)
        self.note.content = ""
