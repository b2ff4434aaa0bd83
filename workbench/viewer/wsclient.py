"""A headless viewer client that speaks viser's websocket protocol like the browser does (for the
benchmark and tests): it registers with a camera message, decodes the server's frames (zstd msgpack
+ binary buffers), tracks GUI elements by label and markdown contents by uuid, the point clouds of
the 3-D scene by node name, and sends GUI value updates the way a slider drag does."""

from __future__ import annotations

import asyncio
import time
from typing import Any

import msgspec
import numpy as np
import viser
import zstandard
from websockets.asyncio.client import connect


class HeadlessViewer:
    """``async with HeadlessViewer(url) as v: await v.set("Frame", 3); await v.wait_markdown("ready t=3")``."""

    def __init__(self, url: str):
        self.url = url
        self.labels: dict[str, str] = {}  # GUI label -> uuid (first element with that label)
        self.markdown: dict[str, str] = {}  # uuid -> content
        self.html: dict[str, str] = {}  # uuid -> content of HTML elements
        self.plotly: dict[str, str] = {}  # uuid -> the figure JSON of plotly elements
        self.scripts = 0  # scripts the server ran in the page (the click relay, plotly.js)
        self.environment_maps: list[Any] = []  # the hdri_data of each environment-map message (None: off)
        self.html_log: list[tuple[float, str]] | None = None  # set to [] to record (wall time, content) of HTML updates
        self.clouds: dict[str, dict[str, Any]] = {}  # scene node name -> props of a point cloud (updates merged)
        self.nodes: dict[str, bool] = {}  # scene node name (any kind) -> whether it is visible
        self.gui_props: dict[str, dict[str, Any]] = {}  # uuid -> GUI element props (updates merged)
        self._changed = asyncio.Event()
        self._zstd = zstandard.ZstdDecompressor()
        self._ws: Any = None
        self._task: asyncio.Task | None = None
        self.messages = 0
        self.bytes = 0
        self.log: list[tuple[float, str]] | None = None  # set to [] to record (time, content) of markdown updates

    async def __aenter__(self) -> "HeadlessViewer":
        self._ws = await connect(self.url, subprotocols=[f"viser-v{viser.__version__}"], max_size=256 << 20,
                                 compression=None)
        cam = {"type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0), "position": (0.6, -0.8, 0.7),
               "fov": 0.75, "near": 0.01, "far": 100.0, "image_height": 720, "image_width": 1280,
               "look_at": (0.0, 0.0, 0.0), "up_direction": (0.0, 0.0, 1.0)}
        await self._ws.send(msgspec.msgpack.encode(cam))
        self._task = asyncio.ensure_future(self._recv())
        return self

    async def __aexit__(self, *exc: Any) -> None:
        if self._task is not None:
            self._task.cancel()
        await self._ws.close()

    def _decode(self, raw: bytes) -> list[dict]:
        n_inner = int.from_bytes(raw[0:8], "little")
        n_comp = int.from_bytes(raw[8:16], "little")
        inner = msgspec.msgpack.decode(self._zstd.decompress(raw[16:16 + n_comp], max_output_size=n_inner))
        # numpy arrays travel as raw buffers after the msgpack (each 8-byte aligned), referenced by
        # {"__binary_index": i, "dtype": ...} placeholders: put the arrays back in their place
        bufs, off = [], 16 + n_comp
        for n in inner.get("binaryBufferLengths") or ():
            off += (8 - off % 8) % 8
            bufs.append(raw[off:off + n])
            off += n

        def fill(x: Any) -> Any:
            if isinstance(x, dict):
                if "__binary_index" in x and "dtype" in x:
                    return np.frombuffer(bufs[x["__binary_index"]], np.dtype(x["dtype"]))
                return {k: fill(v) for k, v in x.items()}
            if isinstance(x, list):
                return [fill(v) for v in x]
            return x

        return [fill(m) for m in inner["messages"]] if bufs else list(inner["messages"])

    async def _recv(self) -> None:
        async for raw in self._ws:
            if not isinstance(raw, bytes):
                continue
            self.bytes += len(raw)
            for m in self._decode(raw):
                self.messages += 1
                t = m.get("type", "")
                props = m.get("props") or {}
                if t.startswith("Gui") and t.endswith("Message") and "label" in props:
                    self.labels.setdefault(props["label"], m["uuid"])
                    self.gui_props[m["uuid"]] = dict(props)
                elif t == "GuiUpdateMessage" and m.get("uuid") in self.gui_props:
                    self.gui_props[m["uuid"]].update(m.get("updates") or {})
                self._track_scene(t, m, props)
                if t == "RunJavascriptMessage":
                    self.scripts += 1
                if t == "EnvironmentMapMessage":
                    self.environment_maps.append(m.get("hdri_data"))
                if t == "GuiPlotlyMessage":
                    self.plotly[m["uuid"]] = props.get("_plotly_json_str", "")
                elif t == "GuiUpdateMessage" and "_plotly_json_str" in (m.get("updates") or {}):
                    self.plotly[m["uuid"]] = m["updates"]["_plotly_json_str"]
                if t == "GuiHtmlMessage":
                    self.html[m["uuid"]] = props.get("content", "")
                elif t == "GuiUpdateMessage" and "content" in (m.get("updates") or {}) and m["uuid"] in self.html:
                    self.html[m["uuid"]] = m["updates"]["content"]
                    if self.html_log is not None:
                        self.html_log.append((time.time(), m["updates"]["content"]))
                if t == "GuiMarkdownMessage":  # viser sends markdown as the private prop "_markdown"
                    self.markdown[m["uuid"]] = props.get("_markdown", "")
                elif t == "GuiUpdateMessage" and "_markdown" in (m.get("updates") or {}):
                    if m["uuid"] in self.markdown:
                        self.markdown[m["uuid"]] = m["updates"]["_markdown"]
                        if self.log is not None:
                            self.log.append((time.monotonic(), m["updates"]["_markdown"]))
            self._changed.set()

    def _track_scene(self, t: str, m: dict, props: dict) -> None:
        name = m.get("name")
        if isinstance(name, str) and not t.startswith("Gui"):
            if t == "SetSceneNodeVisibilityMessage":
                self.nodes[name] = bool(m.get("visible"))
            elif t == "RemoveSceneNodeMessage":
                self.nodes.pop(name, None)
            elif "props" in m:  # a node added (viser sends its visibility afterwards when hidden)
                self.nodes[name] = True
        if t == "PointCloudMessage":
            self.clouds[name] = {**props, "visible": True}
        elif name not in self.clouds:
            return
        elif t == "SceneNodeUpdateMessage":
            self.clouds[name].update(m.get("updates") or {})
        elif t == "SetSceneNodeVisibilityMessage":
            self.clouds[name]["visible"] = bool(m.get("visible"))
        elif t == "RemoveSceneNodeMessage":
            del self.clouds[name]

    def cloud(self, name: str) -> tuple[np.ndarray, np.ndarray] | None:
        """The points ``(N, 3) float32`` and colours ``(N, 3) uint8`` of the point cloud ``name`` as the
        browser holds them (None: no such node, or removed)."""
        c = self.clouds.get(name)
        if c is None:
            return None
        pts = np.asarray(c["points"]).reshape(-1, 3).astype(np.float32)
        col = np.asarray(c["colors"], np.uint8).reshape(-1)
        return pts, (np.tile(col, (len(pts), 1)) if col.size == 3 else col.reshape(-1, 3))

    def value(self, label: str) -> Any:
        """The last known props of the GUI element labelled ``label`` (value, disabled, ...)."""
        return self.gui_props.get(self.labels.get(label, ""), {})

    async def wait(self, predicate: Any, timeout: float = 30.0) -> float:
        """Wait until ``predicate(self)`` holds; returns the monotonic time it first held."""
        end = time.monotonic() + timeout
        while True:
            if predicate(self):
                return time.monotonic()
            left = end - time.monotonic()
            if left <= 0:
                raise TimeoutError("the viewer did not reach the expected state in time")
            self._changed.clear()
            try:
                await asyncio.wait_for(self._changed.wait(), left)
            except asyncio.TimeoutError:
                pass

    def has_html(self, text: str) -> bool:
        return any(text in c for c in self.html.values())

    def has_markdown(self, text: str) -> bool:
        return any(text in c for c in self.markdown.values())

    async def wait_markdown(self, text: str, timeout: float = 30.0) -> float:
        return await self.wait(lambda v: v.has_markdown(text), timeout)

    async def set(self, label: str, value: Any) -> None:
        """Send a GUI value update for the element labelled ``label`` (as the browser does)."""
        await self.wait(lambda v: label in v.labels)
        msg = {"type": "GuiUpdateMessage", "uuid": self.labels[label], "updates": {"value": value}}
        await self._ws.send(msgspec.msgpack.encode(msg))


