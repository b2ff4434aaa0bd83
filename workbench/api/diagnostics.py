"""Diagnostics routes: each runs one engine diagnostic on the Session's cached frame analyses.

    POST /api/diagnostics/attention   cross-attention of one RGB patch (statistics, maps, 3-D points)
    POST /api/diagnostics/saliency    action-response saliency of the perception and wrist tokens
    POST /api/diagnostics/swap        RGB/depth input swap of one pair, or the automatic pairs
    POST /api/diagnostics/support     patch-grid support of a pixel box on each policy's grid
    POST /api/diagnostics/profile     warm batch-1 latency per stage against a control-rate budget
    POST /api/diagnostics/depth-edit  depth-edit probe: slope of the grasp height against a depth edit
    POST /api/diagnostics/deletion    deletion curves: attention vs random vs saliency, depth and RGB
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, Optional

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from pydantic import ConfigDict, Field, field_validator, model_validator

from ..diagnostics.contract import Capability
from ..errors import MissingCapability, SessionError
from .deps import Body, SessionDep, guarded, ok
from .models import (FRAME_RULE, AttentionOut, DeletionOut, DepthEditOut, ProfileOut, SaliencyOut, SupportOut,
                     SwapOut, responses)

router = APIRouter(tags=["diagnostics"])
# work per request (docs/app.md, "Limits"): a maximal profile is 110 calls per stage
MAX_PROFILE_REPS, MAX_PROFILE_WARMUP, MAX_SWAP_PAIRS = 100, 10, 256
MAX_PROBE_EPISODES, MAX_PROBE_FRAMES, MAX_PROBE_H, MAX_H_MM = 16, 32, 41, 1000.0
# every limit of a body is in its schema (pydantic constraints; a relation between fields as a
# ``oneOf`` of the allowed combinations, enforced by a model validator); what the schema cannot state
# (limits that depend on the data, relations between two values) is named in the route's responses
Finite = Annotated[float, Field(allow_inf_nan=False)]
FrameIndex = Annotated[int, Field(ge=0)]
EditMm = Annotated[float, Field(ge=-MAX_H_MM, le=MAX_H_MM, allow_inf_nan=False)]
_NULL = {"type": "null"}


def one_of(*branches: dict[str, Any]) -> ConfigDict:
    """A body's ``model_config`` whose schema allows exactly one of ``branches`` (JSON Schema objects
    over the body's fields: ``properties`` and ``required``)."""
    return ConfigDict(json_schema_extra={"oneOf": list(branches)})


class FrameRef(Body):
    episode: str = Field(min_length=1, max_length=512, description="episode id (see GET /api/episodes)")
    frame: int = Field(ge=0, description="frame index")


class AttentionBody(Body):
    """``u`` and ``v`` come together (a pixel) or not at all."""

    model_config = one_of({"required": ["u", "v"], "properties": {"u": {"type": "number"}, "v": {"type": "number"}}},
                          {"properties": {"u": _NULL, "v": _NULL}})
    policy: str = Field(min_length=1, max_length=256)
    episode: str = Field(min_length=1, max_length=512)
    frame: int = Field(0, ge=0)
    row: Optional[int] = Field(None, ge=0, description="query patch row (default: centre)")
    col: Optional[int] = Field(None, ge=0, description="query patch column (default: centre)")
    u: Optional[Finite] = Field(None, description="pick the patch under pixel column u (with v)")
    v: Optional[Finite] = Field(None, description="pixel row v (with u)")
    maps: bool = Field(False, description="include the (blocks, heads, H_p, W_p) maps and bias maps")
    points: bool = Field(False, description="include the attended depth cells as world points")
    block: int = Field(0, ge=0)
    head: Optional[int] = Field(None, ge=0, description="head for points (default: mean over heads)")

    @model_validator(mode="after")
    def _pixel(self) -> "AttentionBody":
        if (self.u is None) != (self.v is None):
            raise ValueError("give both u and v (a pixel), or neither")
        return self


