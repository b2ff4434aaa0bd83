"""Rollout panel: live closed-loop rollouts from the viewer (engine in workbench/rollout; docs/rollout.md).

Choose the environment (embedded simulator or a bridge URL + token) and the controller (the
scripted expert or a loaded policy), then start / pause / step / stop / E-STOP / clear. While it
runs: live RGB (with the attention of a pinned patch over it), depth and wrist images, milestones,
outcome, the runner's timing figures and its interventions by the rule that fired. A finished
rollout is registered as an episode (``<policy>_<task>_seed<S>_<outcome>``), listed here with its
policy, seed, outcome and failure class, and appears in the episode list.

Live and recorded stay apart:

- the live run draws into its own scene layer, ``/live`` (point cloud, gripper, predicted chunk in
  orange, executed path in blue), never into the recorded episode's nodes; while that layer is
  shown the recorded episode's nodes are hidden (``scene3d.ScenePanel.show_recorded``: one table,
  one gripper in the scene) and they come back, as the recorded frame now is, when it goes;
- it has its own status line (:class:`LiveBar`, at the top of the panel under the recorded
  frame's status line), ``LIVE · ...``;
- both are cleared when the run stops (or finishes) and when the viewer switches episode (the
  *Show the live run in the 3-D scene* box is then unticked; a new start ticks it again);
- an e-stop shows at once as a red banner at the top (set on the latching thread through
  ``RolloutService.on_estop``; its ``data-latched`` attribute is the latch's wall-clock time in ms,
  ``data-source`` who latched it). The latch is the service's, so the banner and the status line
  show it whether or not a run is active, in the same words as the API's ``estop.text``; it goes
  only when the latch is cleared, never because a run stopped or finished.

Publishing never slows control: this panel reads a latest-wins mailbox on its own thread and
draws at most ``MAX_FPS`` frames per second; the attention of the pinned patch (one extra forward
pass with ``capture=True`` on the rollout's own policy copy) at most once per ``ATTN_PERIOD_S``.
"""

from __future__ import annotations

import html
import threading
import time
from collections import deque
from typing import TYPE_CHECKING, Any

import numpy as np

from workbench.rollout.safety import CLEAR_HINT, rule_name
from workbench.rollout.service import service_for

from .. import imaging
from .panel import BLANK, md_table

if TYPE_CHECKING:
    from .context import PanelContext

ENVS = ("sim:stack_extract", "sim:pick_place", "sim:robosuite/Lift", "sim:robosuite/PickPlaceCan", "bridge")
MAX_FPS = 10.0
SCENE_FPS = 4.0  # the live 3-D layer (a point cloud each time: heavy for a browser rendering in software)
ATTN_PERIOD_S = 1.0
PRED = (255, 120, 0)
EXEC = (40, 110, 230)
LIVE_GRIPPER = (40, 110, 230)
LAYER = "/live"  # the live run's scene layer (the recorded episode draws under /world)
POLL_S = 0.1  # how often the draw thread looks at the run's state, the episode and the mailbox
BANNER = ('<div id="estop-banner" data-latched="{at}" data-source="{src}" style="background:#d00000;'
          'color:#fff;font-weight:700;padding:8px 10px;border-radius:6px;text-align:center">'
          '{text}: {hint} (Rollout tab: Clear e-stop).</div>')


def banner_html(est: dict[str, Any]) -> str:
    """The banner for the latch state ``est`` (``RolloutService.latch.state()``); empty when clear."""
    if not est.get("latched"):
        return ""
    return BANNER.format(at=est.get("latched_at_ms"), src=html.escape(str(est.get("source") or "?"), quote=True),
                         text=html.escape(str(est.get("text"))), hint=CLEAR_HINT)


def estop_line(est: dict[str, Any]) -> str:
    """The status line's e-stop line (the same ``text`` as the banner and the API); empty when clear."""
    return f"**{html.escape(str(est.get('text')))}** · {CLEAR_HINT}" if est.get("latched") else ""


# viser's markdown lets any table cell break anywhere (overflow-wrap: anywhere), so a narrow column
# header reads "outco me"; headers break between words only (their column is as wide as their
# longest word), cells keep breaking long ids
TABLE_CSS = "<style>th { overflow-wrap: normal !important; word-break: normal !important; }</style>"


