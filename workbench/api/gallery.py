"""Failure triage routes: the episodes of a campaign, a study cell or the recordings, filtered and
sorted; thumbnails; opening one at its failure frame (and beside another policy's rollout of the
same start state); the table as CSV. Engine: ``workbench/triage.py``.

    GET  /api/gallery                           the sources (campaigns, study cells, recordings)
    POST /api/gallery/sources    {path}         register a campaign's results file (inside a data root)
    GET  /api/gallery/episodes   ?source=...    rows: outcome, failure class, split, first-close distance
                                 &outcome=failed&split=heldout&failure=&kind=&sort=first_close_m&descending=
                                 &offset=&limit=
    GET  /api/gallery/episodes.csv  (same query)   the same rows as CSV
    GET  /api/gallery/thumb.png  ?source=&index=&frame=   a recorded episode's frame (default: its failure frame), small
    POST /api/gallery/open       {source, index, compare}  -> policy, episode, failure frame, link
                                 (compare: a second source; its episode of the same seed opens too,
                                 with the frame where the two policies' actions diverge most)
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

from fastapi import APIRouter, Query
from fastapi.responses import JSONResponse, Response
from pydantic import Field

from .. import imaging, triage
from ..errors import NotFound, SessionError
from .deps import Body, ConfigDep, SessionDep, ok
from .models import Out, responses

router = APIRouter(tags=["gallery"])

SOURCE = triage.SOURCE_RE.pattern


def _source_q() -> Any:
    return Query(alias="source", min_length=1, max_length=300, pattern=SOURCE,
                 description="campaign:NAME, study:STUDY/CELLKEY or recordings (GET /api/gallery)")


class GallerySourcesOut(Out):
    sources: list[dict[str, Any]]


class GalleryEpisodesOut(Out):
    source: dict[str, Any]
    total: int
    rows: list[dict[str, Any]]
    facets: dict[str, list[str]]


class GalleryAddedOut(Out):
    id: str


class GalleryOpenedOut(Out):
    policy: Optional[str] = None
    episode: Optional[str] = None
    frame: int
    why: str


class SourceBody(Body):
    path: str = Field(min_length=1, max_length=4096,
                      description="a results file (*.results.jsonl, eval.json) or a folder holding one, inside a data root")
    name: Optional[str] = Field(default=None, min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_.-]+$")


class OpenBody(Body):
    source: str = Field(min_length=1, max_length=300, pattern=SOURCE)
    index: int = Field(ge=0, le=1_000_000)
    compare: Optional[str] = Field(default=None, min_length=1, max_length=300, pattern=SOURCE,
                                   description="a second source: its episode with the same seed opens beside it")


def _known(session, cfg) -> dict[str, Any]:
    from .studies import library

    pols = {n: session.policy_entry(n).path for n in session.policy_names()}
    return {"policies": pols, "studies": dict(library(cfg).folders), "recordings": session.recordings_dir}


def _guard(fn):
    try:
        return fn()
    except triage.TriageNotFound as e:
        raise NotFound(str(e)) from None
    except triage.TriageError as e:
        raise SessionError(str(e)) from None


def source(session, cfg, sid: str) -> triage.Source:
    return _guard(lambda: triage.gallery_for(session).source(sid, **_known(session, cfg)))


@router.get("/api/gallery", response_model=GallerySourcesOut)
def sources(session: SessionDep, cfg: ConfigDep) -> JSONResponse:
    """Every source: loaded policies' campaigns, registered campaigns, study cells, the recordings."""
    g = triage.gallery_for(session)
    known = _known(session, cfg)
    out = []
    for sid in g.source_ids(**known):
        try:
            out.append(g.source(sid, **known).summary())
        except triage.TriageError as e:
            out.append({"id": sid, "label": sid, "episodes": 0, "failures": 0, "error": str(e)})
    return ok({"sources": out})


@router.post("/api/gallery/sources", status_code=201, response_model=GalleryAddedOut,
             responses=responses(400, 403, 404, 422))
def add_source(body: SourceBody, session: SessionDep, cfg: ConfigDep) -> JSONResponse:
    """Register a campaign's results file (``stereopatch eval --results``) as a gallery source."""
    p = session.resolve(body.path)
    if not p.exists():
        raise NotFound(f"{body.path!r} does not exist")
    name = _guard(lambda: triage.gallery_for(session).add_campaign(p, body.name))
    return ok({"id": f"campaign:{name}"}, 201)


def _rows(session, cfg, sid, outcome, split, failure, kind, sort, descending):
    src = source(session, cfg, sid)
    rows = _guard(lambda: triage.select(src.rows, outcome=outcome, split=split, failure=failure, kind=kind, sort=sort,
                                        descending=descending))
    return src, rows


def Outcome() -> Any:  # noqa: N802 - one fresh Query per parameter
    return Query("all", pattern="^(all|failed|succeeded)$", description="which outcomes")


def Sort() -> Any:  # noqa: N802
    return Query("index", pattern="^(" + "|".join(triage.SORT_KEYS) + ")$", description="the column to sort by")


