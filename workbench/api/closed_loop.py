"""Closed-loop probe routes: start a paired campaign (control arm and intervention arm on the same
start states) in the background and read its outcome and paired interval, also while it runs.
Engine: ``stereopatch.evaluation.paired`` (docs/evaluation.md, "Closed-loop probes").

    GET  /api/closed-loop          the probes of this server's recordings root (running and finished)
    POST /api/closed-loop          {policy, task, intervention, episodes, seed, cells, modality, h_mm,
                                    donor_offset, n_action_steps}  -> 202 {id, n_action_steps}: started
                                   (one at a time: 409 while one runs)
    GET  /api/closed-loop/{id}     settings, episodes done per arm, the summary of the pairs so far
                                   (per split: both arms' successes, difference, Newcombe interval, McNemar p)
    POST /api/closed-loop/{id}/resume  -> 202: continue an unfinished probe (a server stopped mid-run),
                                   running only the episodes its arms' files lack

One probe runs at a time per server, whether the API or the viewer's Closed loop tab started it.

Probes live in ``<recordings>/.closed-loop/<id>/`` (``probe.json`` and the arms' results files), so
the viewer's Closed loop tab and a later server read them too. Policies are the session's loaded
policy names (or ``expert``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

from fastapi import APIRouter
from fastapi import Path as PathParam
from fastapi.responses import JSONResponse
from pydantic import Field

from ..errors import Conflict, NotFound, SessionError
from .deps import Body, SessionDep, ok
from .models import Out, responses

router = APIRouter(tags=["closed-loop"])

PROBE_ID = r"^[a-z0-9][a-z0-9_.-]{0,99}$"


class ProbeBody(Body):
    policy: str = Field(min_length=1, max_length=200, description="a loaded policy's name (GET /api/policies), or expert")
    task: str = Field("stack_extract", pattern=r"^(stack_extract|pick_place)$")
    intervention: str = Field(pattern=r"^(depth-swap|occlude|depth-edit)$",
                              description="depth-swap, occlude or depth-edit (docs/evaluation.md)")
    episodes: int = Field(8, ge=1, le=200, description="start states (episodes per arm)")
    seed: int = Field(100000, ge=0, le=2**31 - 1)
    cells: Optional[str] = Field(None, pattern=r"^\d{1,4},\d{1,4},\d{1,4},\d{1,4}$",
                                 description="patch set R0,C0,R1,C1 (inclusive cells of the policy's patch grid)")
    modality: str = Field("depth", pattern="^(depth|rgb|both)$")
    h_mm: float = Field(30.0, ge=-500.0, le=500.0)
    donor_offset: int = Field(500_000, ge=-(2**30), le=2**30)
    n_action_steps: Optional[int] = Field(
        None, ge=1, description="both arms reuse each predicted chunk: infer once, execute its first N actions, then "
                                "infer again (at most the policy's chunk length: 400 above it; 400 for expert, which "
                                "predicts no chunks); omitted or null: the policy's own execution")


class ProbeStartedOut(Out):
    id: str
    state: str
    n_action_steps: Optional[int] = Field(None, description="the chunk reuse both arms run with (null: the "
                                                            "policy's own execution); also in the probe's settings")


class ProbeOut(Out):
    id: str
    state: str
    settings: dict[str, Any]
    done: dict[str, int]
    summary: Optional[dict[str, Any]] = None


class ProbesOut(Out):
    probes: list[dict[str, Any]]


def probes_root(session: Any) -> Path:
    from stereopatch.evaluation.paired import PROBES_FOLDER

    return Path(session.recordings_path()) / PROBES_FOLDER


def _progress(folder: Path) -> dict[str, Any]:
    from stereopatch.evaluation.paired import probe_progress
    from stereopatch.evaluation.results import ResultsFileError

    try:
        out = probe_progress(folder)
    except (ResultsFileError, ValueError, OSError) as e:
        return {"id": folder.name, "state": "error", "error": str(e), "settings": {}, "done": {}, "summary": None}
    return out


@router.get("/api/closed-loop", response_model=ProbesOut)
def list_probes(session: SessionDep) -> JSONResponse:
    """Every probe under the recordings root, newest first (the settings, episodes done per arm, state)."""
    from stereopatch.evaluation.paired import list_probes as folders_of

    folders = folders_of(probes_root(session))
    out = []
    for f in folders:
        d = _progress(f)
        out.append({k: d.get(k) for k in ("id", "state", "settings", "done", "error")})
    return ok({"probes": out})


def _policy_path(session: Any, name: str) -> str:
    if name == "expert":
        return "expert"
    if name not in session.policy_names():
        raise NotFound(f"no policy {name!r} is loaded; loaded: {', '.join(session.policy_names()) or 'none'}")
    entry = session.policy_entry(name)
    if getattr(entry, "remote", None):
        raise SessionError(f"policy {name!r} is served remotely: closed-loop probes run checkpoint folders")
    return str(entry.path)


@router.post("/api/closed-loop", status_code=202, response_model=ProbeStartedOut,
             responses=responses(400, 404, 409, 422, rules={400: "an unknown intervention or task, a patch set "
                                                               "missing (occlude) or outside the policy's grid, "
                                                               "n_action_steps over the policy's chunk length "
                                                               "or given for expert"}))
def start_probe(body: ProbeBody, session: SessionDep) -> JSONResponse:
    """Start a closed-loop probe in the background (one at a time); poll GET /api/closed-loop/{id}."""
    from stereopatch.evaluation.paired import ProbeBusy, ProbeError, build_paired, start_probe as start

    policy = _policy_path(session, body.policy)
    try:
        paired = build_paired(policy, body.task, body.intervention, body.episodes, body.seed, cells=body.cells,
                              modality=body.modality, h_mm=body.h_mm, donor_offset=body.donor_offset,
                              n_action_steps=body.n_action_steps)
        job = start(probes_root(session), paired)
    except ProbeBusy as e:
        raise Conflict(str(e)) from None
    except ProbeError as e:  # the engine's messages name the command line's flag: name the field instead
        raise SessionError(str(e).replace("--n-action-steps", "n_action_steps")) from None
    return ok({"id": job.folder.name, "state": job.state, "n_action_steps": paired.n_action_steps}, 202)


@router.get("/api/closed-loop/{probe_id}", response_model=ProbeOut, responses=responses(404, 422))
def probe(session: SessionDep,
          probe_id: str = PathParam(pattern=PROBE_ID, description="a probe id (GET /api/closed-loop)")) -> JSONResponse:
    """A probe's settings, progress and the paired summary of the pairs finished so far."""
    folder = probes_root(session) / probe_id
    if not folder.is_dir():
        raise NotFound(f"no closed-loop probe {probe_id!r}")
    return ok(_progress(folder))


