"""The viser viewer: one :class:`ViewerApp` per server, one :class:`ClientViewer` per browser tab.

Wiring only: the panels (one module each) build their GUI and draw what the Session (diagnostics
engine + Policy, cached) computes. viser runs callbacks on a thread pool, so callbacks never draw:
they change the client's :class:`~workbench.viewer.state.ViewState` and mark *parts* dirty; a
per-client render thread draws the latest state (superseded requests are merged, latest wins).

Parts: ``lists`` (policy/episode choices changed), ``episode``, ``frame`` (observation panels),
``analysis`` (everything computed from the primary policy's frame analysis), ``patch`` (attention
of the clicked patch), ``compare`` (second policy), ``support`` (box). The status line ends with
``ready t=<frame>`` once every panel shows frame ``t`` (the benchmark and tests wait for it).
"""

from __future__ import annotations

import os
import threading
import time
import traceback
from typing import Any, Callable

import viser

from ..errors import SessionError
from ..session import Session
from . import attention, compare, controls, data, images, latency, saliency, scene3d, support, swaps
from . import rollout_panel, studies
from .state import ViewState

PROFILE = bool(os.environ.get("WORKBENCH_PROFILE"))
ORDER = ("lists", "episode", "frame", "analysis", "patch", "compare", "support")