class SwapBody(Body):
    """Either ``auto: true`` (no base, no donor), or a ``base`` and a ``donor`` frame (``auto`` false)."""

    model_config = one_of(
        {"required": ["auto"], "properties": {"auto": {"enum": [True]}, "base": _NULL, "donor": _NULL}},
        {"required": ["base", "donor"], "properties": {"auto": {"enum": [False]}, "base": {"type": "object"},
                                                       "donor": {"type": "object"}}})
    policy: str = Field(min_length=1, max_length=256)
    base: Optional[FrameRef] = None
    donor: Optional[FrameRef] = None
    auto: bool = Field(False, description="automatic stack_extract pairs over all loaded episodes")
    k: int = Field(10, ge=1, le=1000)
    units: Literal["normalized", "raw"] = "normalized"
    seed: int = Field(0, ge=0)
    max_pairs: int = Field(64, ge=1, le=MAX_SWAP_PAIRS)
    chunks: bool = Field(True, description="single pair: include the three predicted chunks")

    @model_validator(mode="after")
    def _pair_or_auto(self) -> "SwapBody":
        if self.auto and (self.base is not None or self.donor is not None):
            raise ValueError("auto=true takes no base or donor frame")
        if not self.auto and (self.base is None or self.donor is None):
            raise ValueError("give auto=true, or both base and donor frames")
        return self


class SaliencyBody(Body):
    policy: str = Field(min_length=1, max_length=256)
    episode: str = Field(min_length=1, max_length=512)
    frame: int = Field(0, ge=0)
    maps: bool = False


class SupportBody(Body):
    policies: list[str] = Field(min_length=1, max_length=16)
    episode: str = Field(min_length=1, max_length=512)
    frame: int = Field(0, ge=0)
    box: list[Finite] = Field(min_length=4, max_length=4, description="u0 v0 u1 v1 in image pixels (edges), "
                                                                      "u1 > u0 and v1 > v0")
    k: float = Field(3.0, ge=0, le=100)
    ring: int = Field(1, ge=1, le=20)
    maps: bool = False

    @field_validator("box")
    @classmethod
    def _box(cls, b: list[float]) -> list[float]:
        if not (b[2] > b[0] and b[3] > b[1]):  # the one rule of the box its schema cannot state
            raise ValueError("box must have u1 > u0 and v1 > v0")
        return b


class ProfileBody(Body):
    policy: str = Field(min_length=1, max_length=256)
    episode: Optional[str] = Field(None, max_length=512)
    frame: int = Field(0, ge=0)
    reps: int = Field(20, ge=1, le=MAX_PROFILE_REPS, description="timed calls per stage")
    warmup: int = Field(3, ge=0, le=MAX_PROFILE_WARMUP, description="untimed calls per stage first")
    hz: float = Field(30.0, gt=0, le=10000)


class DepthEditBody(Body):
    policy: str = Field(min_length=1, max_length=256)
    episodes: list[str] = Field(min_length=1, max_length=MAX_PROBE_EPISODES, description="episode ids to probe")
    frames: Optional[list[FrameIndex]] = Field(None, max_length=MAX_PROBE_FRAMES,
                                               description="frames in every episode (default: approach frames that "
                                                           "close)")
    region: str = Field("auto", min_length=1, max_length=64, pattern=r"^(auto|[0-9]+,[0-9]+,[0-9]+,[0-9]+)$",
                        description="'auto' or 'R0,C0,R1,C1' (patch cells, inclusive)")
    h_mm: list[EditMm] = Field([-30.0, -20.0, -10.0, 0.0, 10.0, 20.0, 30.0], min_length=2, max_length=MAX_PROBE_H,
                               json_schema_extra={"uniqueItems": True},
                               description="depth edits in mm (positive: farther from the camera), each once, "
                                           f"within +-{MAX_H_MM:g} mm")
    readout: Literal["auto", "grasp_z", "z_mean"] = "auto"
    k: int = Field(10, ge=1, le=1000)
    per_episode: int = Field(4, ge=1, le=8)
    seed: int = Field(0, ge=0)
    n_boot: int = Field(2000, ge=10, le=20000)

    @field_validator("h_mm")
    @classmethod
    def _h(cls, h: list[float]) -> list[float]:
        if len(set(h)) < len(h):
            raise ValueError("h_mm values must be different (each edit once)")
        return h


