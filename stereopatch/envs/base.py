"""The environment protocol (docs/architecture.md, conventions).

The built-in simulator, a remote robot behind the bridge and any foreign simulator all look like
this to the rollout runner::

    obs = env.reset(seed)                     # Observation
    obs, info = env.step(action)              # action (A,) float32 in robot units; StepInfo
    env.spec                                  # EnvSpec: bounds, names, rate, cameras, workspace
    env.close()

``StepInfo.milestones`` are cumulative over the episode (once reached, a milestone stays reached);
``failure`` names the failure class once the episode has failed (``"empty"``, ``"multi"``,
``"timeout"``, or a task-specific class), otherwise ``None``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from stereopatch.core.types import Observation


@dataclass(frozen=True)
class EnvSpec:
    """What a runner and a policy need to know about an environment.

    action_low/high  (A,) float32 bounds of the action vector (robot units: metres, gripper [0, 1])
    action_names     A names, e.g. ``("x", "y", "z", "gripper")``
    state_names      S names of ``Observation.state``
    control_hz       control rate: one ``step`` per 1 / control_hz seconds of simulated time
    camera_names     cameras in the observation (the first one is the reference camera)
    image_sizes      camera name -> (H, W)
    workspace_low/high (3,) float32 box (metres, world frame) the gripper target is clipped to
    max_steps        episode length limit (steps) after which the episode times out
    task             task name
    stereo_baseline  metres between the left (reference) and right cameras along camera x; 0 if none
    depth_range      (near, far) metres of the scene depth seen by the reference camera
    extras           anything task specific (JSON-serialisable)
    """

    action_low: np.ndarray
    action_high: np.ndarray
    action_names: tuple[str, ...]
    state_names: tuple[str, ...]
    control_hz: float
    camera_names: tuple[str, ...]
    image_sizes: dict[str, tuple[int, int]]
    workspace_low: np.ndarray
    workspace_high: np.ndarray
    max_steps: int
    task: str = ""
    stereo_baseline: float = 0.0
    depth_range: tuple[float, float] = (0.0, 0.0)
    extras: dict[str, Any] = field(default_factory=dict)

    @property
    def action_dim(self) -> int:
        return len(self.action_names)

    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    def clip_action(self, action: np.ndarray) -> np.ndarray:
        """``action`` clipped to ``[action_low, action_high]`` as float32 ``(A,)``."""
        a = np.asarray(action, dtype=np.float32).reshape(-1)
        if a.shape[0] != self.action_dim:
            raise ValueError(f"action: expected {self.action_dim} values {self.action_names}, got {a.shape[0]}")
        return np.clip(a, self.action_low, self.action_high)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable description (bridge handshake, episode manifests)."""
        return {
            "action_low": [float(x) for x in self.action_low],
            "action_high": [float(x) for x in self.action_high],
            "action_names": list(self.action_names),
            "state_names": list(self.state_names),
            "control_hz": float(self.control_hz),
            "camera_names": list(self.camera_names),
            "image_sizes": {k: [int(v[0]), int(v[1])] for k, v in self.image_sizes.items()},
            "workspace_low": [float(x) for x in self.workspace_low],
            "workspace_high": [float(x) for x in self.workspace_high],
            "max_steps": int(self.max_steps),
            "task": self.task,
            "stereo_baseline": float(self.stereo_baseline),
            "depth_range": [float(self.depth_range[0]), float(self.depth_range[1])],
            "extras": dict(self.extras),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "EnvSpec":
        return cls(
            action_low=np.asarray(d["action_low"], dtype=np.float32),
            action_high=np.asarray(d["action_high"], dtype=np.float32),
            action_names=tuple(d["action_names"]),
            state_names=tuple(d["state_names"]),
            control_hz=float(d["control_hz"]),
            camera_names=tuple(d["camera_names"]),
            image_sizes={k: (int(v[0]), int(v[1])) for k, v in d["image_sizes"].items()},
            workspace_low=np.asarray(d["workspace_low"], dtype=np.float32),
            workspace_high=np.asarray(d["workspace_high"], dtype=np.float32),
            max_steps=int(d["max_steps"]),
            task=str(d.get("task", "")),
            stereo_baseline=float(d.get("stereo_baseline", 0.0)),
            depth_range=tuple(d.get("depth_range", (0.0, 0.0))),  # type: ignore[arg-type]
            extras=dict(d.get("extras", {})),
        )


@dataclass
class StepInfo:
    """Outcome bookkeeping after a step (or after ``reset``, with ``step == 0``).

    success     the task's success condition holds (the episode ends)
    milestones  name -> reached so far (cumulative over the episode)
    failure     None, or the failure class: ``"empty"`` (nothing lifted), ``"multi"`` (more than one
                item lifted), ``"timeout"``, or a task-specific class (e.g. ``"dropped"``)
    done        the episode is over (success, failure, or the step limit)
    step        number of steps taken since reset
    extras      task-specific numbers (e.g. lifted heights), JSON-serialisable
    """

    success: bool = False
    milestones: dict[str, bool] = field(default_factory=dict)
    failure: str | None = None
    done: bool = False
    step: int = 0
    extras: dict[str, Any] = field(default_factory=dict)

    def outcome(self) -> dict[str, Any]:
        """The episode outcome in the episode store's manifest form: ``success``, ``milestones``
        (name -> reached), ``failure_class``, ``steps``."""
        return {"success": bool(self.success), "milestones": {k: bool(v) for k, v in self.milestones.items()},
                "failure_class": self.failure, "steps": int(self.step)}


@runtime_checkable
class Env(Protocol):
    """Anything the runner can drive: the built-in simulator, the robot bridge client, ..."""

    @property
    def spec(self) -> EnvSpec: ...

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> Observation: ...

    def step(self, action: np.ndarray) -> tuple[Observation, StepInfo]: ...

    def close(self) -> None: ...


def xyz_gripper_action(action: Any) -> np.ndarray:
    """``action`` as the tasks' float64 ``(4,)`` vector (target x, y, z in metres, gripper command),
    refused with a ValueError naming the problem when it has another length or a non-finite value."""
    a = np.asarray(action, dtype=np.float64).reshape(-1)
    if a.shape[0] != 4:
        raise ValueError(f"action: expected 4 values (x, y, z, gripper), got {a.shape[0]}")
    if not np.isfinite(a).all():
        raise ValueError(f"action: non-finite values {a.tolist()}")
    return a
