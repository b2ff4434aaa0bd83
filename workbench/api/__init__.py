"""The HTTP API (FastAPI): ``create_app(session, ApiConfig(...))`` -> the app, JSON out (schemas in
docs/app.md). The only package that imports fastapi, besides the ``workbench serve`` entry point.

One router per concern, each in its own module (the routes are listed in each module's docstring):

    data.py          /api/policies, /api/episodes, frames and their PNG images
    diagnostics.py   /api/diagnostics/{attention, swap, saliency, support, profile}
    recordings.py    /api/recordings: rerun .rrd exports, the files, rerun's web viewer
    rollout.py       /api/rollout/*: live rollouts (workbench/rollout/service.py)
    viewer_proxy.py  /viewer/, WS /viewer/ws: the viser viewer through a token-checked relay
    studies.py       /api/studies: study reports, plots, a cell's episodes, opening one
    site.py          /api/health, /api/links, /docs, /openapi.json, the landing page and static files

Routes receive the Session, the ApiConfig and the rollout service as typed dependencies
(``deps.py``). Every request body is validated (unknown fields, wrong types and out-of-range values
get 422 with a readable ``message``); user errors get 4xx with ``detail`` (never a stack trace;
invalid or damaged data: 422, missing 404, not allowed 403, mapped in ``errors.from_data_error``);
paths resolve only inside the session's data roots. Every request and websocket passes the gate
of ``auth.py`` first: Host allow-list, Origin checks and the token (``workbench/access.py``), the
body-size cap (also for chunked bodies).
"""

from __future__ import annotations

import dataclasses

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from stereopatch.core.jsonsafe import jsonable
from stereopatch.core.validation import DataError

from ..access import AccessPolicy
from ..errors import SessionError, from_data_error
from ..rollout.service import service_for
from ..session import Session
from . import closed_loop, data, diagnostics, exports, gallery, openapi, recordings, rollout, site, studies, viewer_proxy
from .auth import Guard
from .deps import ApiConfig

__all__ = ["ApiConfig", "create_app"]


async def _session_error(_: Request, e: SessionError) -> JSONResponse:
    return JSONResponse({"detail": str(e)}, status_code=getattr(e, "status", 400))


async def _data_error(req: Request, e: DataError) -> JSONResponse:
    """Damaged or invalid data that reached a route: 422 / 404 / 403 by its kind (errors.py)."""
    return await _session_error(req, from_data_error(e))


async def _invalid(_: Request, e: RequestValidationError) -> JSONResponse:
    errs = e.errors()
    msg = "; ".join(f"{'.'.join(str(p) for p in er.get('loc', ()))}: {er.get('msg')}" for er in errs[:8])
    return JSONResponse({"detail": jsonable([{k: v for k, v in er.items() if k in ("loc", "msg", "type")}
                                             for er in errs]), "message": msg}, status_code=422)


def create_app(session: Session, config: ApiConfig | None = None) -> FastAPI:
    """The FastAPI app over ``session`` (see the module docstring)."""
    cfg = config or ApiConfig()
    access = cfg.access if cfg.access is not None else AccessPolicy(token=cfg.token)
    cfg = dataclasses.replace(cfg, access=access, token=access.token)
    app = FastAPI(title="StereoPatch Workbench API", version=cfg.version or "0", docs_url=None, redoc_url=None,
                  description="Inspect StereoPatch policies on recorded episodes: attention, swaps, saliency, "
                              "support, latency. JSON out; images as PNG.")
    app.openapi = lambda: openapi.document(app)  # OpenAPI 3.0.3, every status code (openapi.py)
    app.add_middleware(Guard, access=access)
    app.add_exception_handler(SessionError, _session_error)
    app.add_exception_handler(DataError, _data_error)
    app.add_exception_handler(RequestValidationError, _invalid)
    rollouts = service_for(session)
    if cfg.extras.get("on_change") is not None:
        rollouts.on_change("api", cfg.extras["on_change"])
    app.state.session, app.state.api_config, app.state.rollouts = session, cfg, rollouts
    for module in (site, data, diagnostics, recordings, viewer_proxy, rollout, studies, gallery, closed_loop, exports):
        app.include_router(module.router)
    return app
