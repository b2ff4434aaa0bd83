"""Response models of the HTTP API: what each route answers, for the OpenAPI document.

The routes build their JSON themselves (numpy values converted, non-finite numbers as ``null``);
these models describe it, so that ``/openapi.json`` gives every operation a real response schema
and every status code it can return (``responses(...)``), and a client or a fuzzer can check the
answers (``tests/app/test_api_fuzz.py`` does). Extra fields are allowed (a summary may grow), the
listed ones are as stated. ``Num`` is a measured number: ``null`` when it is not finite (NaN, inf).
"""

from __future__ import annotations

from typing import Any, Literal, Optional, Union

from pydantic import BaseModel, ConfigDict, Field

Num = Optional[float]  # null when not finite
Matrix = list[list[Num]]


class Out(BaseModel):
    model_config = ConfigDict(extra="allow")


# -- errors ----------------------------------------------------------------------------------------


class ErrorOut(Out):
    detail: str = Field(description="what is wrong and what is allowed")


class ValidationItem(Out):
    loc: list[Any]
    msg: str
    type: str


class ValidationOut(Out):
    detail: list[ValidationItem]
    message: str = Field(description="the problems in one line")


ERROR_TEXT = {
    400: "bad input: unknown value, out of range, inconsistent fields; or a bad Host header / Content-Length",
    401: "the token is missing or wrong (servers started with a token)",
    403: "a path outside the data roots, or a cross-origin / cross-site request",
    404: "no such policy, episode, frame image or recording",
    408: "the request body did not arrive in time",
    409: "the request does not fit the current state (e.g. a rollout already runs)",
    413: "request body over the size limit (1 MiB)",
    422: "the body or a parameter is malformed, or stored data it needs is invalid",
    429: "a long computation already runs and one waits: try again when it is done",
    503: "rerun's web viewer could not be started",
}
GATE = (400, 401, 403, 408, 413)  # what the gate in front of every route may answer
# a 422 is either a malformed request (ValidationOut: a list of problems and one line) or stored data
# that is invalid (ErrorOut: one text), so both are documented for every 422 (openapi.py)
Invalid = Union[ValidationOut, ErrorOut]
# recording ids: file-name safe (workbench/record.py ID_RE; the gate's key check and the routes' path
# parameter use this one pattern)
RECORDING_ID = r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,120}$"


FRAME_RULE = "a frame past the episode's last one (the schema says only frame >= 0)"


def responses(*codes: int, rules: dict[int, str] | None = None) -> dict[int | str, dict[str, Any]]:
    """``responses=`` of a route: its error codes (with their models) besides the success answer.
    ``rules``: per code, the rules the request schema cannot state that this route answers with that
    code (limits that depend on the data, relations between two values), added to its description."""
    out: dict[int | str, dict[str, Any]] = {}
    for c in sorted(set(codes) | set(rules or {})):
        text = ERROR_TEXT[c] + (f". Here also: {rules[c]}" if rules and c in rules else "")
        out[c] = {"model": Invalid if c == 422 else ErrorOut, "description": text}
    return out


# -- status ----------------------------------------------------------------------------------------


class Progress(Out):
    message: str
    fraction: float


class OneCacheInfo(Out):
    entries: int
    mb: float = Field(description="bytes held, in MB (what each value keeps alive)")
    max_mb: float = Field(description="its share of the budget, in MB")
    evictions: Optional[int] = None
    max_entries: Optional[int] = None


class CacheInfo(Out):
    frames: int = Field(description="entries of the frame-analysis cache")
    mb: float = Field(description="MB held by the frame-analysis cache")
    total_mb: Optional[float] = Field(None, description="MB held by every cache together")
    bound_mb: Optional[float] = Field(None, description="the budget all caches share (serve --cache-mb)")
    caches: Optional[dict[str, OneCacheInfo]] = Field(None, description=(
        "each cache: analysis, observations, features, results"))
    rss_mb: Optional[float] = Field(None, description="the server process's resident memory, in MB")


class HeadBackendInfo(Out):
    requested: str = Field(description="serve --head-backend as given: auto, aten or onednn")
    act: str = Field(description="the linear backend an ACT policy's fusion and head get here (auto resolved)")
    policies: dict[str, dict[str, str]] = Field(
        description="per loaded checkpoint policy, the backend its head and its fusion run: {name: {head, fusion}}")