class LiveBar:
    """The live run's status line and e-stop banner, at the top of the panel (built by the
    ClientViewer before its tabs, so they show on every tab); empty while nothing runs. It also
    carries the page's table style (:data:`TABLE_CSS`), which every tab needs."""

    def __init__(self, gui: Any, order: float | None = None):
        self.line = gui.add_markdown("", order=None if order is None else order + 0.25)
        self.banner = gui.add_html("", order=None if order is None else order + 0.5)
        self.style = gui.add_html(TABLE_CSS, order=None if order is None else order + 0.75)


def _polyline(p: np.ndarray) -> np.ndarray:
    p = np.asarray(p, np.float32)
    return np.stack([p[:-1], p[1:]], axis=1) if len(p) > 1 else np.zeros((1, 2, 3), np.float32)


class RolloutPanel:
    """The Rollout tab of one client (not a frame-driven Panel: it has its own draw thread)."""

    def __init__(self, v: "PanelContext"):
        self.v = v
        self.svc = service_for(v.session)
        self.svc.on_change(id(v.app), v.app.refresh_all)  # recorded episodes -> everyone's episode list
        gui, sc = v.gui, v.scene
        self.sc = sc
        self.bar = getattr(v, "live_bar", None) or LiveBar(gui)
        self.env = gui.add_dropdown("Environment", list(ENVS), initial_value=ENVS[0])
        self.url = gui.add_text("Bridge URL", "ws://127.0.0.1:8765", visible=False)
        self.token = gui.add_text("Bridge token", "", visible=False)
        self.policy = gui.add_dropdown("Controller", self._controllers(), initial_value="expert")
        self.episodes = gui.add_number("Episodes", 1, min=1, max=1000, step=1)
        self.seed = gui.add_number("Seed", 0, min=0, max=10**9, step=1)
        self.async_inf = gui.add_checkbox("Async inference", True, hint="infer continuously on the newest "
                                          "observation (robust on a busy CPU); off: the executor's exact timing")
        self.run = gui.add_button_group("Run", ["start", "pause", "step", "stop"])
        self.estop = gui.add_button("E-STOP", color="red")
        self.clear = gui.add_button("Clear e-stop", color="gray")
        self.status = gui.add_markdown("idle")
        self.follow = gui.add_checkbox("Show the live run in the 3-D scene", True,
                                       hint="its own layer (/live); cleared on stop and when you switch episode")
        self.recordings = gui.add_markdown("")
        self.rgb = gui.add_image(BLANK, label="Live RGB (attention of the pinned patch)", format="jpeg")
        self.depth = gui.add_image(BLANK, label="Live depth (m)", format="jpeg")
        self.wrist = gui.add_image(BLANK, label="Live wrist view", format="jpeg")
        with gui.add_folder("Pinned patch attention", expand_by_default=False):
            self.show_attn = gui.add_checkbox("Show attention", False)
            self.row = gui.add_number("Patch row", 5, min=0, max=255, step=1)
            self.col = gui.add_number("Patch column", 10, min=0, max=255, step=1)
            self.block = gui.add_number("Fusion block", 0, min=0, max=15, step=1)
        from .shadow_panel import ShadowPanel  # shadow mode: this panel's environment and controller, nothing executed

        self.shadow = ShadowPanel(v, self._source, lambda: self.policy.value, lambda: int(self.seed.value))
        # the live scene layer: made on the first live frame, removed on stop / episode switch
        self.layer: Any = None
        self.cloud: Any = None
        self.chunk: Any = None
        self.trail: Any = None
        self.gripper: Any = None
        self._nodes: list[Any] = []
        self._path: deque[np.ndarray] = deque(maxlen=400)
        self._run: Any = None  # the runner whose frames are shown
        self._viewer_episode = self._recorded_episode()
        self._last_iv: tuple[int, list[str]] | None = None
        self._episode = -1
        self._heat: np.ndarray | None = None
        self._heat_t = 0.0
        self._closed = threading.Event()
        self._shown = ""
        self._banner_lock = threading.Lock()
        self._sub = self.svc.subscribe()
        self.svc.on_estop(id(self), self._on_estop)
        self._sync_banner()  # a latch that is set already (run or no run) shows at once

        @self.env.on_update
        def _(_) -> None:
            bridge = self.env.value == "bridge"
            self.url.visible = self.token.visible = bridge

        @self.run.on_click
        def _(ev) -> None:
            self._command(ev.target.value)

        @self.estop.on_click
        def _(_) -> None:
            self._command("estop")  # source "viewer"

        @self.clear.on_click
        def _(_) -> None:
            self._command("clear_estop")

        self._thread = threading.Thread(target=self._loop, name=f"rollout-panel-{v.client.client_id}", daemon=True)
        self._thread.start()

    def _source(self) -> tuple[str, str | None]:
        """The chosen environment (``sim:TASK`` or the bridge URL) and the bridge token (None: none typed)."""
        if self.env.value == "bridge":
            return self.url.value.strip(), self.token.value.strip() or None
        return self.env.value, None

    def _controllers(self) -> list[str]:
        return ["expert", *self.v.session.policy_names()]

    # -- controls (viser's thread pool) -----------------------------------------------------------
    def _command(self, name: str) -> None:
        from workbench.errors import SessionError

        try:
            if name == "start":
                if self.svc.active and self.svc.runner.state in ("paused", "estopped"):
                    self.svc.command("resume")
                    return
                env = self.url.value.strip() if self.env.value == "bridge" else self.env.value
                self._path.clear()
                self.follow.value = True
                self.svc.start(env=env, policy=self.policy.value, token=self.token.value or None,
                               episodes=int(self.episodes.value), seed=int(self.seed.value),
                               inference="async" if self.async_inf.value else "sync")
            elif name in ("estop", "clear_estop"):
                self.svc.command(name, source="viewer")  # the latch, run or no run
                self._sync_banner()
            else:
                self.svc.command(name)
        except SessionError as e:
            self._show(f"**{name}:** {html.escape(str(e))}")

    # -- e-stop banner (the latching thread) ------------------------------------------------------
    def _on_estop(self, est: dict[str, Any]) -> None:
        self._sync_banner()

    def _sync_banner(self) -> None:
        """Show the latch as it is now (read under a lock, so a latch and a clear on two threads
        cannot leave a stale banner)."""
        with self._banner_lock:
            content = banner_html(self.svc.latch.state())
            if content != self.bar.banner.content:
                self.bar.banner.content = content

    # -- drawing (own thread) ---------------------------------------------------------------------
    def _recorded_episode(self) -> Any:
        return getattr(getattr(self.v, "state", None), "episode", None)

    def _loop(self) -> None:
        last_draw = last_status = last_scene = 0.0
        while not self._closed.is_set():
            f = self._sub.get(timeout=POLL_S)
            now = time.monotonic()
            try:
                runner, active = self.svc.runner, self.svc.active
                if runner is not None and runner is not self._run:  # a new run: show it
                    self._run, self._episode, self._last_iv = runner, -1, None
                    self._path.clear()
                    self.follow.value = True
                ep = self._recorded_episode()
                if ep != self._viewer_episode:  # the viewer switched episode: the live layer goes
                    self._viewer_episode = ep
                    self.follow.value = False
                live = active and bool(self.follow.value)
                if not live:
                    self._clear_live()
                self._sync_banner()  # the latch outlives runs: only a clear removes the banner
                if f is not None and f.interventions:
                    self._last_iv = (f.step, [rule_name(r) for r in f.interventions])
                if f is not None and active and now - last_draw >= 1.0 / MAX_FPS:
                    last_draw = now
                    scene = live and now - last_scene >= 1.0 / SCENE_FPS
                    if scene:
                        last_scene = now
                    self._draw(f, scene=scene)
                if now - last_status >= 0.25:
                    last_status = now
                    self._draw_status(live)
            except Exception as e:  # noqa: BLE001 - keep the panel alive, show the problem
                self.status.content = f"**viewer error:** {type(e).__name__}: {e}"

    def _clear_live(self) -> None:
        """Remove the live scene layer and the live status line; the recorded scene shows again."""
        nodes, self._nodes = self._nodes, []
        if nodes:
            self.v.scene3d.show_recorded(True)
        self.layer = self.cloud = self.chunk = self.trail = self.gripper = None
        for h in reversed(nodes):  # children first, then the layer
            try:
                h.remove()
            except Exception:  # noqa: BLE001 - already gone with its parent layer or a closed client: nothing to remove
                pass
        self._path.clear()
        if self.bar.line.content:
            self.bar.line.content = ""

    def _ensure_layer(self) -> None:
        if self.layer is not None:
            return
        sc, z3, z23 = self.sc, np.zeros((1, 3), np.float32), np.zeros((1, 2, 3), np.float32)
        self.layer = sc.add_frame(LAYER, show_axes=False)
        self.cloud = sc.add_point_cloud(f"{LAYER}/points", z3, np.zeros((1, 3), np.uint8), point_size=0.003,
                                        point_shape="square", visible=False)
        self.chunk = sc.add_line_segments(f"{LAYER}/chunk", z23, PRED, thickness=0.003, visible=False)
        self.trail = sc.add_line_segments(f"{LAYER}/executed", z23, EXEC, thickness=0.002, visible=False)
        self.gripper = sc.add_frame(f"{LAYER}/gripper", show_axes=False, visible=False)
        fingers = [sc.add_box(f"{LAYER}/gripper/finger{i}", color=LIVE_GRIPPER, dimensions=(0.01, 0.006, 0.03))
                   for i in range(2)]
        self._fingers = fingers
        self._nodes = [self.layer, self.cloud, self.chunk, self.trail, self.gripper, *fingers]
        self.v.scene3d.show_recorded(False)  # one scene at a time: the live one

    def _draw(self, f: Any, scene: bool = True) -> None:
        obs = f.obs
        if f.episode != self._episode:
            self._episode = f.episode
            self._path.clear()
            if self.chunk is not None:
                self.chunk.visible = False
        if scene:
            self._draw_scene(f)
        rgb = obs.rgb
        heat = self._attention(obs)
        if heat is not None:
            rgb = imaging.overlay(rgb, heat)
        self.rgb.image = rgb
        self.depth.image, _ = imaging.depth_with_colorbar(obs.depth, _range(obs))
        self.wrist.image = imaging.upscale(obs.wrist, max(1, 128 // max(obs.wrist.shape[0], 1)))

    def _draw_scene(self, f: Any) -> None:
        obs = f.obs
        self._ensure_layer()
        if obs.camera is not None:
            from stereopatch.data.pointcloud import observation_points

            pts, cols = observation_points(obs, stride=3, depth_range=_range(obs))
            if len(pts):
                self.cloud.points, self.cloud.colors = pts, cols
                self.cloud.visible = True
        spec_names = list(self.svc.runner.spec.action_names) if self.svc.runner is not None else []
        if all(n in spec_names for n in ("x", "y", "z")):
            idx = [spec_names.index(n) for n in ("x", "y", "z")]
            self._path.append(np.asarray(f.action)[idx])
            self.trail.points = _polyline(np.array(self._path))
            self.trail.visible = len(self._path) > 1
            if f.chunk is not None:
                self.chunk.points = _polyline(np.asarray(f.chunk)[:, idx])
                self.chunk.visible = True
        s = np.asarray(obs.state, np.float64)
        if len(s) >= 3:
            self.gripper.position = s[:3]
            w = float(s[3]) if len(s) >= 4 else 0.04
            for i, h in enumerate(self._fingers):
                h.position = (0.0, (-1) ** i * max(w, 0.0) / 2, 0.015)
            self.gripper.visible = True

    def _attention(self, obs: Any) -> np.ndarray | None:
        """The pinned patch's attention (mean over heads) upsampled to the image, at most once per
        ATTN_PERIOD_S (the last map is reused in between)."""
        pol = self.svc.policy
        if not self.show_attn.value or pol is None:
            return None
        now = time.monotonic()
        if self._heat is not None and now - self._heat_t < ATTN_PERIOD_S:
            return self._heat
        from workbench.diagnostics.engine import frame_attention
        from workbench.errors import MissingCapability

        try:  # through the policy contract: a policy without attention capture shows none
            b = frame_attention(pol, obs, with_points=False)
        except MissingCapability:
            return None
        H_p, W_p = b.grid
        row, col = min(int(self.row.value), H_p - 1), min(int(self.col.value), W_p - 1)
        m = b.maps(row, col)[min(int(self.block.value), b.blocks - 1)].mean(axis=0)  # (H_p, W_p)
        m = m / max(float(m.max()), 1e-12)
        H, W = obs.rgb.shape[:2]
        heat = np.repeat(np.repeat(m, H // H_p, axis=0), W // W_p, axis=1)
        if heat.shape != (H, W):
            heat = np.pad(heat, ((0, H - heat.shape[0]), (0, W - heat.shape[1])), mode="edge")
        self._heat, self._heat_t = heat, now
        return heat

    def _draw_status(self, live: bool = False) -> None:
        st = self.svc.status()
        if set(self.policy.options) != set(self._controllers()):
            self.policy.options = self._controllers()
        self._draw_recordings(st.get("recordings") or [])
        est = st.get("estop") or {}
        if st["state"] == "idle":
            lines = ["idle: choose an environment and a controller, then **start**"]
            if est.get("latched"):
                lines = [estop_line(est), "idle: **start** is refused until the e-stop is cleared"]
            self._show("  \n".join(lines))
            return
        s, info = st.get("stats") or {}, st.get("info") or {}
        ms = info.get("milestones") or {}
        verdict = ("**success**" if info.get("success") else
                   f"failure: {info['failure']}" if info.get("failure") else "running")
        lines = [f"**{st['state']}** · episode {st.get('episode', 0) + 1}/{st['config'].get('episodes')} "
                 f"(seed {st.get('seed')}) · step {st.get('step')}",
                 "milestones: " + (" ".join(("✔ " if v else "· ") + k for k, v in ms.items()) or "-")
                 + f" · {verdict}",
                 f"control {_f(s.get('control_hz_p50'))} Hz · jitter p99 {_f(s.get('jitter_ms_p99'))} ms · "
                 f"inference p95 {_f(s.get('inference_ms_p95'))} ms",
                 "interventions: " + _rules(s.get("interventions_by_rule") or {})
                 + (f" · last at step {self._last_iv[0]}: {', '.join(self._last_iv[1])}" if self._last_iv else "")
                 + (f" · minor clips (within tolerance: applied, not interventions): "
                    f"{_rules(s.get('clip_minor_by_rule') or {})}" if s.get("clip_minor") else "")]
        if est.get("latched"):
            lines.insert(0, estop_line(est))
        done = st.get("results") or []
        if done:
            k = sum(bool(r.get("success")) for r in done)
            lines.append(f"finished episodes: {k}/{len(done)} successes")
        if st.get("error"):
            lines.append(f"**error:** {st['error']}")
        # this run's files only (``start`` clears them): being written, then registered as episodes
        if st.get("recording"):
            lines.append(f"recording: {', '.join(st['recording'][-3:])}")
        elif st.get("run_recorded"):
            lines.append(f"recorded: {', '.join(st['run_recorded'][-3:])} (in the episode list)")
        self._show("  \n".join(lines))
        if live:
            cfg = st.get("config") or {}
            text = (f"**LIVE** {cfg.get('env')} · {cfg.get('policy')} · episode {st.get('episode', 0) + 1}/"
                    f"{cfg.get('episodes')} (seed {st.get('seed')}) · step {st.get('step')} · {st['state']} · "
                    f"interventions: {_rules(s.get('interventions_by_rule') or {})}")
            if text != self.bar.line.content:
                self.bar.line.content = text

    def _draw_recordings(self, rows: list[dict[str, Any]]) -> None:
        if not rows:
            return
        text = "**Recorded rollouts** (in the episode list)\n\n" + md_table(
            ["recording", "policy", "seed", "outcome", "failure class", "interventions", "minor clips"],
            [[r["name"], r.get("policy") or "-", r.get("seed"), r.get("outcome"), r.get("failure") or "-",
              _rules(r.get("interventions_by_rule") or {}), r.get("clip_minor") or 0] for r in rows[-10:]])
        if text != self.recordings.content:
            self.recordings.content = text

    def _show(self, text: str) -> None:
        if text != self._shown:  # no GUI message when nothing changed
            self._shown = text
            self.status.content = text

    def close(self) -> None:
        self._closed.set()
        self.shadow.close()
        self.svc.on_estop(id(self), None)
        self._sub.close()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout=2.0)  # no drawing into a server that is going away


def _range(obs: Any) -> tuple[float, float] | None:
    r = obs.extras.get("depth_range")
    return None if r is None else (float(r[0]), float(r[1]))


def _rules(by_rule: dict[str, int]) -> str:
    """``clip 3 · step limit 12`` (most frequent first), or ``none``."""
    items = sorted(by_rule.items(), key=lambda kv: -kv[1])
    return " · ".join(f"{k} {v}" for k, v in items) if items else "none"


def _f(x: Any) -> str:
    return "-" if x is None else f"{x:.1f}"
