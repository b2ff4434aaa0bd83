"""Study routes: registered study folders, their reports and plots, a cell's evaluation episodes,
and opening one of them (the cell's policy + that episode, ready in the viewer).

    GET  /api/studies                                        registered studies (name, task, cells, damaged)
    GET  /api/studies/{name}                                 the report (``stereopatch study report`` JSON)
    GET  /api/studies/{name}/plot.png                        its plots
    GET  /api/studies/{name}/cells/{key}/episodes            a cell's episodes: split, kind, outcome, failure
    POST /api/studies/{name}/cells/{key}/episodes/{index}/open   -> {policy, episode, rerun, outcome_matches}
                                                             (409 when the cell's policy is not bundled)

Study folders are given to ``workbench serve --study DIR`` (engine: ``workbench/studies.py``).
A damaged cell never takes a study down: the list and the report name it under ``damaged`` with
its reason and serve the other cells; the damaged cell's own routes answer 422 with that reason.
A cell whose folder, policy or recording would resolve outside its study folder answers 403.
"""

from __future__ import annotations

from fastapi import APIRouter, Path
from fastapi.responses import JSONResponse, Response

from ..errors import NotFound
from ..studies import StudyLibrary
from .deps import ConfigDep, SessionDep, ok
from .models import CellEpisodesOut, OpenedEpisodeOut, StudiesOut, StudyReportOut, responses

router = APIRouter(tags=["studies"])

Name = Path(min_length=1, max_length=200)
Key = Path(pattern=r"^[0-9a-f]{6,64}$")


def library(cfg) -> StudyLibrary:
    lib = cfg.extras.get("studies")
    if lib is None:
        lib = cfg.extras["studies"] = StudyLibrary()
    return lib


@router.get("/api/studies", response_model=StudiesOut)
def studies(cfg: ConfigDep) -> JSONResponse:
    """The registered studies (``workbench serve --study DIR``)."""
    lib = library(cfg)
    return ok({"studies": [lib.summary(n) for n in lib.names()]})


@router.get("/api/studies/{name}", response_model=StudyReportOut, responses=responses(404, 422))
def study(cfg: ConfigDep, name: str = Name) -> JSONResponse:
    """A study's report: cells with seen / held-out / all splits, Wilson intervals, cumulative
    milestones, failure classes; seeds pooled per variant, head and coverage; unfinished cells."""
    return ok(library(cfg).report(name))


@router.get("/api/studies/{name}/plot.png", response_class=Response,
            responses={200: {"content": {"image/png": {"schema": {"type": "string", "format": "binary"}}},
                             "description": "the plots as PNG"}, **responses(400, 404, 422)})
def plot(cfg: ConfigDep, name: str = Name) -> Response:
    """Success vs coverage per variant and seen vs held-out per variant, with 95% intervals."""
    return Response(library(cfg).plot_png(name), media_type="image/png")


@router.get("/api/studies/{name}/cells/{key}/episodes", response_model=CellEpisodesOut,
            responses=responses(403, 404, 422))
def cell_episodes(cfg: ConfigDep, name: str = Name, key: str = Key) -> JSONResponse:
    """A cell's evaluation episodes with outcome and failure class."""
    return ok(library(cfg).episodes(name, key))


@router.post("/api/studies/{name}/cells/{key}/episodes/{index}/open", response_model=OpenedEpisodeOut,
             responses=responses(400, 403, 404, 409, 422, 429))
def open_episode(session: SessionDep, cfg: ConfigDep, name: str = Name, key: str = Key,
                 index: int = Path(ge=0, le=1_000_000)) -> JSONResponse:
    """Register the cell's policy and this evaluation episode (recorded again if needed); 409 with
    the re-training command when the study folder does not hold the cell's policy (a shipped study)."""
    lib = library(cfg)
    if name not in lib.names():
        raise NotFound(f"no study {name!r}")
    with session.jobs.job(f"opening an episode of {name}"):  # may record the episode again: a long job
        out = lib.open_episode(session, name, key, index)
    cfg.changed()
    if cfg.viewer_url and out.get("episode"):
        from ..deeplinks import link

        out = {**out, "link": link(cfg.viewer_url, policy=out["policy"], episode=out["episode"], frame=0)}
    return ok(out)