def Word() -> Any:  # noqa: N802
    return Query(None, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$", description="keep only this value")


@router.get("/api/gallery/episodes", response_model=GalleryEpisodesOut, responses=responses(400, 404, 422))
def episodes(session: SessionDep, cfg: ConfigDep, source_id: str = _source_q(),
             outcome: str = Outcome(), split: Optional[str] = Word(), failure: Optional[str] = Word(),
             kind: Optional[str] = Word(), sort: str = Sort(), descending: bool = False,
             offset: int = Query(0, ge=0, le=1_000_000), limit: int = Query(100, ge=1, le=1000)) -> JSONResponse:
    """A source's episodes, filtered and sorted (rows without the sort value last)."""
    src, rows = _rows(session, cfg, source_id, outcome, split, failure, kind, sort, descending)
    return ok({"source": src.summary(), "total": len(rows), "facets": triage.facets(src.rows),
               "rows": [r.to_dict() for r in rows[offset:offset + limit]]})


@router.get("/api/gallery/episodes.csv", response_class=Response, responses={
    200: {"content": {"text/csv": {"schema": {"type": "string"}}}, "description": "the rows as CSV"},
    **responses(400, 404, 422)})
def episodes_csv(session: SessionDep, cfg: ConfigDep, source_id: str = _source_q(), outcome: str = Outcome(),
                 split: Optional[str] = Word(), failure: Optional[str] = Word(), kind: Optional[str] = Word(),
                 sort: str = Sort(), descending: bool = False) -> Response:
    """The filtered, sorted rows as CSV (every row; ``triage.rows_csv``)."""
    src, rows = _rows(session, cfg, source_id, outcome, split, failure, kind, sort, descending)
    name = source_id.replace(":", "_").replace("/", "_")
    return Response(triage.rows_csv(rows), media_type="text/csv",
                    headers={"Content-Disposition": f'attachment; filename="{name}.csv"'})


@router.get("/api/gallery/thumb.png", response_class=Response, responses={
    200: {"content": {"image/png": {"schema": {"type": "string", "format": "binary"}}}, "description": "PNG"},
    **responses(400, 404, 422)})
def thumb(session: SessionDep, cfg: ConfigDep, source_id: str = _source_q(), index: int = Query(ge=0, le=1_000_000),
          frame: Optional[int] = Query(None, ge=0), width: int = Query(112, ge=16, le=640)) -> Response:
    """A recorded episode's frame (default: its failure frame), ``width`` px wide; 404 when it is not recorded."""
    src = source(session, cfg, source_id)
    row = _guard(lambda: triage.row_of(src, index))
    if row.recording is None:
        raise NotFound(f"{source_id} episode {index} is not recorded (open it to record it)")
    t = frame if frame is not None else triage.episode_failure_frame(row.recording, row)[0]
    return Response(imaging.png_bytes(_guard(lambda: triage.thumbnail(row.recording, t, width))), media_type="image/png")


def open_in(session, cfg, sid: str, index: int) -> dict[str, Any]:
    """Open episode ``index`` of source ``sid`` (``triage.open_row``; a study cell's through its library)."""
    from .studies import library

    src = source(session, cfg, sid)
    row = _guard(lambda: triage.row_of(src, index))
    study_open = None
    if sid.startswith("study:"):
        sname, key = sid.split(":", 1)[1].split("/", 1)
        study_open = lambda i: library(cfg).open_episode(session, sname, key, i)  # noqa: E731
    with session.jobs.job(f"opening {sid} episode {index}"):  # may record it again: a long job
        out = _guard(lambda: triage.open_row(session, src, row, study_open=study_open))
    triage.gallery_for(session).forget(sid)  # a new recording
    return out


@router.post("/api/gallery/open", response_model=GalleryOpenedOut, responses=responses(400, 403, 404, 409, 422, 429))
def open_episode(body: OpenBody, session: SessionDep, cfg: ConfigDep) -> JSONResponse:
    """Register the episode (recorded again from the campaign's policy when it has no recording) and
    answer its failure frame and a deep link there; with ``compare``, the other source's episode of
    the same seed too, and the divergence of the two rollouts' actions."""
    out = open_in(session, cfg, body.source, body.index)
    view: dict[str, Any] = {"policy": out["policy"], "episode": out["episode"], "frame": out["frame"]}
    if body.compare is not None:
        a, b = source(session, cfg, body.source), source(session, cfg, body.compare)
        rb = _guard(lambda: triage.same_start(a, b, body.index))
        other = open_in(session, cfg, body.compare, rb.index)
        div = _guard(lambda: triage.episode_divergence(out["path"], other["path"]))
        out["compare"] = {**{k: other[k] for k in ("policy", "episode", "frame", "why", "rerun", "outcome_matches",
                                                   "success", "failure")}, "index": rb.index}
        out["divergence"] = div
        out["frame"] = view["frame"] = div["frame"]
        out["why"] = f"the frame where the two policies' actions diverge most ({div['max']:.3f} of the action range)"
        view["compare"] = other["policy"]
    cfg.changed()
    out.pop("path", None)
    if cfg.viewer_url and out.get("episode"):
        from ..deeplinks import link

        out["link"] = link(cfg.viewer_url, tab="Gallery", **view)
    return ok(out)
