"""Data routes: registered policies and episodes, frames as JSON and their images as PNG.

    GET  /api/policies        POST {path}     registered policies / register one (path inside a data root)
    GET  /api/episodes        POST {path}     registered episodes / register a folder of them
    GET  /api/episodes/{id}                   one episode's summary
    GET  /api/episodes/{id}/frames/{t}        a frame: state, action, camera, timestamp, image links
                                              (?policy=NAME adds the predicted chunk)
    GET  /api/episodes/{id}/frames/{t}/{rgb|right|wrist|depth|depth_color}.png

Episode ids are ``<folder>:<relative path>`` and may hold ``/`` (an episode in a folder of folders):
the routes take the id as a path (``{episode_id:path}``, raw or percent-encoded slashes alike), the
frame routes are declared before the summary route so that ``.../frames/{t}`` is never read as part
of an id, and the links a frame answers with are percent-encoded.
"""

from __future__ import annotations

from typing import Any, Literal, Optional
from urllib.parse import quote

from fastapi import APIRouter
from fastapi.responses import JSONResponse, Response
from pydantic import Field

from .. import imaging
from ..errors import NotFound
from .deps import Body, ConfigDep, FramePath, SessionDep, ok
from .models import FRAME_RULE, EpisodeIdsOut, EpisodeOut, EpisodesOut, FrameOut, PoliciesOut, PolicyOut, responses

router = APIRouter(tags=["data"])


class PathBody(Body):
    path: str = Field(min_length=1, max_length=4096, description="a folder inside one of the data roots")


@router.get("/api/policies", response_model=PoliciesOut)
def policies(session: SessionDep) -> JSONResponse:
    """Registered policy checkpoints (config summary; ``loaded`` once used)."""
    return ok({"policies": [session.policy_entry(n).to_dict() for n in session.policy_names()]})


@router.post("/api/policies", status_code=201, response_model=PolicyOut,
             responses=responses(400, 403, 404, rules={422: "a folder that holds no readable checkpoint"}))
def add_policy(body: PathBody, session: SessionDep, cfg: ConfigDep) -> JSONResponse:
    """Register a checkpoint folder inside a data root (it loads on first use)."""
    n = session.add_policy(body.path)
    cfg.changed()
    return ok({"name": n, **session.policy_entry(n).to_dict()}, 201)


@router.get("/api/episodes", response_model=EpisodesOut)
def episodes(session: SessionDep) -> JSONResponse:
    """Registered episodes with frames, fps, task, calibration, outcome."""
    return ok({"episodes": [session.episode_entry(e).to_dict() for e in session.episode_ids()]})


@router.post("/api/episodes", status_code=201, response_model=EpisodeIdsOut,
             responses=responses(400, 403, 404, 422))
def add_episodes(body: PathBody, session: SessionDep, cfg: ConfigDep) -> JSONResponse:
    """Register every episode under a folder inside a data root."""
    ids = session.add_episodes(body.path)
    cfg.changed()
    return ok({"ids": ids}, 201)


@router.get("/api/episodes/{episode_id:path}/frames/{t}", response_model=FrameOut,
            responses=responses(404, 422, rules={400: FRAME_RULE}))
def frame(episode_id: str, t: FramePath, session: SessionDep, policy: Optional[str] = None) -> JSONResponse:
    """One frame: arrays as JSON, images as links to PNGs; ``?policy=`` adds its predicted chunk."""
    obs = session.observation(episode_id, t)
    base = f"/api/episodes/{quote(episode_id, safe='/:')}/frames/{t}"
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


@router.get("/api/episodes/{episode_id:path}/frames/{t}/{image}.png", response_class=Response,
            responses={200: {"content": {"image/png": {"schema": {"type": "string", "format": "binary"}}},
                             "description": "the image as PNG"}, **responses(404, 422, rules={400: FRAME_RULE})})
def frame_image(episode_id: str, t: FramePath, image: Literal["rgb", "right", "wrist", "depth", "depth_color"],
                session: SessionDep) -> Response:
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
        img = imaging.depth_millimetres(obs.depth)
    else:
        img = imaging.depth_with_colorbar(obs.depth)[0]
    return Response(imaging.png_bytes(img), media_type="image/png")


@router.get("/api/episodes/{episode_id:path}", response_model=EpisodeOut, responses=responses(404, 422))
def episode(episode_id: str, session: SessionDep) -> JSONResponse:
    return ok(session.episode_entry(episode_id).to_dict())
