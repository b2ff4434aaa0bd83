"""Core data types shared by the model library, the data layer and the workbench.

Conventions (docs/architecture.md, conventions):
- images are ``(H, W, 3) uint8``; depth is ``(H, W) float32`` metres registered to the reference
  (left) RGB image; ``0`` or a non-finite value marks an invalid depth pixel;
- cameras follow OpenCV: x right, y down, z forward; ``K`` maps camera coordinates to pixels whose
  integer coordinates are pixel centres (``u = 0`` is the centre of the first column);
- batched variants add a leading ``B`` to every array.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np


class ShapeError(ValueError):
    """An array has the wrong shape or dtype; the message names expected and actual shapes."""


def _check(name: str, arr: np.ndarray, ndim: int, last: int | None = None) -> None:
    if not isinstance(arr, np.ndarray):
        raise ShapeError(f"{name}: expected a numpy array, got {type(arr).__name__}")
    if arr.ndim != ndim or (last is not None and arr.shape[-1] != last):
        want = f"{ndim}-D" + (f" with last dim {last}" if last is not None else "")
        raise ShapeError(f"{name}: expected {want}, got shape {tuple(arr.shape)}")


def scale_intrinsics(K: np.ndarray, src_wh: tuple[int, int], dst_wh: tuple[int, int]) -> np.ndarray:
    """``K`` for an image resized from ``src_wh`` to ``dst_wh`` (width, height), pixel-centre convention:
    ``u' = (u + 0.5) * s - 0.5``."""
    sx = dst_wh[0] / src_wh[0]
    sy = dst_wh[1] / src_wh[1]
    K = np.asarray(K, dtype=np.float64)
    out = K.copy()
    out[0, 0] = K[0, 0] * sx
    out[0, 1] = K[0, 1] * sx
    out[1, 1] = K[1, 1] * sy
    out[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    out[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return out


@dataclass(frozen=True)
class CameraModel:
    """A pinhole camera: intrinsics ``K (3, 3)``, pose ``T_world_from_cam (4, 4)``, image size."""

    K: np.ndarray  # (3, 3) float64
    T_world_from_cam: np.ndarray  # (4, 4) float64, OpenCV camera frame -> world
    width: int
    height: int

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        T = np.asarray(self.T_world_from_cam, dtype=np.float64)
        if K.shape != (3, 3):
            raise ShapeError(f"CameraModel.K: expected (3, 3), got {K.shape}")
        if T.shape != (4, 4):
            raise ShapeError(f"CameraModel.T_world_from_cam: expected (4, 4), got {T.shape}")
        if not (np.isfinite(K).all() and np.isfinite(T).all()):
            raise ValueError("CameraModel: K and T_world_from_cam must be finite")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"CameraModel: image size must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "T_world_from_cam", T)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @property
    def T_cam_from_world(self) -> np.ndarray:
        """Inverse pose ``(4, 4)``: world -> camera."""
        R = self.T_world_from_cam[:3, :3]
        t = self.T_world_from_cam[:3, 3]
        out = np.eye(4)
        out[:3, :3] = R.T
        out[:3, 3] = -R.T @ t
        return out

    def resized(self, width: int, height: int) -> "CameraModel":
        """The same camera for the image resized to ``width x height`` (see :func:`scale_intrinsics`)."""
        K = scale_intrinsics(self.K, (self.width, self.height), (width, height))
        return CameraModel(K=K, T_world_from_cam=self.T_world_from_cam, width=width, height=height)

    def to_dict(self) -> dict[str, Any]:
        return {
            "K": self.K.tolist(),
            "T_world_from_cam": self.T_world_from_cam.tolist(),
            "width": self.width,
            "height": self.height,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "CameraModel":
        try:
            return cls(K=np.array(d["K"]), T_world_from_cam=np.array(d["T_world_from_cam"]),
                       width=int(d["width"]), height=int(d["height"]))
        except KeyError as e:
            raise ValueError(f"camera description lacks the key {e}") from None


@dataclass
class Observation:
    """One observation of the scene and the robot (docs/architecture.md, conventions).

    rgb        (H, W, 3) uint8   reference (left) top-view image
    depth      (H, W) float32    metres, registered to ``rgb``; 0 / non-finite = invalid
    wrist      (h, w, 3) uint8   wrist-camera image
    state      (S,) float32      robot state (e.g. gripper position and opening)
    camera     CameraModel of the reference image, or None when uncalibrated
    rgb_right  (H, W, 3) uint8   right stereo image, optional
    """

    rgb: np.ndarray
    depth: np.ndarray
    wrist: np.ndarray
    state: np.ndarray
    camera: CameraModel | None = None
    rgb_right: np.ndarray | None = None
    timestamp: float = 0.0
    extras: dict[str, Any] = field(default_factory=dict)

    def validate(self) -> "Observation":
        """Check shapes and dtypes; raise ShapeError naming the offending field."""
        _check("Observation.rgb", self.rgb, 3, 3)
        _check("Observation.depth", self.depth, 2)
        _check("Observation.wrist", self.wrist, 3, 3)
        _check("Observation.state", self.state, 1)
        if self.rgb.dtype != np.uint8 or self.wrist.dtype != np.uint8:
            raise ShapeError(f"Observation: rgb and wrist must be uint8, got {self.rgb.dtype}/{self.wrist.dtype}")
        if self.depth.shape != self.rgb.shape[:2]:
            raise ShapeError(
                f"Observation.depth: expected {self.rgb.shape[:2]} (registered to rgb), got {self.depth.shape}")
        if self.rgb_right is not None and self.rgb_right.shape != self.rgb.shape:
            raise ShapeError(f"Observation.rgb_right: expected {self.rgb.shape}, got {self.rgb_right.shape}")
        if self.camera is not None and (self.camera.height, self.camera.width) != self.rgb.shape[:2]:
            raise ShapeError(
                f"Observation.camera: camera is {self.camera.width}x{self.camera.height} but rgb is "
                f"{self.rgb.shape[1]}x{self.rgb.shape[0]}")
        return self

    def replace(self, **changes: Any) -> "Observation":
        return dataclasses.replace(self, **changes)


@dataclass
class ObservationBatch:
    """Batched observation: every array gets a leading B (cameras are kept as a list)."""

    rgb: np.ndarray  # (B, H, W, 3) uint8
    depth: np.ndarray  # (B, H, W) float32
    wrist: np.ndarray  # (B, h, w, 3) uint8
    state: np.ndarray  # (B, S) float32
    cameras: list[CameraModel | None]

    def __len__(self) -> int:
        return int(self.rgb.shape[0])

    @classmethod
    def stack(cls, obs: list[Observation]) -> "ObservationBatch":
        if not obs:
            raise ValueError("ObservationBatch.stack: empty list")
        for o in obs:
            o.validate()
        shapes = {(o.rgb.shape, o.wrist.shape, o.state.shape) for o in obs}
        if len(shapes) != 1:
            raise ShapeError(f"ObservationBatch.stack: observations differ in shape: {sorted(shapes)}")
        return cls(
            rgb=np.stack([o.rgb for o in obs]),
            depth=np.stack([np.asarray(o.depth, dtype=np.float32) for o in obs]),
            wrist=np.stack([o.wrist for o in obs]),
            state=np.stack([np.asarray(o.state, dtype=np.float32) for o in obs]),
            cameras=[o.camera for o in obs],
        )


@dataclass
class ActionChunk:
    """A chunk of ``H_chunk`` future actions in robot units: ``actions (H_chunk, A) float32``."""

    actions: np.ndarray
    names: tuple[str, ...] = ()
    start_step: int = 0


@dataclass
class Trace:
    """What the capture path returns (only when ``capture=True``); every tensor has a leading B.

    alpha   list over fusion blocks l of (B, heads, N_p, N_p): rows = RGB patches, cols = depth
            patches, each row sums to 1
    b_row   list over blocks of (2*H_p - 1,) relative row-offset bias, index dy + H_p - 1
    b_col   list over blocks of (2*W_p - 1,) relative column-offset bias, index dx + W_p - 1
    R0, D0  (B, N_p, C) projected RGB / depth tokens before fusion
    T_sp    (B, N_p, C) perception output tokens (StereoPatch tokens, or the control's tokens)
    wrist   (B, N_w, C_h) wrist tokens (filled by the policy), optional
    grid    (H_p, W_p)
    """

    grid: tuple[int, int]
    alpha: list[Any] = field(default_factory=list)
    b_row: list[Any] = field(default_factory=list)
    b_col: list[Any] = field(default_factory=list)
    R0: Any = None
    D0: Any = None
    T_sp: Any = None
    wrist: Any = None
    extras: dict[str, Any] = field(default_factory=dict)


@dataclass
class PolicyOutput:
    """``actions (H_chunk, A)`` (or ``(B, H_chunk, A)`` batched) in robot units, optional trace,
    per-stage wall-clock timing in milliseconds."""

    actions: np.ndarray
    trace: Trace | None = None
    timing: dict[str, float] = field(default_factory=dict)
    actions_normalized: np.ndarray | None = None
