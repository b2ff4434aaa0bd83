"""Rollout panel: live closed-loop rollouts from the viewer (engine in workbench/rollout; docs/rollout.md).

Choose the environment (embedded simulator or a bridge URL + token) and the controller (the
scripted expert or a loaded policy), then start / pause / step / stop / E-STOP / clear. While it
runs: live RGB (with the attention of a pinned patch over it), depth and wrist images, the point
cloud and the predicted chunk (orange) against the executed path (blue) in the 3-D scene,
milestones, outcome and the runner's timing and safety figures. A finished rollout is registered
as an episode and appears in the episode list.

Publishing never slows control: this panel reads a latest-wins mailbox on its own thread and
draws at most ``MAX_FPS`` frames per second; the attention of the pinned patch (one extra forward
pass with ``capture=True`` on the rollout's own policy copy) at most once per ``ATTN_PERIOD_S``.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import TYPE_CHECKING, Any

import numpy as np

from workbench.rollout.service import service_for

from .. import imaging
from .panel import BLANK

if TYPE_CHECKING:
    from .app import ClientViewer

ENVS = ("sim:stack_extract", "sim:pick_place", "bridge")
MAX_FPS = 10.0
ATTN_PERIOD_S = 1.0
PRED = (255, 120, 0)
EXEC = (40, 110, 230)


def _polyline(p: np.ndarray) -> np.ndarray:
    p = np.asarray(p, np.float32)
    return np.stack([p[:-1], p[1:]], axis=1) if len(p) > 1 else np.zeros((1, 2, 3), np.float32)


class RolloutPanel:
    """The Rollout tab of one client (not a frame-driven Panel: it has its own draw thread)."""

    def __init__(self, v: "ClientViewer"):
        self.v = v
        self.svc = service_for(v.session)
        self.svc.on_change(id(v.app), v.app.refresh_all)  # recorded episodes -> everyone's episode list
        gui, sc = v.gui, v.scene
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
        self.rgb = gui.add_image(BLANK, label="Live RGB (attention of the pinned patch)", format="jpeg")
        self.depth = gui.add_image(BLANK, label="Live depth (m)", format="jpeg")
        self.wrist = gui.add_image(BLANK, label="Live wrist view", format="jpeg")
        with gui.add_folder("Pinned patch attention", expand_by_default=False):
            self.show_attn = gui.add_checkbox("Show attention", False)
            self.row = gui.add_number("Patch row", 5, min=0, max=255, step=1)
            self.col = gui.add_number("Patch column", 10, min=0, max=255, step=1)
            self.block = gui.add_number("Fusion block", 0, min=0, max=15, step=1)
        self.cloud = sc.add_point_cloud("/rollout/points", np.zeros((1, 3), np.float32), np.zeros((1, 3), np.uint8),
                                        point_size=0.003, point_shape="square", visible=False)
        self.chunk = sc.add_line_segments("/rollout/chunk", np.zeros((1, 2, 3), np.float32), PRED, thickness=0.003,
                                          visible=False)
        self.trail = sc.add_line_segments("/rollout/executed", np.zeros((1, 2, 3), np.float32), EXEC,
                                          thickness=0.002, visible=False)
        self._path: deque[np.ndarray] = deque(maxlen=400)
        self._episode = -1
        self._heat: np.ndarray | None = None
        self._heat_t = 0.0
        self._closed = threading.Event()
        self._shown = ""
        self._sub = self.svc.subscribe()

        @self.env.on_update
        def _(_) -> None:
            bridge = self.env.value == "bridge"
            self.url.visible = self.token.visible = bridge

        @self.run.on_click
        def _(ev) -> None:
            self._command(ev.target.value)

        @self.estop.on_click
        def _(_) -> None:
            self._command("estop")

        @self.clear.on_click
        def _(_) -> None:
            self._command("clear_estop")

        self._thread = threading.Thread(target=self._loop, name=f"rollout-panel-{v.client.client_id}", daemon=True)
        self._thread.start()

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
                self.svc.start(env=env, policy=self.policy.value, token=self.token.value or None,
                               episodes=int(self.episodes.value), seed=int(self.seed.value),
                               inference="async" if self.async_inf.value else "sync")
            else:
                self.svc.command(name)
        except SessionError as e:
            self._show(f"**{name}:** {e}")

    # -- drawing (own thread) ---------------------------------------------------------------------
    def _loop(self) -> None:
        last_draw = last_status = 0.0
        while not self._closed.is_set():
            f = self._sub.get(timeout=0.5)
            now = time.monotonic()
            try:
                if f is not None and now - last_draw >= 1.0 / MAX_FPS:
                    last_draw = now
                    self._draw(f)
                if now - last_status >= 0.5:
                    last_status = now
                    self._draw_status()
            except Exception as e:  # noqa: BLE001 - keep the panel alive, show the problem
                self.status.content = f"**viewer error:** {type(e).__name__}: {e}"

    def _draw(self, f: Any) -> None:
        obs = f.obs
        if f.episode != self._episode:
            self._episode = f.episode
            self._path.clear()
        rgb = obs.rgb
        heat = self._attention(obs)
        if heat is not None:
            rgb = imaging.overlay(rgb, heat)
        self.rgb.image = rgb
        self.depth.image, _ = imaging.depth_with_colorbar(obs.depth, _range(obs))
        self.wrist.image = imaging.upscale(obs.wrist, max(1, 128 // max(obs.wrist.shape[0], 1)))
        if obs.camera is not None:
            from stereopatch.pointcloud import observation_points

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

    def _attention(self, obs: Any) -> np.ndarray | None:
        """The pinned patch's attention (mean over heads) upsampled to the image, at most once per
        ATTN_PERIOD_S (the last map is reused in between)."""
        pol = self.svc.policy
        if not self.show_attn.value or pol is None:
            return None
        now = time.monotonic()
        if self._heat is not None and now - self._heat_t < ATTN_PERIOD_S:
            return self._heat
        from workbench.diagnostics.attention import AttentionBundle

        out = pol.infer(obs, capture=True)
        if out.trace is None or not out.trace.alpha:
            return None
        b = AttentionBundle.from_trace(out.trace)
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

    def _draw_status(self) -> None:
        st = self.svc.status()
        if set(self.policy.options) != set(self._controllers()):
            self.policy.options = self._controllers()
        if st["state"] == "idle":
            self._show("idle: choose an environment and a controller, then **start**")
            return
        s, info = st.get("stats") or {}, st.get("info") or {}
        ms = info.get("milestones") or {}
        verdict = ("**success**" if info.get("success") else
                   f"failure: {info['failure']}" if info.get("failure") else "running")
        est = st.get("estop") or {}
        lines = [f"**{st['state']}** · episode {st.get('episode', 0) + 1}/{st['config'].get('episodes')} "
                 f"(seed {st.get('seed')}) · step {st.get('step')}",
                 "milestones: " + (" ".join(("✔ " if v else "· ") + k for k, v in ms.items()) or "-")
                 + f" · {verdict}",
                 f"control {_f(s.get('control_hz_p50'))} Hz · jitter p99 {_f(s.get('jitter_ms_p99'))} ms · "
                 f"inference p95 {_f(s.get('inference_ms_p95'))} ms · interventions {s.get('interventions', 0)}"]
        if est.get("latched"):
            lines.append(f"**E-STOP LATCHED** ({est.get('source')}): clear it, then start/step")
        done = st.get("results") or []
        if done:
            k = sum(bool(r.get("success")) for r in done)
            lines.append(f"finished episodes: {k}/{len(done)} successes")
        if st.get("error"):
            lines.append(f"**error:** {st['error']}")
        if st.get("recorded"):
            lines.append(f"recorded: {', '.join(st['recorded'][-3:])} (in the episode list)")
        self._show("  \n".join(lines))

    def _show(self, text: str) -> None:
        if text != self._shown:  # no GUI message when nothing changed
            self._shown = text
            self.status.content = text

    def close(self) -> None:
        self._closed.set()
        self._sub.close()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout=2.0)  # no drawing into a server that is going away


def _range(obs: Any) -> tuple[float, float] | None:
    r = obs.extras.get("depth_range")
    return None if r is None else (float(r[0]), float(r[1]))


def _f(x: Any) -> str:
    return "-" if x is None else f"{x:.1f}"
