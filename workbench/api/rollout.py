"""Live-rollout routes over the app's :class:`~workbench.rollout.service.RolloutService`.

    POST /api/rollout/start                   start one (StartBody; 409 while one runs)
    GET  /api/rollout/status                  state, episode, step, timing and safety figures, results
    POST /api/rollout/pause | resume | step | stop     the current run (409 when none is active)
    POST /api/rollout/estop | clear_estop              the e-stop latch, run or no run (EstopBody:
                                                       ``source`` names the caller, default ``api``)
"""

from __future__ import annotations

from typing import Callable, Literal, Optional

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from pydantic import Field

from ..rollout.safety import SOURCE_RE
from ..rollout.service import COMMANDS
from .deps import Body, RolloutDep, ok
from .models import RolloutStatusOut, responses

router = APIRouter(tags=["rollout"])
# the simulator's tasks (stereopatch/envs/tasks.py TASKS, checked by tests/app/test_openapi.py) or a bridge
ENV_PATTERN = (r"^(sim:(pick_place|stack_extract|robosuite/Lift|robosuite/Stack|robosuite/PickPlaceCan|"
               r"robosuite/NutAssemblySquare)|wss?://\S+)$")


class StartBody(Body):
    env: str = Field("sim:stack_extract", min_length=5, max_length=512, pattern=ENV_PATTERN,
                     description="sim:TASK (embedded simulator) or ws://HOST:PORT (a workbench bridge)")
    policy: str = Field("expert", min_length=1, max_length=256, description="'expert' or a loaded policy's name")
    token: Optional[str] = Field(None, max_length=512, description="bridge token")
    episodes: int = Field(1, ge=1, le=1000)
    seed: int = Field(0, ge=0)
    rate: Optional[float] = Field(None, ge=0, le=1000, description="control Hz (default: the env's; 0: as fast "
                                                                    "as possible)")
    mode: Optional[Literal["queue", "ensemble"]] = None
    inference: Literal["sync", "async"] = Field("sync", description="sync: reproducible executor semantics; "
                                                                     "async: continuous inference on the newest "
                                                                     "observation")
    max_steps: Optional[int] = Field(None, ge=1, le=100000)
    start_paused: bool = False


@router.post("/api/rollout/start", response_model=RolloutStatusOut, responses=responses(400, 403, 404, 409, 422))
def start(body: StartBody, svc: RolloutDep) -> JSONResponse:
    """Start a live rollout (409 while one runs)."""
    return ok(svc.start(**body.model_dump()))


@router.get("/api/rollout/status", response_model=RolloutStatusOut)
def status(svc: RolloutDep) -> JSONResponse:
    """State, episode, step, timing and safety figures, e-stop, results, recorded episodes."""
    return ok(svc.status())


class EstopBody(Body):
    source: str = Field("api", min_length=1, max_length=40, pattern=SOURCE_RE.pattern,
                        description="who latches (estop) or clears (clear_estop): viewer, api, cli, bridge, ... "
                                    "(a short lower-case label)")
    reason: Optional[str] = Field(None, max_length=200, description="estop: why (kept with the latch)")


_DOCS = {"estop": "Latch the e-stop, run or no run: a running robot is held at once; a latched e-stop refuses the "
                  "next start. Cleared only by clear_estop. Optional body {source, reason}.",
         "clear_estop": "Release the e-stop latch, run or no run (a run goes to paused; nothing happens when it is "
                        "not latched). Optional body {source}.",
         "step": "One control step, then paused.", "pause": "Pause (the robot is held).",
         "resume": "Resume a paused run.", "stop": "End the run (the robot is held)."}


def _command(name: str) -> Callable[..., JSONResponse]:
    if name in ("estop", "clear_estop"):
        def latch_endpoint(svc: RolloutDep, body: Optional[EstopBody] = None) -> JSONResponse:
            b = body or EstopBody()
            return ok(svc.command(name, source=b.source, reason=b.reason if name == "estop" else None))

        endpoint = latch_endpoint
    else:
        def endpoint(svc: RolloutDep) -> JSONResponse:
            return ok(svc.command(name))

    endpoint.__name__ = f"rollout_{name}"
    endpoint.__doc__ = _DOCS[name]
    return endpoint


for _name in COMMANDS:
    router.add_api_route(f"/api/rollout/{_name}", _command(_name), methods=["POST"], response_model=RolloutStatusOut,
                         responses=responses(400, 409, 422) if _name in ("estop", "clear_estop")
                         else responses(400, 409))