class DeletionBody(Body):
    """``fill: donor`` takes a ``donor`` frame; ``fill: table`` (the default) none."""

    model_config = one_of(
        {"properties": {"fill": {"enum": ["table"]}, "donor": _NULL}},
        {"required": ["fill", "donor"], "properties": {"fill": {"enum": ["donor"]}, "donor": {"type": "object"}}})
    policy: str = Field(min_length=1, max_length=256)
    episodes: list[str] = Field(min_length=1, max_length=MAX_PROBE_EPISODES, description="episode ids to probe")
    frames: Optional[list[FrameIndex]] = Field(None, max_length=MAX_PROBE_FRAMES,
                                               description="frames in every episode (default: halfway through the "
                                                           "approach)")
    block: int = Field(0, ge=0, le=64)
    k_max: int = Field(10, ge=1, le=256)
    query: Optional[list[Annotated[int, Field(ge=0)]]] = Field(None, min_length=2, max_length=2,
                                       description="query patch [row, col] (default: the target region's centre)")
    n_random: int = Field(3, ge=0, le=32)
    fill: Literal["table", "donor"] = "table"
    donor: Optional[FrameRef] = None
    k: int = Field(10, ge=1, le=1000)
    units: Literal["normalized", "raw"] = "normalized"
    seed: int = Field(0, ge=0)

    @model_validator(mode="after")
    def _fill(self) -> "DeletionBody":
        if (self.fill == "donor") != (self.donor is not None):
            raise ValueError("fill 'donor' needs a donor frame (and a donor needs fill 'donor')")
        return self


def _patch_for(body: AttentionBody, grid: tuple[int, int], hw: tuple[int, int]) -> tuple[int, int]:
    """The query patch: the cell under pixel (u, v) if given, else (row, col), else the centre."""
    from stereopatch.core.geometry import pixel_to_cell

    if (body.u is None) != (body.v is None):
        raise SessionError("give both u and v (a pixel), or neither")
    if body.u is not None:
        H, W = hw
        if not (-0.5 <= body.u <= W - 0.5 and -0.5 <= body.v <= H - 0.5):
            raise SessionError(f"pixel ({body.u}, {body.v}) is outside the {W}x{H} image")
        r, c = pixel_to_cell(body.u, body.v, hw, grid)
        return int(r), int(c)
    r = grid[0] // 2 if body.row is None else body.row
    c = grid[1] // 2 if body.col is None else body.col
    if not (0 <= r < grid[0] and 0 <= c < grid[1]):
        raise SessionError(f"patch ({r}, {c}) is outside the {grid[0]}x{grid[1]} patch grid "
                           f"(rows 0..{grid[0] - 1}, cols 0..{grid[1] - 1})")
    return r, c


@router.post("/api/diagnostics/attention", response_model=AttentionOut, responses=responses(404, 422, rules={
    400: f"{FRAME_RULE}; a patch outside the policy's grid or a pixel outside the image; a block or head the "
         "policy does not have; 3-D points of an uncalibrated episode",
    422: "a policy that lacks a capability the diagnostic needs (attention capture, input saliency): "
         "'policy X lacks <capability>: <why>'"}))
def attention(body: AttentionBody, session: SessionDep) -> JSONResponse:
    """Cross-attention of one RGB patch: per block and head, statistics (and maps, points)."""
    obs = session.observation(body.episode, body.frame)
    session.require(body.policy, Capability.ATTENTION)  # else 422: policy X lacks attention capture: ...
    a = session.analysis(body.policy, body.episode, body.frame)
    b = a.attention
    if b is None:
        raise MissingCapability(f"policy {body.policy!r} lacks {Capability.ATTENTION.value}: this frame's forward "
                                "pass captured no attention map")
    r, c = _patch_for(body, b.grid, obs.rgb.shape[:2])

    def run() -> dict[str, Any]:
        out = {"policy": body.policy, "episode": body.episode, "frame": body.frame, "blocks": b.blocks,
               "heads_per_block": b.heads, "image_hw": list(obs.rgb.shape[:2]),
               **b.patch(r, c).to_dict(include_maps=body.maps)}
        if body.maps:
            out["b_row"], out["b_col"] = b.b_row, b.b_col
        if body.points:
            if not b.has_points:
                raise SessionError("this episode is uncalibrated: no 3-D points")
            out["points"] = {"block": body.block, "head": body.head,
                             **b.points(r, c, body.block, body.head).to_dict()}
        return out

    return ok(guarded(run))


@router.post("/api/diagnostics/saliency", response_model=SaliencyOut,
             responses=responses(404, 422, rules={400: FRAME_RULE}))
def saliency(body: SaliencyBody, session: SessionDep) -> JSONResponse:
    """Action-response saliency of the StereoPatch and wrist tokens of a frame."""
    a = session.analysis(body.policy, body.episode, body.frame)
    return ok({"policy": body.policy, "episode": body.episode, "frame": body.frame,
               **a.saliency.to_dict(include_maps=body.maps)})


@router.post("/api/diagnostics/swap", response_model=SwapOut, responses=responses(404, 422, 429, rules={
    400: f"{FRAME_RULE}; auto=true with no automatic pairs among the loaded episodes"}))
