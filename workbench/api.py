"""The HTTP API (FastAPI app factory; the only fastapi import besides the server entry).

``create_app(session, ApiConfig(...))`` serves, JSON out (schemas in docs/app.md):

    GET  /api/health                          status, versions, what is loaded, progress, URLs
    GET  /api/policies        POST {path}     registered policies / register one (path inside a data root)
    GET  /api/episodes        POST {path}     registered episodes / register a folder of them
    GET  /api/episodes/{id}                   one episode's summary
    GET  /api/episodes/{id}/frames/{t}        a frame: state, action, camera, timestamp, image links
                                              (?policy=NAME adds the predicted chunk)
    GET  /api/episodes/{id}/frames/{t}/{rgb|right|wrist|depth|depth_color}.png
    POST /api/diagnostics/attention | swap | saliency | support | profile
    GET  /api/recordings      POST {policy, episode, patch?, frames?}   exported .rrd recordings
    GET  /api/recordings/{id}.rrd             the file;  GET /api/recordings/{id}/viewer: rerun's web viewer
    POST /api/rollout/start | pause | resume | step | stop | estop | clear_estop,  GET /api/rollout/status
                                              live rollouts (workbench/rollout/service.py)
    GET  /docs, /openapi.json                 API docs (swagger-ui served locally, no CDN)
    GET  /                                    the landing page (static/)
    GET  /viewer/, WS /viewer/ws              the viser viewer through a token-checked proxy

Every request body is validated (unknown fields, wrong types and out-of-range values get 422 with
a readable ``message``); user errors get 4xx with ``detail`` (never a stack trace); paths resolve
only inside the session's data roots. With a token configured every request needs it: header
``Authorization: Bearer T`` or ``X-Workbench-Token: T``, query ``?token=T``, or the cookie set when a
page was opened with ``?token=T``; the websocket proxy checks it too.
"""

from __future__ import annotations

import asyncio
import hmac
import math
import mimetypes
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal, Optional
from urllib.parse import parse_qs

import numpy as np
from fastapi import FastAPI, Request, WebSocket
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, RedirectResponse, Response
from pydantic import BaseModel, ConfigDict, Field, field_validator

from .session import NotFound, Session, SessionError

STATIC = Path(__file__).resolve().parent.parent / "static"
TOKEN_COOKIE = "workbench_token"
MAX_BODY = 1 << 20  # bytes; requests are small JSON objects


@dataclass
class ApiConfig:
    """What the API needs besides the Session: the token (None: no check), the viewer's URL and
    internal port (for links and the proxy), a function returning viser's client HTML, and a
    factory for rerun's web viewer (``url(rrd_path) -> str``)."""

    token: str | None = None
    viewer_url: str | None = None
    viewer_port: int | None = None
    viewer_html: Callable[[], bytes] | None = None
    rerun_viewer: Any = None
    version: str = ""
    extras: dict[str, Any] = field(default_factory=dict)


# ----------------------------------------------------------------------------------------------
# JSON helpers