class HealthOut(Out):
    status: Literal["ok"]
    version: str
    policies: int
    episodes: int
    viewer_url: Optional[str]
    token_required: bool
    progress: Progress
    messages: list[str]
    cache: CacheInfo
    data_roots: list[str]
    head_backend: Optional[HeadBackendInfo] = None


class LinksOut(Out):
    viewer: Optional[str]
    viewer_proxy: Optional[str]
    docs: str
    openapi: str
    recordings: str
    token_required: bool


# -- data ------------------------------------------------------------------------------------------


class PolicyOut(Out):
    name: str
    path: str
    loaded: bool
    loadable: Optional[bool] = None
    error: Optional[str] = Field(None, description="why it cannot be loaded")
    head: Optional[str] = None
    variant: Optional[str] = None
    grid: Optional[list[int]] = None
    image_size: Optional[list[int]] = None
    chunk: Optional[int] = None
    state_dim: Optional[int] = None
    action_dim: Optional[int] = None
    has_attention: Optional[bool] = None
    load_ms: Num = None


class PoliciesOut(Out):
    policies: list[PolicyOut]


class EpisodeOut(Out):
    id: str = Field(description="<folder>:<episode>")
    path: str
    name: str
    frames: Optional[int] = None
    fps: Num = None
    task: Optional[str] = None
    complete: Optional[bool] = None
    calibrated: Optional[bool] = None
    cameras: Optional[dict[str, Optional[dict[str, int]]]] = None
    keys: Optional[dict[str, list[int]]] = Field(None, description="array name -> shape")
    outcome: Optional[dict[str, Any]] = None
    events: Optional[int] = None
    error: Optional[str] = Field(None, description="why the episode cannot be read")


class EpisodesOut(Out):
    episodes: list[EpisodeOut]


class EpisodeIdsOut(Out):
    ids: list[str]


class CameraOut(Out):
    K: Matrix
    T_world_from_cam: Matrix
    width: int
    height: int


class PredictionOut(Out):
    policy: str
    actions: Matrix = Field(description="(chunk, A) robot units")
    actions_normalized: Matrix
    timing_ms: dict[str, Num]


class FrameOut(Out):
    episode: str
    frame: int
    frames: int
    timestamp: Num
    state: list[Num]
    image_hw: list[int]
    wrist_hw: list[int]
    camera: Optional[CameraOut]
    action: Optional[list[Num]]
    missing: list[str]
    images: dict[str, str] = Field(description="image name -> PNG link")
    depth_png: str
    prediction: Optional[PredictionOut] = None


# -- diagnostics -------------------------------------------------------------------------------------


class HeadStats(Out):
    block: int
    head: int
    entropy: Num
    mean_distance: Num
    self_mass: Num
    neighbourhood_mass: Num
    peak_cell: list[int]
    peak_weight: Num


class AttentionPoints(Out):
    block: int
    head: Optional[int]
    points: Matrix = Field(description="(n, 3) world points of the attended depth cells")
    weights: list[Num]
    cells: list[list[int]]


class AttentionOut(Out):
    policy: str
    episode: str
    frame: int
    blocks: int
    heads_per_block: int
    image_hw: list[int]
    patch: list[int]
    grid: list[int]
    heads: list[HeadStats]
    maps: Optional[list[Any]] = Field(None, description="(blocks, heads, H_p, W_p), with maps=true")
    bias: Optional[list[Any]] = None
    b_row: Optional[list[Any]] = None
    b_col: Optional[list[Any]] = None
    points: Optional[AttentionPoints] = None


class SaliencyOut(Out):
    policy: str
    episode: str
    frame: int
    grid: list[int]
    image_hw: list[int]
    units: str
    objective: Num
    groups: int
    perception_total: Num
    wrist_total: Num
    wrist_fraction: Num
    peak_cell: list[int]
    perception: Optional[list[Any]] = Field(None, description="with maps=true")
    perception_normalized: Optional[list[Any]] = None
    wrist: Optional[list[Any]] = None


class SwapResultOut(Out):
    label: str
    base: dict[str, Any]
    donor: dict[str, Any]
    d_depth: Num
    d_rgb: Num
    ratio: Num = Field(description="d_depth / d_rgb (null when d_rgb is 0)")
    k: int
    units: str