class ClientViewer:
    """The GUI, scene and render thread of one connected client."""

    def __init__(self, app: "ViewerApp", client: viser.ClientHandle):
        self.app, self.client, self.session = app, client, app.session
        self.gui, self.scene = client.gui, client.scene
        self.state = ViewState()
        self._cond = threading.Condition()
        self._dirty: set[str] = set()
        self._closed = False
        self.obs: Any = None
        self.analysis: Any = None
        self.ready_frame: int | None = None
        self.render_parts: set[str] = set()  # the parts of the render in progress
        self.timings: dict[str, float] = {}  # ms per panel part of the last render (for profiling)
        self._ready = threading.Event()
        self._pick_default()
        self.controls = controls.ControlsPanel(self)
        tabs = self.gui.add_tab_group()
        with tabs.add_tab("Images"):
            self.images = images.ImagesPanel(self)
        with tabs.add_tab("Attention"):
            self.attention = attention.AttentionPanel(self)
        with tabs.add_tab("Swaps"):
            self.swaps = swaps.SwapsPanel(self)
        with tabs.add_tab("Saliency"):
            self.saliency = saliency.SaliencyPanel(self)
        with tabs.add_tab("Support"):
            self.support = support.SupportPanel(self)
        with tabs.add_tab("Latency"):
            self.latency = latency.LatencyPanel(self)
        with tabs.add_tab("Compare"):
            self.compare = compare.ComparePanel(self)
        with tabs.add_tab("Data"):
            self.data = data.DataPanel(self)
        with tabs.add_tab("Rollout"):  # live rollouts (workbench/viewer/rollout_panel.py)
            self.rollout = rollout_panel.RolloutPanel(self)
        with tabs.add_tab("Studies"):  # study tables, plots, a cell's episodes (workbench/viewer/studies.py)
            self.studies = studies.StudiesPanel(self)
        self.scene3d = scene3d.ScenePanel(self)
        self.panels = [self.controls, self.images, self.scene3d, self.attention, self.saliency, self.support,
                       self.compare, self.swaps, self.latency, self.data]
        self._thread = threading.Thread(target=self._loop, name=f"viewer-client-{client.client_id}", daemon=True)
        self._thread.start()
        self.request("lists", "episode")

    # -- state -----------------------------------------------------------------------------------

    def _pick_default(self) -> None:
        s = self.state
        pols, eps = self.session.policy_names(), self.session.episode_ids()
        good = self.session.loadable_policy_names()  # unloadable ones stay listed, with their reason
        s.policy = s.policy if s.policy in pols else (good[0] if good else None)
        s.episode = s.episode if s.episode in eps else (eps[0] if eps else None)
        s.donor_episode = s.donor_episode if s.donor_episode in eps else (eps[-1] if eps else None)

    def update_state(self, **changes: Any) -> None:
        """Change the view state (under the session lock: callbacks run on viser's thread pool)."""
        with self.session.lock:
            for k, v in changes.items():
                setattr(self.state, k, v)

    def request(self, *parts: str) -> None:
        """Mark parts dirty; the render thread draws them soon (merged with pending requests)."""
        with self._cond:
            self._dirty.update(parts)
            if "frame" in parts or "episode" in parts:
                self._ready.clear()
            self._cond.notify()

    def wait_ready(self, frame: int, timeout: float = 10.0) -> bool:
        """Block until frame ``frame`` is fully drawn (used by playback)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.ready_frame == frame and self._ready.is_set():
                return True
            self._ready.wait(0.05)
        return False

    def last_part(self, part: str, among: tuple[str, ...]) -> bool:
        """True when ``part`` is the last of ``among`` (in drawing order) in the render in progress: a
        panel that reacts to several parts draws a shared picture only once."""
        present = [p for p in ORDER if p in among and p in self.render_parts]
        return not present or present[-1] == part

    def grid(self, policy: str | None = None) -> tuple[int, int] | None:
        """The patch grid ``(H_p, W_p)`` of ``policy`` (default: the primary one), from its config."""
        name = policy or self.state.policy
        if name is None:
            return None
        g = (self.session.policy_entry(name).info.get("perception") or {}).get("grid")
        return (int(g[0]), int(g[1])) if g else None

    def set_status(self, text: str) -> None:
        self.controls.status.content = text

    def refresh_lists(self) -> None:
        self._pick_default()
        self.request("lists", "episode")

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()
        self.update_state(playing=False)
        self.rollout.close()

    # -- render thread ---------------------------------------------------------------------------

    def _loop(self) -> None:
        while True:
            with self._cond:
                while not self._dirty and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                parts, self._dirty = set(self._dirty), set()
            try:
                self._render(parts)
            except SessionError as e:
                self.set_status(f"**problem:** {e}")
                self._ready.set()
            except Exception as e:  # noqa: BLE001 - show it, keep the viewer alive
                traceback.print_exc()
                self.set_status(f"**error:** {type(e).__name__}: {e}")
                self._ready.set()

    def _render(self, parts: set[str]) -> None:
        t0 = time.perf_counter()
        if "lists" in parts:
            self._pick_default()
        if "episode" in parts:
            parts.add("frame")
        if "frame" in parts:
            parts.update(("analysis", "patch", "compare", "support"))
        self.render_parts = set(parts)
        self.timings = {}
        with self.session.lock:
            st = ViewState(**vars(self.state))
        if st.episode is None:
            for p in self.panels:
                p.empty(self)
            msg = "; ".join(self.session.messages)
            self.set_status("**No episodes loaded.** Start with `workbench serve --episodes DIR` or load a folder "
                            "in the *Data* tab." + (f"\n\n{msg}" if msg else ""))
            self._ready.set()
            return
        if "frame" in parts:
            self.obs = self.session.observation(st.episode, st.frame)
            self.analysis = None
        for name in ORDER:
            if name not in parts:
                continue
            if name == "analysis" and st.policy is not None:
                if self.session.cached_analysis(st.policy, st.episode, st.frame) is None:
                    self.set_status(f"computing frame {st.frame} with {st.policy} ...")
                self.analysis = self.session.analysis(st.policy, st.episode, st.frame)
            for p in self.panels:
                if name in p.parts:
                    tp = time.perf_counter()
                    p.update(self, name, st)
                    self.timings[f"{type(p).__name__}.{name}"] = (time.perf_counter() - tp) * 1e3
            if name == "frame" and self._superseded():
                return  # a newer frame is waiting: skip the rest of this one
        ms = (time.perf_counter() - t0) * 1e3
        if PROFILE:
            print(f"render {ms:.0f} ms: " + ", ".join(f"{k} {v:.0f}" for k, v in sorted(self.timings.items(),
                                                                               key=lambda kv: -kv[1])[:8]), flush=True)
        self.ready_frame = st.frame
        if st.policy is None:
            self.set_status(f"{st.episode} frame {st.frame}: no policy loaded (load one in the *Data* tab) "
                            f"· ready t={st.frame}")
        else:
            self.set_status(f"{st.episode} frame {st.frame} · {st.policy} · {ms:.0f} ms · ready t={st.frame}")
        self._ready.set()

    def _superseded(self) -> bool:
        with self._cond:
            return bool(self._dirty & {"frame", "episode"})


def client_index_html() -> bytes:
    """viser's whole browser client (one self-contained HTML file shipped in the wheel), for the
    token-guarded proxy that the API serves at ``/viewer/``."""
    from pathlib import Path

    return (Path(viser.__file__).resolve().parent / "client" / "build" / "index.html").read_bytes()


class ViewerApp:
    """The viser server and its clients. ``host``/``port`` of the viser server (port 0: any free one;
    read :attr:`port`); ``links`` gives the API/landing-page URLs shown in the Data tab.

    ``access`` (a :class:`workbench.access.AccessPolicy`) checks every websocket connection to viser
    before it gets anything: Host and Origin, and with a token the token or the API proxy's secret.
    viser 1.1.1 has no public hook for this; the check is the first of its internal per-connection
    callbacks, which run after the handshake and before any message is sent or received, and it
    closes the connection (code 4403) when refused. Clients it did not admit never get a GUI.
    (viser's own HTTP answers serve only viser's public client files; all data goes over the websocket.)
    """

    def __init__(self, session: Session, host: str = "127.0.0.1", port: int = 0, *, label: str = "StereoPatch Workbench",
                 links: Callable[[], dict[str, str]] | None = None, verbose: bool = False, access: Any = None):
        self.session = session
        self.links = links or (lambda: {})
        self.access = access
        self._admitted: set[int] = set()
        self.refused = 0  # connections refused by the access check
        self.server = viser.ViserServer(host=host, port=port, label=label, verbose=verbose)
        self._install_gate()
        self.server.gui.configure_theme(control_width="large", dark_mode=False, show_logo=False)
        self.clients: dict[int, ClientViewer] = {}
        self.studies: Any = None  # a workbench.studies.StudyLibrary for the Studies panel
        self._lock = threading.Lock()
        scene3d.add_shared_scene(self.server.scene)
        cam = self.server.initial_camera
        cam.position, cam.look_at, cam.up = (0.62, -0.78, 0.72), (-0.03, 0.0, 0.06), (0.0, 0.0, 1.0)
        cam.fov, cam.near = 0.75, 0.005
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        session.on_progress(self._progress)

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    def _install_gate(self) -> None:
        ws_server = self.server._websock_server  # viser 1.1.1 internals (the version is pinned)

        async def gate(conn: Any) -> None:
            raw = ws_server._live_connections.get(conn.client_id)
            if raw is None:
                return
            if self.access is not None:
                from ..access import header_map

                headers = header_map(raw.request.headers.raw_items())
                denied = self.access.check_viewer(headers, raw.request.path.partition("?")[2])
                if denied is not None:
                    self.refused += 1
                    await raw.close(4403, denied.detail[:120])
                    return
            self._admitted.add(conn.client_id)

        ws_server._client_connect_cb.insert(0, gate)

        @ws_server.on_client_disconnect
        async def _(conn: Any) -> None:
            self._admitted.discard(conn.client_id)

    def _connect(self, client: viser.ClientHandle) -> None:
        if client.client_id not in self._admitted:
            return  # refused (or connected before the check was in place): no GUI, nothing drawn
        cv = ClientViewer(self, client)
        with self._lock:
            self.clients[client.client_id] = cv

    def _disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            cv = self.clients.pop(client.client_id, None)
        if cv is not None:
            cv.close()

    def _progress(self, message: str, fraction: float) -> None:
        with self._lock:
            cvs = list(self.clients.values())
        for cv in cvs:
            cv.controls.show_progress(message, fraction)

    def refresh_all(self) -> None:
        """Policies or episodes were added: every client updates its choices."""
        with self._lock:
            cvs = list(self.clients.values())
        for cv in cvs:
            cv.refresh_lists()

    def stop(self) -> None:
        with self._lock:
            cvs = list(self.clients.values())
            self.clients.clear()
        for cv in cvs:
            cv.close()
        self.server.stop()