def jsonable(x: Any) -> Any:
    """numpy and non-finite floats made JSON-safe (NaN/inf -> None)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, Path):
        return str(x)
    return x


def ok(data: Any, status: int = 200) -> JSONResponse:
    return JSONResponse(jsonable(data), status_code=status)


# ----------------------------------------------------------------------------------------------
# request bodies


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


class PathBody(_Body):
    path: str = Field(min_length=1, max_length=4096, description="a folder inside one of the data roots")


class FrameRef(_Body):
    episode: str = Field(min_length=1, max_length=512, description="episode id (see GET /api/episodes)")
    frame: int = Field(ge=0, description="frame index")


class AttentionBody(_Body):
    policy: str = Field(min_length=1, max_length=256)
    episode: str = Field(min_length=1, max_length=512)
    frame: int = Field(0, ge=0)
    row: Optional[int] = Field(None, ge=0, description="query patch row (default: centre)")
    col: Optional[int] = Field(None, ge=0, description="query patch column (default: centre)")
    u: Optional[float] = Field(None, description="pick the patch under pixel column u (with v)")
    v: Optional[float] = Field(None, description="pixel row v (with u)")
    maps: bool = Field(False, description="include the (blocks, heads, H_p, W_p) maps and bias maps")
    points: bool = Field(False, description="include the attended depth cells as world points")
    block: int = Field(0, ge=0)
    head: Optional[int] = Field(None, ge=0, description="head for points (default: mean over heads)")


class SwapBody(_Body):
    policy: str = Field(min_length=1, max_length=256)
    base: Optional[FrameRef] = None
    donor: Optional[FrameRef] = None
    auto: bool = Field(False, description="automatic stack_extract pairs over all loaded episodes")
    k: int = Field(10, ge=1, le=1000)
    units: Literal["normalized", "raw"] = "normalized"
    seed: int = Field(0, ge=0)
    max_pairs: int = Field(64, ge=1, le=4096)
    chunks: bool = Field(True, description="single pair: include the three predicted chunks")


class SaliencyBody(_Body):
    policy: str = Field(min_length=1, max_length=256)
    episode: str = Field(min_length=1, max_length=512)
    frame: int = Field(0, ge=0)
    maps: bool = False


class SupportBody(_Body):
    policies: list[str] = Field(min_length=1, max_length=16)
    episode: str = Field(min_length=1, max_length=512)
    frame: int = Field(0, ge=0)
    box: list[float] = Field(min_length=4, max_length=4, description="u0 v0 u1 v1 in image pixels (edges)")
    k: float = Field(3.0, ge=0, le=100)
    ring: int = Field(1, ge=1, le=20)
    maps: bool = False

    @field_validator("box")
    @classmethod
    def _box(cls, b: list[float]) -> list[float]:
        if not all(math.isfinite(x) for x in b):
            raise ValueError("box values must be finite")
        if not (b[2] > b[0] and b[3] > b[1]):
            raise ValueError("box must have u1 > u0 and v1 > v0")
        return b


class ProfileBody(_Body):
    policy: str = Field(min_length=1, max_length=256)
    episode: Optional[str] = Field(None, max_length=512)
    frame: int = Field(0, ge=0)
    reps: int = Field(20, ge=1, le=1000)
    warmup: int = Field(3, ge=0, le=100)
    hz: float = Field(30.0, gt=0, le=10000)


class RecordingBody(_Body):
    policy: Optional[str] = Field(None, max_length=256)
    episode: str = Field(min_length=1, max_length=512)
    patch: Optional[list[int]] = Field(None, min_length=2, max_length=2)
    start: int = Field(0, ge=0)
    stop: Optional[int] = Field(None, ge=1)


# ----------------------------------------------------------------------------------------------
# token


def _token_of(headers: dict[str, str], query: str, cookies: str) -> str | None:
    auth = headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        return auth[7:].strip()
    if headers.get("x-workbench-token"):
        return headers["x-workbench-token"]
    q = parse_qs(query).get("token")
    if q:
        return q[0]
    for part in cookies.split(";"):
        k, _, v = part.strip().partition("=")
        if k == TOKEN_COOKIE:
            return v
    return None


class TokenGuard:
    """Pure ASGI middleware: every HTTP request and websocket needs the token; a page opened with
    ``?token=`` gets it as an HttpOnly cookie so its own assets load. Also caps request bodies."""

    def __init__(self, app: Any, token: str | None):
        self.app, self.token = app, token

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        if scope["type"] == "http":
            try:
                if int(headers.get("content-length", "0") or 0) > MAX_BODY:
                    return await _plain(send, 413, {"detail": f"request body over {MAX_BODY} bytes"})
            except ValueError:
                return await _plain(send, 400, {"detail": "bad Content-Length"})
        if self.token is None:
            return await self.app(scope, receive, send)
        query = scope.get("query_string", b"").decode("latin-1")
        got = _token_of(headers, query, headers.get("cookie", ""))
        if got is None or not hmac.compare_digest(got.encode(), self.token.encode()):
            if scope["type"] == "websocket":
                await receive()  # websocket.connect
                return await send({"type": "websocket.close", "code": 4401})
            return await _plain(send, 401, {"detail": "this workbench needs its token: header 'Authorization: Bearer "
                                                      "TOKEN' or 'X-Workbench-Token', or '?token=TOKEN'"})
        if scope["type"] == "http" and "token=" in query:
            async def send_cookie(msg: dict) -> None:
                if msg["type"] == "http.response.start":
                    msg = dict(msg)
                    msg["headers"] = list(msg.get("headers", [])) + [
                        (b"set-cookie", f"{TOKEN_COOKIE}={self.token}; HttpOnly; SameSite=Strict; Path=/".encode())]
                await send(msg)

            return await self.app(scope, receive, send_cookie)
        return await self.app(scope, receive, send)


async def _plain(send: Callable, status: int, body: dict) -> None:
    import json

    data = json.dumps(body).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(data)).encode())]})
    await send({"type": "http.response.body", "body": data})


# ----------------------------------------------------------------------------------------------
# the app


def _png(img: np.ndarray) -> bytes:
    import cv2

    a = np.asarray(img)
    if a.ndim == 3:
        a = a[..., ::-1]  # RGB -> BGR for OpenCV
    ok_, buf = cv2.imencode(".png", np.ascontiguousarray(a))
    if not ok_:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def _patch_for(body: AttentionBody, grid: tuple[int, int], hw: tuple[int, int]) -> tuple[int, int]:
    from stereopatch.geometry import pixel_to_cell

    if (body.u is None) != (body.v is None):
        raise SessionError("give both u and v (a pixel), or neither")
    if body.u is not None:
        H, W = hw
        if not (-0.5 <= body.u <= W - 0.5 and -0.5 <= body.v <= H - 0.5):
            raise SessionError(f"pixel ({body.u}, {body.v}) is outside the {W}x{H} image")
        r, c = pixel_to_cell(body.u, body.v, hw, grid)
        return int(r), int(c)
    r = grid[0] // 2 if body.row is None else body.row
    c = grid[1] // 2 if body.col is None else body.col
    if not (0 <= r < grid[0] and 0 <= c < grid[1]):
        raise SessionError(f"patch ({r}, {c}) is outside the {grid[0]}x{grid[1]} patch grid "
                           f"(rows 0..{grid[0] - 1}, cols 0..{grid[1] - 1})")
    return r, c


def create_app(session: Session, config: ApiConfig | None = None) -> FastAPI:
    """The FastAPI app over ``session`` (see the module docstring)."""
    cfg = config or ApiConfig()
    # openapi 3.0.2: the swagger-ui shipped in swagger-ui-bundle (4.15) renders 3.0 documents only
    app = FastAPI(title="StereoPatch Workbench API", version=cfg.version or "0", docs_url=None, redoc_url=None,
                  description="Inspect StereoPatch policies on recorded episodes: attention, swaps, saliency, "
                              "support, latency. JSON out; images as PNG.")
    app.openapi_version = "3.0.2"
    app.add_middleware(TokenGuard, token=cfg.token)
    state: dict[str, Any] = {"rerun": cfg.rerun_viewer}

    @app.exception_handler(SessionError)
    async def _session_error(_: Request, e: SessionError) -> JSONResponse:
        return JSONResponse({"detail": str(e)}, status_code=getattr(e, "status", 400))

    @app.exception_handler(RequestValidationError)
    async def _invalid(_: Request, e: RequestValidationError) -> JSONResponse:
        errs = e.errors()
        msg = "; ".join(f"{'.'.join(str(p) for p in er.get('loc', ()))}: {er.get('msg')}" for er in errs[:8])
        return JSONResponse({"detail": jsonable([{k: v for k, v in er.items() if k in ("loc", "msg", "type")}
                                                 for er in errs]), "message": msg}, status_code=422)

    def guarded(fn: Callable[[], Any]) -> Any:
        """Map the engine's input errors to 400 (SessionError keeps its own status)."""
        try:
            return fn()
        except SessionError:
            raise
        except (ValueError, IndexError, KeyError) as e:
            raise SessionError(e.args[0] if isinstance(e, KeyError) and e.args else str(e)) from None

    # -- health, lists ---------------------------------------------------------------------------

    @app.get("/api/health", tags=["status"])
    def health() -> JSONResponse:
        """Liveness and what is loaded."""
        s = session.summary()
        return ok({"status": "ok", "version": cfg.version, "policies": len(s["policies"]), "episodes": s["episodes"],
                   "viewer_url": cfg.viewer_url, "token_required": cfg.token is not None,
                   "progress": s["progress"], "messages": s["messages"], "cache": s["cache"],
                   "data_roots": s["data_roots"]})

    @app.get("/api/policies", tags=["data"])
    def policies() -> JSONResponse:
        """Registered policy checkpoints (config summary; ``loaded`` once used)."""
        return ok({"policies": [session.policy_entry(n).to_dict() for n in session.policy_names()]})

    @app.post("/api/policies", tags=["data"], status_code=201)
    def add_policy(body: PathBody) -> JSONResponse:
        """Register a checkpoint folder inside a data root (it loads on first use)."""
        n = session.add_policy(body.path)
        _refresh()
        return ok({"name": n, **session.policy_entry(n).to_dict()}, 201)

    @app.get("/api/episodes", tags=["data"])
    def episodes() -> JSONResponse:
        """Registered episodes with frames, fps, task, calibration, outcome."""
        return ok({"episodes": [session.episode_entry(e).to_dict() for e in session.episode_ids()]})

    @app.post("/api/episodes", tags=["data"], status_code=201)
    def add_episodes(body: PathBody) -> JSONResponse:
        """Register every episode under a folder inside a data root."""
        ids = session.add_episodes(body.path)
        _refresh()
        return ok({"ids": ids}, 201)

    def _refresh() -> None:
        fn = cfg.extras.get("on_change")
        if fn is not None:
            fn()

    @app.get("/api/episodes/{episode_id}", tags=["data"])
    def episode(episode_id: str) -> JSONResponse:
        return ok(session.episode_entry(episode_id).to_dict())

    @app.get("/api/episodes/{episode_id}/frames/{t}", tags=["data"])
    def frame(episode_id: str, t: int, policy: Optional[str] = None) -> JSONResponse:
        """One frame: arrays as JSON, images as links to PNGs; ``?policy=`` adds its predicted chunk."""
        obs = session.observation(episode_id, t)
        base = f"/api/episodes/{episode_id}/frames/{t}"
        imgs = {"rgb": f"{base}/rgb.png", "wrist": f"{base}/wrist.png", "depth": f"{base}/depth.png",
                "depth_color": f"{base}/depth_color.png"}
        if obs.rgb_right is not None:
            imgs["right"] = f"{base}/right.png"
        out: dict[str, Any] = {
            "episode": episode_id, "frame": int(t), "frames": session.frames(episode_id),
            "timestamp": obs.timestamp, "state": obs.state, "image_hw": list(obs.rgb.shape[:2]),
            "wrist_hw": list(obs.wrist.shape[:2]),
            "camera": None if obs.camera is None else obs.camera.to_dict(),
            "action": obs.extras.get("action"), "missing": obs.extras.get("missing", []), "images": imgs,
            "depth_png": "16-bit PNG, millimetres, 0 = invalid"}
        if policy is not None:
            a = session.analysis(policy, episode_id, t)
            out["prediction"] = {"policy": policy, "actions": a.actions, "actions_normalized": a.actions_normalized,
                                 "timing_ms": a.timing}
        return ok(out)

    @app.get("/api/episodes/{episode_id}/frames/{t}/{image}.png", tags=["data"],
             responses={200: {"content": {"image/png": {}}}})
    def frame_image(episode_id: str, t: int, image: Literal["rgb", "right", "wrist", "depth", "depth_color"]
                    ) -> Response:
        """A frame's image as PNG (``depth``: 16-bit millimetres; ``depth_color``: colourised with a bar)."""
        obs = session.observation(episode_id, t)
        if image == "rgb":
            img = obs.rgb
        elif image == "right":
            if obs.rgb_right is None:
                raise NotFound(f"episode {episode_id!r} has no right image")
            img = obs.rgb_right
        elif image == "wrist":
            img = obs.wrist
        elif image == "depth":
            d = np.where(np.isfinite(obs.depth) & (obs.depth > 0), obs.depth, 0)
            img = np.clip(np.round(d * 1000.0), 0, 65535).astype(np.uint16)
        else:
            from .viewer.render import depth_with_colorbar

            img = depth_with_colorbar(obs.depth)[0]
        return Response(_png(img), media_type="image/png")

    # -- diagnostics -----------------------------------------------------------------------------

    @app.post("/api/diagnostics/attention", tags=["diagnostics"])
    def attention(body: AttentionBody) -> JSONResponse:
        """Cross-attention of one RGB patch: per block and head, statistics (and maps, points)."""
        obs = session.observation(body.episode, body.frame)
        a = session.analysis(body.policy, body.episode, body.frame)
        b = a.attention
        if b is None:
            raise SessionError(f"policy {body.policy!r} has no cross-attention (only StereoPatch fusion has "
                               "attention maps)")
        r, c = _patch_for(body, b.grid, obs.rgb.shape[:2])

        def run() -> dict[str, Any]:
            out = {"policy": body.policy, "episode": body.episode, "frame": body.frame, "blocks": b.blocks,
                   "heads_per_block": b.heads, "image_hw": list(obs.rgb.shape[:2]),
                   **b.patch(r, c).to_dict(include_maps=body.maps)}
            if body.maps:
                out["b_row"], out["b_col"] = b.b_row, b.b_col
            if body.points:
                if not b.has_points:
                    raise SessionError("this episode is uncalibrated: no 3-D points")
                out["points"] = {"block": body.block, "head": body.head,
                                 **b.points(r, c, body.block, body.head).to_dict()}
            return out

        return ok(guarded(run))

    @app.post("/api/diagnostics/saliency", tags=["diagnostics"])
    def saliency(body: SaliencyBody) -> JSONResponse:
        """Action-response saliency of the StereoPatch and wrist tokens of a frame."""
        a = session.analysis(body.policy, body.episode, body.frame)
        return ok({"policy": body.policy, "episode": body.episode, "frame": body.frame,
                   **a.saliency.to_dict(include_maps=body.maps)})

    @app.post("/api/diagnostics/swap", tags=["diagnostics"])
    def swap(body: SwapBody) -> JSONResponse:
        """RGB/depth input swap of one pair (base, donor), or the automatic stack_extract pairs."""
        if body.auto == (body.base is not None or body.donor is not None):
            raise SessionError("give either auto=true, or base and donor frames (exactly one of the two)")
        if body.auto:
            out = guarded(lambda: session.auto_swaps(body.policy, k=body.k, seed=body.seed, max_pairs=body.max_pairs))
            return ok({"mode": "auto", **out["summary"].to_dict(include_pairs=True), "planned": out["pairs"]})
        if body.base is None or body.donor is None:
            raise SessionError("a single swap needs both base and donor frames")
        out = guarded(lambda: session.swap(body.policy, (body.base.episode, body.base.frame),
                                           (body.donor.episode, body.donor.frame), k=body.k, units=body.units,
                                           seed=body.seed))
        d: dict[str, Any] = {"mode": "single", **out["result"].to_dict()}
        if body.chunks:
            d["chunks"] = out["chunks"]
        return ok(d)

    @app.post("/api/diagnostics/support", tags=["diagnostics"])
    def support(body: SupportBody) -> JSONResponse:
        """Patch-grid support of a box on each policy's grid (rho, coverage, N_eff)."""
        res = guarded(lambda: session.support(body.policies, body.episode, body.frame, body.box, k=body.k,
                                              ring=body.ring))
        return ok({"episode": body.episode, "frame": body.frame, "box": body.box, "k": body.k, "ring": body.ring,
                   "results": [r.to_dict(include_maps=body.maps) for r in res]})

    @app.post("/api/diagnostics/profile", tags=["diagnostics"])
    def profile(body: ProfileBody) -> JSONResponse:
        """Warm batch-1 latency per stage against a control-rate budget."""
        bud = guarded(lambda: session.profile(body.policy, body.episode, body.frame, reps=body.reps,
                                              warmup=body.warmup, control_hz=body.hz))
        return ok({"policy": body.policy, "budgets": [b.to_dict() for b in bud]})

    # -- recordings ------------------------------------------------------------------------------

    @app.get("/api/recordings", tags=["recordings"])
    def recordings() -> JSONResponse:
        return ok({"recordings": session.list_recordings()})

    @app.post("/api/recordings", tags=["recordings"], status_code=201)
    def make_recording(body: RecordingBody) -> JSONResponse:
        """Export an episode (frames start..stop) with a policy's predictions to a rerun .rrd file."""
        n = session.frames(body.episode)
        stop = n if body.stop is None else min(body.stop, n)
        if body.start >= stop:
            raise SessionError(f"empty frame range {body.start}..{stop} (the episode has {n} frames)")
        patch = tuple(body.patch) if body.patch else None
        rec = guarded(lambda: session.export_recording(body.policy, body.episode, patch=patch,
                                                       frames=range(body.start, stop)))
        rec.pop("path", None)
        return ok({**rec, "url": f"/api/recordings/{rec['id']}.rrd", "viewer": f"/api/recordings/{rec['id']}/viewer"},
                  201)

    @app.get("/api/recordings/{rid}.rrd", tags=["recordings"],
             responses={200: {"content": {"application/octet-stream": {}}}})
    def recording_file(rid: str) -> FileResponse:
        return FileResponse(session.recording_file(rid), media_type="application/octet-stream",
                            filename=f"{rid}.rrd")

    @app.get("/api/recordings/{rid}/viewer", tags=["recordings"])
    def recording_viewer(rid: str, json: bool = False) -> Response:  # noqa: A002 - ?json=true
        """Start rerun's web viewer (``rerun --serve-web --bind 127.0.0.1``) on the recording and go there."""
        path = session.recording_file(rid)
        viewer = state["rerun"]
        if viewer is None:
            raise SessionError("rerun's web viewer is not available in this server")
        try:
            url = viewer.url(path)
        except RuntimeError as e:
            return JSONResponse({"detail": str(e)}, status_code=503)
        return ok({"url": url}) if json else RedirectResponse(url, status_code=303)

    # -- docs, landing page, static --------------------------------------------------------------

    @app.get("/docs", include_in_schema=False)
    def docs(request: Request) -> HTMLResponse:
        q = f"?token={cfg.token}" if cfg.token and request.query_params.get("token") else ""
        return get_swagger_ui_html(openapi_url=f"/openapi.json{q}", title="StereoPatch Workbench API",
                                   swagger_js_url="/_swagger/swagger-ui-bundle.js",
                                   swagger_css_url="/_swagger/swagger-ui.css",
                                   swagger_favicon_url="/static/favicon.svg")

    @app.get("/_swagger/{name}", include_in_schema=False)
    def swagger_asset(name: str) -> Response:
        try:
            from swagger_ui_bundle import swagger_ui_path
        except ImportError:
            raise NotFound("swagger-ui-bundle is not installed") from None
        if name not in ("swagger-ui-bundle.js", "swagger-ui.css"):
            raise NotFound(f"no asset {name!r}")
        data = (Path(str(swagger_ui_path)) / name).read_bytes()
        return Response(data, media_type="application/javascript" if name.endswith(".js") else "text/css",
                        headers={"Cache-Control": "max-age=86400"})

    @app.get("/", include_in_schema=False)
    def landing() -> Response:
        p = STATIC / "index.html"
        if not p.is_file():
            return HTMLResponse("<h1>StereoPatch Workbench</h1><p>static/index.html is missing.</p>")
        return FileResponse(p, media_type="text/html")

    @app.get("/static/{name}", include_in_schema=False)
    def static(name: str) -> Response:
        p = (STATIC / name).resolve()
        if p.parent != STATIC or not p.is_file():
            raise NotFound(f"no static file {name!r}")
        return FileResponse(p, media_type=mimetypes.guess_type(p.name)[0] or "application/octet-stream")

    @app.get("/api/links", tags=["status"])
    def links() -> JSONResponse:
        """Where the viewer, docs and recordings are (the landing page reads this)."""
        return ok({"viewer": cfg.viewer_url, "viewer_proxy": "/viewer/" if cfg.viewer_html else None,
                   "docs": "/docs", "openapi": "/openapi.json", "recordings": "/api/recordings",
                   "token_required": cfg.token is not None})

    # -- the viewer through a proxy (for token-protected, non-loopback serving) ------------------

    @app.get("/viewer/", include_in_schema=False)
    def viewer_page() -> Response:
        if cfg.viewer_html is None:
            raise NotFound("no viewer in this server")
        return Response(cfg.viewer_html(), media_type="text/html")

    @app.websocket("/viewer/ws")
    async def viewer_ws(ws: WebSocket) -> None:
        if cfg.viewer_port is None:
            await ws.close(code=4404)
            return
        from websockets.asyncio.client import connect

        protos = [p.strip() for p in ws.headers.get("sec-websocket-protocol", "").split(",") if p.strip()]
        proto = next((p for p in protos if p.startswith("viser-v")), None)
        try:
            upstream = await connect(f"ws://127.0.0.1:{cfg.viewer_port}", subprotocols=[proto] if proto else None,
                                     max_size=64 << 20, compression=None)
        except OSError:
            await ws.close(code=1011)
            return
        await ws.accept(subprotocol=proto)

        async def down() -> None:
            async for msg in upstream:
                if isinstance(msg, bytes):
                    await ws.send_bytes(msg)
                else:
                    await ws.send_text(msg)

        async def up() -> None:
            while True:
                m = await ws.receive()
                if m["type"] == "websocket.disconnect":
                    return
                if m.get("bytes") is not None:
                    await upstream.send(m["bytes"])
                elif m.get("text") is not None:
                    await upstream.send(m["text"])

        tasks = [asyncio.ensure_future(down()), asyncio.ensure_future(up())]
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for t in tasks:
                t.cancel()
            await upstream.close()
            try:
                await ws.close()
            except RuntimeError:
                pass

    # -- live rollouts: endpoints defined in workbench/rollout/service.py (issue 8) --------------
    from .rollout.service import api_routes

    for path, method, endpoint in api_routes(session, on_change=cfg.extras.get("on_change")):
        app.add_api_route(path, endpoint, methods=[method], tags=["rollout"])

    return app
