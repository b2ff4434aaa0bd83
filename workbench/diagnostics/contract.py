"""The policy contract of the diagnostics (docs/diagnostics.md, "The policy contract").

Every panel and command of the diagnostics reaches a policy through :class:`DiagnosablePolicy`
only: what it observes (:class:`ObservationSpec`), batched inference (``predictor``), one frame's
analysis with attention capture and input saliency (``analyze``), the layout of the tokens the
captured attention and the action head read (:class:`TokenLayout`), and the capabilities it has.
A diagnostic that needs a capability the policy lacks calls :func:`require`, which raises
:class:`MissingCapability` with one line ``policy X lacks <capability>: <why>`` (an HTTP 422 in the
API, a one-line error on the command line) instead of failing somewhere inside.

This module is the pure protocol and its data types; it imports nothing of the diagnostics. The
bundled StereoPatch policies (``stereopatch.model.policy.Policy``) get the contract from
``adapter.StereoPatchDiagnosable``; ``adapter.as_diagnosable`` wraps a Policy once (the wrapper is
kept with the Policy object) and passes an object that already satisfies the protocol through.
"""

from __future__ import annotations

import enum
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

from workbench.errors import MissingCapability

if TYPE_CHECKING:
    from stereopatch.core.types import Observation

__all__ = ["Capability", "CameraSpec", "ObservationSpec", "TokenSlot", "TokenLayout", "DiagnosablePolicy",
           "MissingCapability", "BatchedPredictor", "require", "TOKEN_KINDS"]


class Capability(str, enum.Enum):
    """What a policy offers the diagnostics (the value is the name the one-line error uses)."""

    BATCHED = "batched inference"          # many observations in one call (swaps, probes)
    ATTENTION = "attention capture"        # cross-attention maps per block and head
    SALIENCY = "input saliency"            # action-response gradients per camera image / depth map
    DEPTH_INPUT = "depth input"            # reads a depth map (depth edits, depth swaps)
    SUPPORT = "a patch grid"               # a patch grid on the scene camera (support, patch queries)
    SWAPS_RGB = "RGB swaps"                # RGB image replaceable on its own
    SWAPS_DEPTH = "depth swaps"            # depth map replaceable on its own
    LATENCY = "per-stage latency"          # per-stage latency profile


TOKEN_KINDS = ("camera_cell", "state", "latent", "wrist", "other")


@dataclass(frozen=True)
class CameraSpec:
    """One camera a policy reads: ``image_shape (H, W, 3)`` uint8; ``has_depth`` whether a registered
    depth map ``(H, W)`` float32 metres comes with it; ``intrinsics`` 3x3 K when the policy knows it."""

    name: str
    image_shape: tuple[int, ...]
    has_depth: bool = False
    intrinsics: np.ndarray | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "image_shape": list(self.image_shape), "has_depth": self.has_depth,
                "intrinsics": None if self.intrinsics is None else np.asarray(self.intrinsics).tolist()}


@dataclass(frozen=True)
class ObservationSpec:
    """What a policy observes and outputs: its cameras, the state and action dimensions and units,
    and the patch grid of the scene camera (None for a policy without one)."""

    cameras: tuple[CameraSpec, ...]
    state_dim: int
    action_dim: int
    state_units: str = "robot units"
    action_units: str = "robot units"
    grid: tuple[int, int] | None = None

    def camera(self, name: str) -> CameraSpec:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"no camera {name!r}; the policy reads {', '.join(c.name for c in self.cameras)}")

    def to_dict(self) -> dict[str, Any]:
        return {"cameras": [c.to_dict() for c in self.cameras], "state_dim": self.state_dim,
                "action_dim": self.action_dim, "state_units": self.state_units, "action_units": self.action_units,
                "grid": None if self.grid is None else list(self.grid)}


@dataclass(frozen=True)
class TokenSlot:
    """One memory token: ``kind`` in :data:`TOKEN_KINDS`; camera cells name their camera, grid
    ``cell (row, col)`` (on ``stream``'s grid) and the stream (``"rgbd"`` fused, ``"rgb"`` / ``"depth"``
    for separate token groups); ``step`` is the observation step (0 = oldest)."""

    kind: str
    camera: str | None = None
    cell: tuple[int, int] | None = None
    stream: str | None = None
    step: int = 0

    def __post_init__(self):
        if self.kind not in TOKEN_KINDS:
            raise ValueError(f"token kind must be one of {', '.join(TOKEN_KINDS)}, got {self.kind!r}")
        if (self.kind == "camera_cell") != (self.cell is not None and self.camera is not None):
            raise ValueError("a camera_cell token names its camera and cell, and only a camera_cell does")