class SwapOut(Out):
    """``mode: single``: one pair (``label``, ``d_depth``, ``d_rgb``, ``ratio``, ``chunks``);
    ``mode: auto``: the summary over the automatic pairs (medians, CI, ``results``, ``planned``)."""

    mode: Literal["single", "auto"]
    label: Optional[str] = None
    d_depth: Num = None
    d_rgb: Num = None
    ratio: Num = None
    k: Optional[int] = None
    units: Optional[str] = None
    chunks: Optional[dict[str, Matrix]] = None
    pairs: Optional[int] = None
    d_depth_median: Num = None
    d_rgb_median: Num = None
    ratio_median: Num = None
    ratio_ci95: Optional[list[Num]] = None
    finite_ratios: Optional[int] = None
    results: Optional[list[SwapResultOut]] = None
    planned: Optional[list[dict[str, Any]]] = None


class ProbeRegionOut(Out):
    r0: int
    c0: int
    r1: int
    c1: int
    cells: int
    source: Optional[str] = Field(None, description="replay, grasp, depth or given (the target region)")


class DepthEditFrameOut(Out):
    episode: str
    frame: int
    region: ProbeRegionOut
    control_region: ProbeRegionOut
    slope: Num
    control_slope: Num
    y: list[Num] = Field(description="readout (mm) per h on the target region")
    y_control: list[Num]


class DepthEditOut(Out):
    """The depth-edit probe (docs/diagnostics.md): slopes in mm of readout per mm of depth."""

    policy: str
    h_mm: list[float]
    readout: Literal["grasp_z", "z_mean"]
    slope: Num
    slope_ci95: list[Num]
    control_slope: Num
    control_slope_ci95: list[Num]
    geometric_slope: Num
    dim_slopes: dict[str, Num]
    control_dim_slopes: dict[str, Num]
    k: int
    n_boot: int
    seed: int
    y_mean: list[Num]
    y_control_mean: list[Num]
    frames: list[DepthEditFrameOut]


class DeletionFrameOut(Out):
    episode: str
    frame: int
    query: list[int]
    block: int


class DeletionOut(Out):
    """Deletion curves (docs/diagnostics.md): delta(k) per ranking, areas, depth and RGB."""

    policy: str
    k: list[int]
    k_max: int
    k_actions: int
    units: Literal["normalized", "raw"]
    n_random: int
    variants: int
    fill: Literal["table", "donor"]
    auc_attention: Num = Field(description="null for policies without cross-attention")
    auc_random: Num
    auc_saliency: Num
    curves: dict[str, list[Num]]
    rgb_auc_attention: Num
    rgb_auc_random: Num
    rgb_auc_saliency: Num
    rgb_curves: dict[str, list[Num]]
    frames: list[DeletionFrameOut]


class SupportResultOut(Out):
    label: str
    grid: list[int]
    rho: Num
    area_px: Num
    covered_cells: int
    n_eff: int
    n_hot_ring: int
    threshold: Num
    background_median: Num
    background_mad: Num
    k: Num
    ring: int
    ring_cells: int


class SupportOut(Out):
    episode: str
    frame: int
    box: list[float]
    k: float
    ring: int
    results: list[SupportResultOut]


class StageOut(Out):
    name: str
    p50_ms: Num
    p95_ms: Num
    mean_ms: Num
    n: int
    source: str


class BudgetOut(Out):
    label: str
    stages: list[StageOut]
    serial_p50_ms: Num
    serial_p95_ms: Num
    control_hz: float
    budget_ms: Num
    headroom_ms: Num
    headroom_p50_ms: Num
    fits: bool
    reps: Optional[int] = None
    infer_p50_ms: Num = None
    infer_p95_ms: Num = None


class ProfileOut(Out):
    policy: str
    budgets: list[BudgetOut]


# -- recordings ------------------------------------------------------------------------------------


class RecordingItem(Out):
    id: str
    bytes: int


class RecordingsOut(Out):
    recordings: list[RecordingItem]


class RecordingOut(Out):
    id: str
    frames: int
    entities: list[str]
    bytes: int
    url: str = Field(description="the .rrd download")
    viewer: str = Field(description="rerun's web viewer on it")


