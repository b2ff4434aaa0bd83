"""What every router of the HTTP API shares: the configuration, the typed dependencies that hand a
route the Session / the ApiConfig / the rollout service of its app, the JSON response helper and
the mapping of the engine's input errors to 4xx.

A route asks for what it needs by type (``session: SessionDep``); :func:`workbench.api.create_app`
puts the objects on ``app.state`` once, so routers hold no globals and one process may serve several
apps (the tests do).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Any, Callable

from fastapi import Depends, Path
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict
from starlette.requests import HTTPConnection

from stereopatch.core.jsonsafe import jsonable
from stereopatch.core.validation import DataError

from ..access import AccessPolicy
from ..errors import SessionError
from ..rollout.service import RolloutService
from ..session import Session
from .models import RECORDING_ID


@dataclass
class ApiConfig:
    """What the API needs besides the Session: the token (None: no check) or the whole access policy
    (``workbench/access.py``: token, Host allow-list, proxy secret; ``workbench serve`` passes it),
    the viewer's URL and internal port (for links and the proxy), a function returning viser's client
    HTML, and rerun's web viewer (``workbench/rerun_web.py``). ``extras["on_change"]``: called after
    policies or episodes were registered (the viewer refreshes its lists). ``create_app`` fills
    ``access`` (from ``token`` when not given)."""

    token: str | None = None
    access: AccessPolicy | None = None
    viewer_url: str | None = None
    viewer_port: int | None = None
    viewer_html: Callable[[], bytes] | None = None
    rerun_viewer: Any = None
    version: str = ""
    extras: dict[str, Any] = field(default_factory=dict)

    def changed(self) -> None:
        """Tell the listener (if any) that the registries changed."""
        fn = self.extras.get("on_change")
        if fn is not None:
            fn()


async def _session(conn: HTTPConnection) -> Session:
    return conn.app.state.session


async def _config(conn: HTTPConnection) -> ApiConfig:
    return conn.app.state.api_config


async def _rollouts(conn: HTTPConnection) -> RolloutService:
    return conn.app.state.rollouts


SessionDep = Annotated[Session, Depends(_session)]
ConfigDep = Annotated[ApiConfig, Depends(_config)]
RolloutDep = Annotated[RolloutService, Depends(_rollouts)]
# path parameters with their limits in the schema (a negative frame or a malformed id: 422); a frame
# past the episode's end depends on the data (400, named in the route's responses)
FramePath = Annotated[int, Path(ge=0, description="frame index (0 .. the episode's frames - 1)")]
RecordingPath = Annotated[str, Path(pattern=RECORDING_ID, description="a recording id (GET /api/recordings)")]


class Body(BaseModel):
    """Base of every request body: unknown fields and values of another JSON type are an error (422).

    Strict: what the OpenAPI document says is what is accepted, no more: ``true`` is no integer, ``0``
    no boolean, ``2.0`` no integer (a JSON integer is accepted for a number). Each limit a field has
    is a pydantic constraint, so the document states it and the validation enforces it."""

    model_config = ConfigDict(extra="forbid", strict=True)


def ok(data: Any, status: int = 200) -> JSONResponse:
    """``data`` as a JSON response (numpy values converted, NaN/inf -> null)."""
    return JSONResponse(jsonable(data), status_code=status)


def guarded(fn: Callable[[], Any]) -> Any:
    """Map the engine's input errors to 400 (SessionError and the library's DataError keep their own
    status)."""
    try:
        return fn()
    except (SessionError, DataError):
        raise
    except (ValueError, IndexError, KeyError) as e:
        raise SessionError(e.args[0] if isinstance(e, KeyError) and e.args else str(e)) from None