@dataclass(frozen=True)
class TokenLayout:
    """The layout of a token memory, one :class:`TokenSlot` per token in memory order; ``grids``
    the cell grid ``(rows, cols)`` of each ``(camera, stream)``."""

    slots: tuple[TokenSlot, ...]
    grids: Mapping[tuple[str, str | None], tuple[int, int]] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.slots)

    def indices(self, kind: str) -> np.ndarray:
        return np.asarray([i for i, s in enumerate(self.slots) if s.kind == kind], np.int64)

    def camera_cells(self, camera: str, stream: str | None = None, step: int | None = None) -> list[tuple[int, int]]:
        return [s.cell for s in self.slots if s.kind == "camera_cell" and s.camera == camera
                and (stream is None or s.stream == stream) and (step is None or s.step == step)]

    def counts(self) -> dict[str, int]:
        out = {k: 0 for k in TOKEN_KINDS}
        for s in self.slots:
            out[s.kind] += 1
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"length": len(self), "counts": self.counts(),
                "grids": [{"camera": c, "stream": s, "grid": list(g)} for (c, s), g in self.grids.items()],
                "slots": [{"kind": s.kind, "camera": s.camera, "cell": None if s.cell is None else list(s.cell),
                           "stream": s.stream, "step": s.step} for s in self.slots]}

    @staticmethod
    def grid_cells(camera: str, grid: tuple[int, int], stream: str | None = None, step: int = 0) -> list[TokenSlot]:
        """A camera's cells in row-major order."""
        return [TokenSlot("camera_cell", camera, (r, c), stream, step) for r in range(grid[0]) for c in range(grid[1])]


PredictFn = Callable[[list, "np.ndarray | None"], tuple[np.ndarray, np.ndarray]]


@runtime_checkable
class DiagnosablePolicy(Protocol):
    """What the diagnostics need of a policy (docs/diagnostics.md, "The policy contract").

    name                  a short name for messages
    observation_spec()    :class:`ObservationSpec`
    capabilities()        the :class:`Capability` set it offers
    lacks(cap)            one phrase: why it lacks ``cap`` (for the one-line error)
    token_layout()        the action head's memory (:class:`TokenLayout`)
    attention_layout()    the keys of every captured attention map (:class:`TokenLayout`)
    predictor(steps, hold) batched ``predict(observations, noise) -> (normalised, robot units)``,
                          each ``(B, chunk, A)``; may offer ``swaps(rows, noise)`` (see engine)
    sample_noise(n, seed, steps)  per-observation sampler noise, observation axis first, or None
    analyze(obs, ...)     one frame: a ``stereopatch_paths.FrameAnalysis`` (actions, attention
                          (``AttentionBundle`` or None) and saliency)
    saliency(obs, ...)    ``(saliency.Saliency, normalised actions (chunk, A))`` of one frame
    profile(obs, ...)     per-stage latency budgets (``timing.LatencyBudget`` list)
    """

    name: str

    def observation_spec(self) -> ObservationSpec: ...

    def capabilities(self) -> frozenset[Capability]: ...

    def lacks(self, capability: Capability) -> str: ...

    def token_layout(self) -> TokenLayout: ...

    def attention_layout(self) -> TokenLayout: ...

    def predictor(self, steps: int | None = None, hold: AbstractContextManager | None = None) -> PredictFn: ...

    def sample_noise(self, n: int, seed: int, steps: int | None = None) -> np.ndarray | None: ...

    def analyze(self, obs: "Observation", *, noise: Any = None, seed: int = 0, steps: int | None = None,
                units: str = "normalized", with_points: bool = True, saliency: bool = True) -> Any: ...

    def saliency(self, obs: "Observation", *, noise: Any = None, seed: int = 0, steps: int | None = None,
                 units: str = "normalized") -> tuple[Any, np.ndarray]: ...

    def profile(self, obs: "Observation", **kw: Any) -> list[Any]: ...


def require(policy: DiagnosablePolicy, *caps: Capability) -> None:
    """Raise :class:`MissingCapability` (one line) for the first of ``caps`` ``policy`` lacks."""
    have = policy.capabilities()
    for cap in caps:
        if cap not in have:
            raise MissingCapability(f"policy {policy.name!r} lacks {cap.value}: {policy.lacks(cap)}")


class BatchedPredictor:
    """A ``predict`` for a policy whose batched inference is a function
    ``infer(observations, noise) -> (normalised, robot units)`` (for policies outside the bundle)."""

    def __init__(self, infer: Callable[[list, Any], tuple[np.ndarray, np.ndarray]],
                 hold: AbstractContextManager | None = None):
        from contextlib import nullcontext

        self.infer, self.hold = infer, hold if hold is not None else nullcontext()

    def __call__(self, obs: Sequence[Any], noise: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        with self.hold:
            A_n, A = self.infer(list(obs), noise)
        return np.asarray(A_n), np.asarray(A)
