"""Recording routes: rerun ``.rrd`` exports of an episode with a policy's predictions.

    GET  /api/recordings      POST {policy, episode, patch?, start?, stop?}   exported recordings / export one
    GET  /api/recordings/{id}.rrd             the file
    GET  /api/recordings/{id}/viewer          rerun's web viewer on it (bound to 127.0.0.1; ?json=true: its URL)
"""

from __future__ import annotations

from typing import Optional

from fastapi import APIRouter
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse, Response
from pydantic import Field

from ..errors import SessionError
from .deps import Body, ConfigDep, SessionDep, guarded, ok

router = APIRouter(tags=["recordings"])


class RecordingBody(Body):
    policy: Optional[str] = Field(None, max_length=256)
    episode: str = Field(min_length=1, max_length=512)
    patch: Optional[list[int]] = Field(None, min_length=2, max_length=2)
    start: int = Field(0, ge=0)
    stop: Optional[int] = Field(None, ge=1)


@router.get("/api/recordings")
def recordings(session: SessionDep) -> JSONResponse:
    return ok({"recordings": session.list_recordings()})


@router.post("/api/recordings", status_code=201)
def make_recording(body: RecordingBody, session: SessionDep) -> JSONResponse:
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


@router.get("/api/recordings/{rid}.rrd", responses={200: {"content": {"application/octet-stream": {}}}})
def recording_file(rid: str, session: SessionDep) -> FileResponse:
    return FileResponse(session.recording_file(rid), media_type="application/octet-stream", filename=f"{rid}.rrd")


@router.get("/api/recordings/{rid}/viewer")
def recording_viewer(rid: str, session: SessionDep, cfg: ConfigDep,
                     json: bool = False) -> Response:  # noqa: A002 - ?json=true
    """Start rerun's web viewer (``rerun --serve-web --bind 127.0.0.1``) on the recording and go there."""
    path = session.recording_file(rid)
    viewer = cfg.rerun_viewer
    if viewer is None:
        raise SessionError("rerun's web viewer is not available in this server")
    try:
        url = viewer.url(path)
    except RuntimeError as e:
        return JSONResponse({"detail": str(e)}, status_code=503)
    return ok({"url": url}) if json else RedirectResponse(url, status_code=303)