def swap(body: SwapBody, session: SessionDep) -> JSONResponse:
    """RGB/depth input swap of one pair (base, donor), or the automatic stack_extract pairs."""
    if body.auto == (body.base is not None or body.donor is not None):
        raise SessionError("give either auto=true, or base and donor frames (exactly one of the two)")
    if body.auto:
        out = guarded(lambda: session.auto_swaps(body.policy, k=body.k, seed=body.seed, max_pairs=body.max_pairs))
        return ok({"mode": "auto", **out["summary"].to_dict(include_pairs=True), "planned": out["pairs"]})
    if body.base is None or body.donor is None:
        raise SessionError("a single swap needs both base and donor frames")
    out = guarded(lambda: session.swap(body.policy, (body.base.episode, body.base.frame),
                                       (body.donor.episode, body.donor.frame), k=body.k, units=body.units,
                                       seed=body.seed))
    d: dict[str, Any] = {"mode": "single", **out["result"].to_dict()}
    if body.chunks:
        d["chunks"] = out["chunks"]
    return ok(d)


@router.post("/api/diagnostics/support", response_model=SupportOut, responses=responses(404, rules={
    400: FRAME_RULE, 422: "a box whose corners are not in order (u1 > u0 and v1 > v0)"}))
def support(body: SupportBody, session: SessionDep) -> JSONResponse:
    """Patch-grid support of a box on each policy's grid (rho, coverage, N_eff)."""
    res = guarded(lambda: session.support(body.policies, body.episode, body.frame, body.box, k=body.k,
                                          ring=body.ring))
    return ok({"episode": body.episode, "frame": body.frame, "box": body.box, "k": body.k, "ring": body.ring,
               "results": [r.to_dict(include_maps=body.maps) for r in res]})


@router.post("/api/diagnostics/profile", response_model=ProfileOut,
             responses=responses(404, 422, 429, rules={400: FRAME_RULE}))
def profile(body: ProfileBody, session: SessionDep) -> JSONResponse:
    """Warm batch-1 latency per stage against a control-rate budget."""
    bud = guarded(lambda: session.profile(body.policy, body.episode, body.frame, reps=body.reps,
                                          warmup=body.warmup, control_hz=body.hz))
    return ok({"policy": body.policy, "budgets": [b.to_dict() for b in bud]})


@router.post("/api/diagnostics/depth-edit", response_model=DepthEditOut, responses=responses(404, 422, 429, rules={
    400: f"{FRAME_RULE}; a region outside the policy's grid or empty (R0 > R1, C0 > C1); more inputs than "
         "one request may evaluate (episodes x frames x edits)"}))
def depth_edit(body: DepthEditBody, session: SessionDep) -> JSONResponse:
    """Depth-edit probe: slope of the predicted grasp height against a depth edit of a region, and of a
    far-away control region (bootstrap 95% intervals over frames)."""
    res = guarded(lambda: session.depth_edit(body.policy, body.episodes, frames=body.frames, region=body.region,
                                             h_mm=body.h_mm, readout=body.readout, k=body.k, seed=body.seed,
                                             n_boot=body.n_boot, per_episode=body.per_episode))
    return ok({"policy": body.policy, **res.to_dict()})


@router.post("/api/diagnostics/deletion", response_model=DeletionOut, responses=responses(404, 422, 429, rules={
    400: f"{FRAME_RULE}; a block or query cell the policy does not have; k_max over the policy's grid cells; "
         "more inputs than one request may evaluate (episodes x frames x k_max x rankings)"}))
def deletion(body: DeletionBody, session: SessionDep) -> JSONResponse:
    """Deletion curves: the action delta as the k most-attended, random or most-salient cells are
    deleted (depth: table plane; RGB: mean colour), k = 1..k_max, and the areas under the curves."""
    if (body.fill == "donor") != (body.donor is not None):
        raise SessionError("fill 'donor' needs a donor frame (and a donor needs fill 'donor')")
    res = guarded(lambda: session.deletion(
        body.policy, body.episodes, frames=body.frames, query=None if body.query is None else tuple(body.query),
        block=body.block, k_max=body.k_max, n_random=body.n_random, fill=body.fill,
        donor=None if body.donor is None else (body.donor.episode, body.donor.frame), k=body.k, units=body.units,
        seed=body.seed))
    return ok({"policy": body.policy, "fill": body.fill, **res.to_dict()})