class UrlOut(Out):
    url: str


# -- rollouts --------------------------------------------------------------------------------------


class EstopOut(Out):
    """The e-stop latch (the service's: it exists whether or not a run is active)."""

    state: Optional[str] = Field(None, description="clear or latched")
    latched: bool
    source: Optional[str] = Field(None, description="who latched it: viewer, api, cli, bridge, ...")
    reason: Optional[str] = None
    count: int
    latched_at_ms: Num = Field(None, description="when the e-stop latched: wall-clock ms since the epoch")
    cleared_by: Optional[str] = Field(None, description="who cleared the last latch")
    cleared_at_ms: Num = None
    text: Optional[str] = Field(None, description="the line the viewer's banner and status line show")


class RolloutRecordingOut(Out):
    """A recorded rollout episode, named ``<policy>_<task>_seed<S>_<outcome>``."""

    id: str = Field(description="its episode id (GET /api/episodes/{id})")
    name: str
    policy: Optional[str] = None
    task: Optional[str] = None
    seed: Optional[int] = None
    outcome: str = Field(description="success, failure, stopped, unfinished (step limit) or interrupted")
    failure: Optional[str] = Field(None, description="the task's failure class (empty, multi, timeout, ...)")
    steps: Optional[int] = None
    interventions_by_rule: dict[str, int] = Field(default_factory=dict, description=(
        "steps changed or held, by the rule that fired: clip, workspace, step limit, non-finite action, "
        "stale observation, deadline, e-stop"))
    clip_minor: Optional[int] = Field(None, description=(
        "steps with a clip within the tolerance (1 % of the limit's range): applied, not an intervention"))
    error: Optional[str] = Field(None, description="why a damaged recording (outcome `damaged`) cannot be read")


class RolloutStatusOut(Out):
    """``state`` is ``idle`` before the first run; the run's figures come once one started."""

    state: str
    record_root: str
    recorded: list[str] = Field(description="episode ids recorded by this server's rollouts")
    run_recorded: list[str] = Field(default_factory=list, description=(
        "episode ids recorded by the current (or last) run only; cleared when a run starts"))
    recording: list[str] = Field(default_factory=list, description="episode folders being written now")
    recordings: list[RolloutRecordingOut] = Field(default_factory=list, description=(
        "the recorded episodes with policy, task, seed, outcome and failure class"))
    config: dict[str, Any]
    error: Optional[str]
    episode: Optional[int] = None
    step: Optional[int] = None
    estop: Optional[EstopOut] = None
    stats: Optional[dict[str, Any]] = None
    results: Optional[list[dict[str, Any]]] = None
    trigger_ms: Num = Field(None, description="estop: time until the latch was set")


# -- studies ---------------------------------------------------------------------------------------


class StudySummary(Out):
    name: str
    task: str
    cells: int
    finished: int
    folder: str


class StudiesOut(Out):
    studies: list[StudySummary]


class UnfinishedCell(Out):
    name: str
    key: str
    status: str


class StudyReportOut(Out):
    """``stereopatch study report``'s JSON: finished cells with their splits and intervals, groups
    (seeds pooled), unfinished cells."""

    name: str
    task: str
    cells: list[dict[str, Any]]
    groups: list[dict[str, Any]]
    unfinished: list[UnfinishedCell]
    milestone_order: Optional[list[str]] = None


class CellEpisode(Out):
    index: int
    seed: int
    split: Optional[str]
    kind: Optional[str]
    success: bool
    failure: Optional[str]
    milestones: dict[str, Any]
    steps: Optional[int]
    recorded: bool


class CellEpisodesOut(Out):
    study: str
    cell: str
    name: str
    variant: Optional[str]
    head: Optional[str]
    coverage: Any
    policy_available: bool
    episodes: list[CellEpisode]


class OpenedEpisodeOut(Out):
    policy: str
    episode: Optional[str]
    rerun: bool = Field(description="the episode was recorded again for this")
    outcome_matches: Optional[bool]
    success: bool
    failure: Optional[str]
    link: Optional[str] = Field(None, description="a deep link to the opened view in the viewer (docs/app.md, "
                                              "\"Links and keys\"); null without a viewer")