@router.post("/api/closed-loop/{probe_id}/resume", status_code=202, response_model=ProbeStartedOut,
             responses=responses(400, 404, 409, 422, rules={400: "the probe's settings cannot be run again "
                                                               "(a policy folder gone)",
                                                          409: "the probe is running, or has finished already"}))
def resume_probe(session: SessionDep,
                 probe_id: str = PathParam(pattern=PROBE_ID, description="a probe id (GET /api/closed-loop)")
                 ) -> JSONResponse:
    """Continue an unfinished probe: only the episodes its arms' results files lack are run."""
    from stereopatch.evaluation.paired import ProbeBusy, ProbeError, resume_probe as resume

    folder = probes_root(session) / probe_id
    if not (folder / "settings.json").is_file():
        raise NotFound(f"no closed-loop probe {probe_id!r}")
    if _progress(folder)["state"] == "running":
        raise Conflict(f"closed-loop probe {probe_id} is running")
    try:
        job = resume(folder)
    except ProbeBusy as e:
        raise Conflict(str(e)) from None
    except ProbeError as e:
        if "has finished already" in str(e):  # the probe's state, not the request: a conflict
            raise Conflict(str(e)) from None
        raise SessionError(str(e).replace("--n-action-steps", "n_action_steps")) from None
    return ok({"id": folder.name, "state": job.state, "n_action_steps": job.paired.n_action_steps}, 202)
