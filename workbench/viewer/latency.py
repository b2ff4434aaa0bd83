"""Latency panel: warm batch-1 latency per stage (p50/p95) of the primary policy on the current frame,
serial sums and headroom against a control-rate budget (``diagnostics.engine.profile_policy``)."""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

from .panel import Panel, md_table

if TYPE_CHECKING:
    from .context import PanelContext
    from .state import ViewState


class LatencyPanel(Panel):
    parts: frozenset[str] = frozenset({"episode"})

    def __init__(self, v: "PanelContext"):
        gui = v.gui
        self.v = v
        self.hz = gui.add_number("Control rate (Hz)", 20.0, min=1.0, max=1000.0, step=1.0)  # set to the episode's fps
        self.reps = gui.add_number("Timed runs per stage", 20, min=3, max=500, step=1)
        self.run = gui.add_button("Profile the policy on this frame")
        self.chart = v.plots.add("Latency budget", aspect=0.4)
        self.table = gui.add_markdown("Press *Profile* (it takes a few seconds).")
        self._episode: str | None = None

        @self.run.on_click
        def _(_) -> None:
            threading.Thread(target=self.profile, daemon=True, name="viewer-profile").start()

    def profile(self) -> None:
        st = self.v.state
        if st.policy is None or st.episode is None:
            self.table.content = "Load a policy and an episode first."
            return
        self.run.disabled = True
        self.table.content = "profiling ..."
        try:
            budgets = self.v.session.profile(st.policy, st.episode, st.frame, reps=int(self.reps.value),
                                             control_hz=float(self.hz.value))
            ds = [b.to_dict() for b in budgets]
            self.v.plots.latency(self.chart, ds)
            parts = []
            for d in ds:
                rows = [[s["name"], s["p50_ms"], s["p95_ms"], s["source"]] for s in d["stages"]]
                fit = "fits" if d["fits"] else "**does not fit**"
                e2e = (f", measured infer p50 {d['infer_p50_ms']:.2f} / p95 {d['infer_p95_ms']:.2f} ms"
                       if "infer_p50_ms" in d else "")
                parts.append(f"**{d['label']}**: serial p50 {d['serial_p50_ms']:.2f} ms, p95 {d['serial_p95_ms']:.2f} ms "
                             f"against {d['budget_ms']:.2f} ms ({d['control_hz']:g} Hz): headroom "
                             f"{d['headroom_ms']:+.2f} ms, {fit}{e2e}\n\n" +
                             md_table(["stage", "p50 ms", "p95 ms", "what ran"], rows))
            self.table.content = "\n\n".join(parts)
        except Exception as e:  # noqa: BLE001 - shown in the panel
            self.table.content = f"**profile failed:** {e}"
        finally:
            self.run.disabled = False

    def update(self, v: "PanelContext", part: str, st: "ViewState") -> None:
        fps = (v.session.episode(st.episode).manifest or {}).get("fps")
        if fps and st.episode != self._episode:  # the budget of the rate the data was recorded at
            self._episode = st.episode
            self.hz.value = float(fps)
