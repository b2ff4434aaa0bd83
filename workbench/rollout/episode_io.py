"""What a live run writes for each episode: the recording's metadata and frames, the episode
folder's name and outcome word, and the result dict a run reports (``runner.py`` calls these; the
rollout service names recordings with :func:`outcome_word`)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from stereopatch.core.types import CameraModel, Observation
from stereopatch.envs.base import StepInfo


def episode_meta(run: Any, obs: Observation, seed: int, i: int) -> Any:
    """The recording's ``EpisodeMeta`` of episode ``i`` of ``run`` (a Runner): rate, task, cameras
    (the right one when the observation carries it), names, provenance, safety and timing limits."""
    from stereopatch.data.store import EpisodeMeta

    cams = {"rgb": obs.camera}
    right = obs.extras.get("camera_right")
    if isinstance(right, CameraModel) and obs.rgb_right is not None:
        cams["rgb_right"] = right
    spec = run.spec
    return EpisodeMeta(
        fps=run.rate_hz, task=spec.task, cameras=cams, state_names=list(spec.state_names),
        action_names=list(spec.action_names),
        source={"recorder": "workbench.rollout", "env": run.env_name, "policy": run.policy_name, "seed": seed,
                "episode": i, "options": run.config.options},
        extra={"safety": run.safety.config.to_dict(), "spec": spec.to_dict(),
               "mode": getattr(run.controller, "mode", None), "realtime": run.config.realtime,
               "rate_hz": run.rate_hz, "watchdog": {"max_obs_age_s": run.watchdog.max_obs_age_s,
                                                    "deadline_s": run.watchdog.deadline_s}})


def recorded_frame(obs: Observation, action: np.ndarray, dec: Any, intervened: bool, timing: dict[str, float],
                   t_wall: float, chunk_shape: tuple[int, int] | None) -> dict[str, Any]:
    """One recorded step: the observation the action was computed from, the sent and the policy's
    action, flags, timings, and the predicted chunk (NaN when the controller predicts chunks but
    had none yet)."""
    f: dict[str, Any] = {"rgb": obs.rgb, "depth": obs.depth, "wrist": obs.wrist, "state": obs.state,
                         "action": action, "policy_action": dec.action,
                         "replanned": np.bool_(dec.replanned), "intervened": np.bool_(intervened),
                         "timestamp": np.float64(obs.timestamp), "t_wall": np.float64(t_wall),
                         **{k: np.float32(v) for k, v in timing.items()}}
    if obs.rgb_right is not None:
        f["rgb_right"] = obs.rgb_right
    if chunk_shape is not None:
        f["predicted_actions"] = dec.chunk if dec.chunk is not None else np.full(chunk_shape, np.nan, np.float32)
    return f


def episode_prefix(name: str | None, seed: int, policy_name: str, task: str) -> str:
    """The recorded episode's folder prefix (RunConfig.name, else ``<policy>_<task>_seed<S>``)."""
    if name:
        return f"{name}_{seed:06d}"
    pol = Path(str(policy_name)).name if policy_name else "controller"
    return f"{safe_name(pol)}_{safe_name(task or 'env')}_seed{int(seed)}"


def outcome_word(success: bool, failure: str | None, stopped: str | None) -> str:
    """The outcome part of a recorded episode's name: ``success``, ``stopped`` (ended by a stop
    before success), ``failure`` (the task reported a failure class), ``unfinished`` (no verdict
    when the step limit ended it); ``interrupted`` is given to episodes that broke off."""
    if success:
        return "success"
    if stopped:
        return "stopped"
    return "failure" if failure else "unfinished"


def safe_name(name: str) -> str:
    """A folder-name-safe piece of a name (letters, digits, ``.``, ``_``, ``-``)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "-", name).strip(".-") or "x"


def episode_result(index: int, seed: int, policy_name: str, task: str, outcome: str, info: StepInfo, steps: int,
                   stopped: str | None, path: Any, error: str | None, **extra: Any) -> dict[str, Any]:
    """The result dict a run reports for one episode (``Runner.results``)."""
    return {"episode": index, "seed": seed, "policy": policy_name or None, "task": task, "outcome": outcome,
            "success": bool(info.success) and outcome == "success", "failure": info.failure,
            "milestones": dict(info.milestones), "steps": steps, "stopped": stopped, **extra,
            "path": str(path) if path else None, "error": error}
