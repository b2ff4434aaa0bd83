"""Status and page routes: health, links, the API docs (swagger-ui served locally, no CDN), the
landing page and its static files.

    GET  /api/health                          status, versions, what is loaded, progress, URLs
    GET  /api/links                           where the viewer, docs and recordings are
    GET  /docs, /openapi.json                 API docs
    GET  /                                    the landing page (static/index.html)
    GET  /static/{name}                       its assets
"""

from __future__ import annotations

import mimetypes
from pathlib import Path

from fastapi import APIRouter
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response

from ..backends import backend_report
from ..errors import NotFound
from .deps import ConfigDep, SessionDep, ok
from .models import HealthOut, LinksOut

STATIC = Path(__file__).resolve().parent.parent.parent / "static"

router = APIRouter()


@router.get("/api/health", tags=["status"], response_model=HealthOut)
def health(session: SessionDep, cfg: ConfigDep) -> JSONResponse:
    """Liveness and what is loaded."""
    s = session.summary()
    with session.lock:
        loaded = {n: e.policy for n, e in session.policies.items() if e.policy is not None}
    return ok({"status": "ok", "version": cfg.version, "policies": len(s["policies"]), "episodes": s["episodes"],
               "viewer_url": cfg.viewer_url, "token_required": cfg.token is not None,
               "progress": s["progress"], "messages": s["messages"], "cache": s["cache"],
               "data_roots": s["data_roots"],
               "head_backend": backend_report(session.head_backend, session.device, loaded)})


@router.get("/docs", include_in_schema=False)
def docs() -> HTMLResponse:
    # a token-protected server: the page was opened once with ?token= (now a cookie), or sends the header
    return get_swagger_ui_html(openapi_url="/openapi.json", title="StereoPatch Workbench API",
                               swagger_js_url="/_swagger/swagger-ui-bundle.js",
                               swagger_css_url="/_swagger/swagger-ui.css",
                               swagger_favicon_url="/static/favicon.svg")


@router.get("/_swagger/{name}", include_in_schema=False)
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


@router.get("/", include_in_schema=False)
def landing() -> Response:
    p = STATIC / "index.html"
    if not p.is_file():
        return HTMLResponse("<h1>StereoPatch Workbench</h1><p>static/index.html is missing.</p>")
    return FileResponse(p, media_type="text/html")


@router.get("/static/{name}", include_in_schema=False)
def static(name: str) -> Response:
    p = (STATIC / name).resolve()
    if p.parent != STATIC or not p.is_file():
        raise NotFound(f"no static file {name!r}")
    return FileResponse(p, media_type=mimetypes.guess_type(p.name)[0] or "application/octet-stream")


@router.get("/api/links", tags=["status"], response_model=LinksOut)
def links(cfg: ConfigDep) -> JSONResponse:
    """Where the viewer, docs and recordings are (the landing page reads this)."""
    return ok({"viewer": cfg.viewer_url, "viewer_proxy": "/viewer/" if cfg.viewer_html else None,
               "docs": "/docs", "openapi": "/openapi.json", "recordings": "/api/recordings",
               "token_required": cfg.token is not None})