def _ready(v: HeadlessViewer, t: int, episode: str | None = None) -> bool:
    """The status line says every panel shows frame ``t`` (of ``episode``, when given)."""
    end = f"ready t={int(t)}"
    return any(c.rstrip().endswith(end) and (episode is None or f"{episode} frame " in c) for c in v.markdown.values())


async def frame_change_ms(url: str, frames: list[int], *, episode: str | None = None, first_timeout: float = 180.0,
                          timeout: float = 120.0) -> list[float]:
    """Frame-change latency as a browser sees it: connect one headless client to the viewer at ``url``,
    wait for its first complete frame (switching to ``episode`` first when given), then move the
    frame slider to each of ``frames`` in turn and time, in milliseconds, how long until the status
    line says ``ready t=<frame>``, i.e. every panel has drawn that frame."""
    out = []
    async with HeadlessViewer(url) as v:
        await v.wait(lambda v: any("ready t=" in c for c in v.markdown.values()), first_timeout)
        if episode is not None:
            await v.set("Episode", episode)
            await v.wait(lambda v: _ready(v, 0, episode), first_timeout)  # a new episode opens at frame 0
        for t in frames:
            t0 = time.monotonic()
            await v.set("Frame", int(t))
            t1 = await v.wait(lambda v, t=t: _ready(v, t, episode), timeout)
            out.append((t1 - t0) * 1e3)
    return out
