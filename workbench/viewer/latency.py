"""Latency panel: warm batch-1 latency per stage (p50/p95) of the primary policy on the current frame,
serial sums and headroom against a control-rate budget (``diagnostics.engine.profile_policy``); and
where the viewer's last frame change went on the server (:func:`frame_change_rows`): the
observation read, the model (the stored features read, the frozen features, fusion and wrist, the
head), each panel's drawing and the rest, in milliseconds (the text is built when the tab is shown)."""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING, Any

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
        self.frame_change = v.pictures.add_text(gui)  # the last frame change, built when the tab is shown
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

    def show_frame_change(self, frame: int, total_ms: float, timings: dict[str, float],
                          model: dict[str, float] | None) -> None:
        """Where the frame change to ``frame`` went (``total_ms`` on the server until the status line
        said ready; ``timings``: the render's parts, ``ClientViewer.timings``; ``model``: the frame
        analysis' own timing when the model ran in this frame change, None when it was cached)."""
        rows = frame_change_rows(total_ms, timings, model)
        self.v.pictures.text(self.frame_change, lambda: (
            f"**Last frame change** (frame {frame}): {total_ms:.0f} ms on the server until every panel on "
            "screen showed it (the browser's wait adds sending the messages)\n\n"
            + md_table(["part", "ms"], [[name, f"{ms:.1f}"] for name, ms in rows])))

    def update(self, v: "PanelContext", part: str, st: "ViewState") -> None:
        fps = (v.session.episode(st.episode).manifest or {}).get("fps")
        if fps and st.episode != self._episode:  # the budget of the rate the data was recorded at
            self._episode = st.episode
            self.hz.value = float(fps)


PANEL_NAMES = {"ImagesPanel": "Images", "ScenePanel": "3-D scene", "AttentionPanel": "Attention",
               "ControlsPanel": "controls"}


def frame_change_rows(total_ms: float, timings: dict[str, float], model: dict[str, Any] | None) -> list[tuple[str, float]]:
    """``(part, ms)`` rows of one frame change: ``observation read``; ``model`` and its parts
    (``model: stored features read``, ``model: frozen features``, ``model: fusion and wrist``,
    ``model: head``, ``model: the rest of the call``) or ``model (cached: not run)``; ``drawing`` and
    each panel's share (``drawing: Images``, ..., largest first, those under 0.05 ms left out);
    ``other`` (the render's remainder: locks, bookkeeping). The rows without a colon add up to ``total_ms``."""
    obs = float(timings.get("observation", 0.0))
    call = float(timings.get("analysis", 0.0))
    panels: dict[str, float] = {}
    for k, ms in timings.items():
        if "." in k:
            name = k.split(".", 1)[0]
            panels[name] = panels.get(name, 0.0) + float(ms)
    drawing = sum(panels.values())
    rows: list[tuple[str, float]] = [("observation read", obs)]
    if model is None:
        rows.append(("model (cached: not run)", call))
    else:
        read, frozen, tokens = (float(model.get(k, 0.0)) for k in ("features_read", "features", "tokens"))
        forward = float(model.get("forward", model.get("forward_backward", 0.0)))
        head = max(forward - frozen - tokens, 0.0)
        rows += [("model", call), ("model: stored features read", read), ("model: frozen features", frozen),
                 ("model: fusion and wrist", tokens), ("model: head", head),
                 ("model: the rest of the call", max(call - read - frozen - tokens - head, 0.0))]
    rows.append(("drawing", drawing))
    rows += [(f"drawing: {PANEL_NAMES.get(n, n.removesuffix('Panel'))}", ms)
             for n, ms in sorted(panels.items(), key=lambda kv: -kv[1]) if ms >= 0.05]
    rows.append(("other", max(float(total_ms) - obs - call - drawing, 0.0)))
    return rows
