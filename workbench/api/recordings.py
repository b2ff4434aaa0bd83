"""Recording routes: rerun ``.rrd`` exports of an episode with a policy's predictions.

    GET  /api/recordings      POST {policy, episode, patch?, start?, stop?, overwrite?}   exported recordings / export one
                                              (never replaces an earlier one unless overwrite: the next free id)
    GET  /api/recordings/{id}.rrd             the file
    GET  /api/recordings/{id}/viewer          rerun's web viewer on it (?json=true: its URL)
    GET  /rerun/, /rerun/{file}               rerun's web viewer itself (workbench/rerun_web.py), served
                                              with a policy that keeps every request on this origin
"""

from __future__ import annotations

from typing import Optional

from fastapi import APIRouter, Request
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse, Response
from pydantic import Field

from ..errors import NotFound, SessionError
from .deps import Body, ConfigDep, RecordingPath, SessionDep, guarded, ok
from .models import RecordingOut, RecordingsOut, UrlOut, responses

router = APIRouter(tags=["recordings"])


class RecordingBody(Body):
    policy: Optional[str] = Field(None, max_length=256)
    episode: str = Field(min_length=1, max_length=512)
    patch: Optional[list[int]] = Field(None, min_length=2, max_length=2)
    start: int = Field(0, ge=0)
    stop: Optional[int] = Field(None, ge=1)
    overwrite: bool = Field(False, description="replace the recording of the same policy, episode and patch; "
                                               "without it an existing recording is kept and this one gets "
                                               "the next free id (<id>-2, <id>-3, ...)")


@router.get("/api/recordings", response_model=RecordingsOut)
def recordings(session: SessionDep) -> JSONResponse:
    return ok({"recordings": session.list_recordings()})


@router.post("/api/recordings", status_code=201, response_model=RecordingOut, responses=responses(
    404, 422, 429, rules={400: "an empty frame range (start >= stop, or start past the episode's last frame)"}))
def make_recording(body: RecordingBody, session: SessionDep) -> JSONResponse:
    """Export an episode (frames start..stop) with a policy's predictions to a rerun .rrd file."""
    n = session.frames(body.episode)
    stop = n if body.stop is None else min(body.stop, n)
    if body.start >= stop:
        raise SessionError(f"empty frame range {body.start}..{stop} (the episode has {n} frames)")
    patch = tuple(body.patch) if body.patch else None
    rec = guarded(lambda: session.export_recording(body.policy, body.episode, patch=patch,
                                                   frames=range(body.start, stop), overwrite=body.overwrite))
    rec.pop("path", None)
    return ok({**rec, "url": f"/api/recordings/{rec['id']}.rrd", "viewer": f"/api/recordings/{rec['id']}/viewer"},
              201)


@router.get("/api/recordings/{rid}.rrd", response_class=FileResponse,
            responses={200: {"content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
                             "description": "the .rrd file"}, **responses(400, 404)})
def recording_file(rid: RecordingPath, session: SessionDep) -> FileResponse:
    return FileResponse(session.recording_file(rid), media_type="application/octet-stream", filename=f"{rid}.rrd")


@router.get("/api/recordings/{rid}/viewer", response_model=UrlOut,
            responses={303: {"description": "to rerun's web viewer (without ?json=true)"},
                       **responses(400, 404, 422, 503)})
def recording_viewer(rid: RecordingPath, request: Request, session: SessionDep, cfg: ConfigDep,
                     json: bool = False) -> Response:  # noqa: A002 - ?json=true
    """rerun's web viewer on the recording (served by this server under ``/rerun/``): go there."""
    session.recording_file(rid)
    viewer = cfg.rerun_viewer
    if viewer is None:
        raise SessionError("rerun's web viewer is not available in this server")
    # the viewer fetches the file without cookies: a token-protected server adds its download key
    key = f"?key={cfg.access.recording_key(rid)}" if cfg.access is not None and cfg.token is not None else ""
    try:
        url = viewer.url(f"{str(request.base_url).rstrip('/')}/api/recordings/{rid}.rrd{key}")
    except RuntimeError as e:
        return JSONResponse({"detail": str(e)}, status_code=503)
    return ok({"url": url}) if json else RedirectResponse(url, status_code=303)


@router.get("/rerun/", include_in_schema=False)
@router.get("/rerun/{name}", include_in_schema=False)
def rerun_asset(cfg: ConfigDep, name: str = "index.html") -> Response:
    """rerun's web viewer (files copied from the rerun binary; the page may talk to this origin only)."""
    from ..rerun_web import CSP, MEDIA

    viewer = cfg.rerun_viewer
    try:
        p = viewer.asset(name) if viewer is not None else None
    except RuntimeError as e:
        return JSONResponse({"detail": str(e)}, status_code=503)
    if p is None:
        raise NotFound(f"no file {name!r} in rerun's web viewer")
    return FileResponse(p, media_type=MEDIA.get(p.suffix, "application/octet-stream"),
                        headers={"Content-Security-Policy": CSP, "Cache-Control": "no-store"})
