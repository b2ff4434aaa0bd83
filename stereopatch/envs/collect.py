"""``stereopatch collect``: record scripted-expert demonstrations into native episodes.

Episode ``i`` is reset with seed ``seed + i`` (the expert's noise too), so a collection is
reproducible from its command line. Each episode folder ``OUT/episode_XXXXXX`` holds one frame per
control step: the observation *before* the step and the action taken (keys ``rgb``,
``rgb_right``, ``depth``, ``wrist``, ``state``, ``action``, ``timestamp``), and its manifest records
the expert's outcome (success, cumulative milestones, failure class, steps).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro

from stereopatch.core.types import Observation
from .base import StepInfo


def episode_meta(env: Any, seed: int, options: dict[str, Any], expert: Any, depth_source: str):
    """The EpisodeMeta of an episode recorded from the built-in simulator."""
    import mujoco

    from ..data.store import EpisodeMeta

    spec = env.spec
    return EpisodeMeta(
        fps=float(spec.control_hz), task=spec.task,
        cameras={"rgb": env.camera("left"), "rgb_right": env.camera("right")},
        state_names=list(spec.state_names), action_names=list(spec.action_names),
        units={"state": "m (xyz, opening)", "action": "m (target xyz), gripper command 0 open .. 1 closed"},
        source={"recorder": "stereopatch collect", "simulator": f"mujoco {mujoco.__version__}", "seed": int(seed),
                "options": options, "expert": type(expert).__name__, "expert_noise": float(expert.noise),
                "depth_source": depth_source},
        extra={"env_spec": spec.to_dict(), "stereo_baseline": float(spec.stereo_baseline),
               "wrist_K": env.camera("wrist").K.tolist(),
               "wrist_note": "the wrist camera moves with the gripper; its pose is not stored"},
    )


def _frame(obs: Observation, action: np.ndarray, depth: np.ndarray) -> dict[str, np.ndarray]:
    return {"rgb": obs.rgb, "rgb_right": obs.rgb_right, "depth": depth, "wrist": obs.wrist,
            "state": obs.state, "action": np.asarray(action, dtype=np.float32),
            "timestamp": np.float64(obs.timestamp)}


def collect_episodes(task: str, episodes: int, out: str | os.PathLike, seed: int = 0, *,
                     preset: str = "compact", split: str | None = None, depth: str = "rendered",
                     noise: float = 1.0, overwrite: bool = False, fsync: bool = True,
                     progress: bool = True, env_kwargs: dict[str, Any] | None = None,
                     options: dict[str, Any] | None = None) -> dict[str, Any]:
    """Record ``episodes`` expert episodes of ``task`` into ``out``; returns a summary dict
    (episodes, successes, success_rate, failures per class, frames, seconds, paths).
    ``options`` are the reset options of every episode (e.g. ``{"anchor": 3}`` for pick_place)."""
    from tqdm import tqdm

    from ..data.store import EpisodeWriter
    from stereopatch.data.depth import make_depth_source
    from .experts import make_expert
    from .tasks import make_env

    if task.startswith(ROBOSUITE):
        if split is not None or depth != "rendered" or options:
            raise ValueError(f"{task}: --split, --depth and reset options apply to the built-in tasks only "
                             "(robosuite renders its own metric depth)")
        return collect_robosuite(task, episodes, out, seed, noise=noise, overwrite=overwrite, fsync=fsync,
                                 progress=progress, env_kwargs={"preset": preset, **(env_kwargs or {})})
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    kw = dict(env_kwargs or {})
    if split is not None:
        kw["split"] = split
    env = make_env(task, preset=preset, **kw)
    source = make_depth_source(depth) if depth != "rendered" else None
    expert = make_expert(env, noise=noise)
    summary: dict[str, Any] = {"task": task, "episodes": 0, "successes": 0, "failures": {}, "frames": 0,
                               "out": str(out), "paths": []}
    t0 = time.perf_counter()
    bar = tqdm(range(episodes), desc=f"collect {task}", unit="ep", disable=not progress)
    try:
        for i in bar:
            s = int(seed) + i
            path = out / f"episode_{i:06d}"
            obs = env.reset(s, options=dict(options) if options else None)
            expert.reset(s)
            meta = episode_meta(env, s, {**({"split": split} if split else {}), **(options or {})}, expert, depth)
            info: StepInfo = env.info
            with EpisodeWriter(path, meta, flush_every=20, overwrite=overwrite, fsync=fsync) as w:
                while not info.done:
                    action = expert.act(obs, info)
                    d = source.compute(obs) if source is not None else obs.depth
                    w.append(_frame(obs, action, d))
                    obs, info = env.step(action)
                w.close({**info.outcome(), "seed": s})
            _count(summary, info, path)
            bar.set_postfix(success=f"{summary['successes']}/{summary['episodes']}")
    finally:
        bar.close()
        env.close()
    return _finished(summary, t0)


ROBOSUITE = "robosuite/"


def robosuite_episode_meta(env: Any, seed: int, expert: Any):
    """The EpisodeMeta of an episode recorded from a robosuite task (reference camera ``rgb``, the
    eye-in-hand ``wrist``; no right camera)."""
    from ..data.store import EpisodeMeta

    spec = env.spec
    ref, wrist = spec.camera_names[0], spec.camera_names[1]
    return EpisodeMeta(
        fps=float(spec.control_hz), task=spec.task,
        cameras={"rgb": env.camera(ref)},
        state_names=list(spec.state_names), action_names=list(spec.action_names),
        units={"state": "m (xyz, opening)",
               "action": "m (target xyz), gripper command 0 open .. 1 closed"},
        source={"recorder": "stereopatch collect", "simulator": str(spec.extras.get("simulator", "robosuite")),
                "seed": int(seed), "options": {}, "expert": type(expert).__name__,
                "expert_noise": float(expert.noise), "depth_source": "rendered"},
        extra={"env_spec": spec.to_dict(), "wrist_K": env.camera(wrist).K.tolist(),
               "wrist_note": "the wrist camera moves with the gripper; its pose is not stored"},
    )


def collect_robosuite(task: str, episodes: int, out: str | os.PathLike, seed: int = 0, *, noise: float = 1.0,
                      overwrite: bool = False, fsync: bool = True, progress: bool = True,
                      env_kwargs: dict[str, Any] | None = None) -> dict[str, Any]:
    """Record ``episodes`` scripted-expert episodes of ``robosuite/TASK``; the same summary as
    :func:`collect_episodes`. robosuite runs where ``make_env`` puts it (in this process when it is
    importable, else in a ``.venv-robosuite`` child process); the episodes are written here."""
    from tqdm import tqdm

    from ..data.store import EpisodeWriter
    from .experts import make_expert
    from .tasks import make_env

    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    env = make_env(task, **dict(env_kwargs or {}))
    try:
        expert = make_expert(env, noise=noise)
    except BaseException:
        env.close()
        raise
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary: dict[str, Any] = {"task": task, "episodes": 0, "successes": 0, "failures": {}, "frames": 0,
                               "out": str(out), "paths": []}
    t0 = time.perf_counter()
    bar = tqdm(range(episodes), desc=f"collect {task}", unit="ep", disable=not progress)
    try:
        for i in bar:
            s = int(seed) + i
            path = out / f"episode_{i:06d}"
            obs = env.reset(seed=s)
            expert.reset(s)
            info: StepInfo = env.info
            with EpisodeWriter(path, robosuite_episode_meta(env, s, expert), flush_every=20, overwrite=overwrite,
                               fsync=fsync) as w:
                while not info.done:
                    action = expert.act(obs, info)
                    w.append({"rgb": obs.rgb, "depth": obs.depth, "wrist": obs.wrist, "state": obs.state,
                              "action": np.asarray(action, dtype=np.float32), "timestamp": np.float64(obs.timestamp)})
                    obs, info = env.step(action)
                w.close({**info.outcome(), "seed": s})
            _count(summary, info, path)
            bar.set_postfix(success=f"{summary['successes']}/{summary['episodes']}")
    finally:
        bar.close()
        env.close()
    return _finished(summary, t0)


def collect(task: str = "stack_extract", episodes: int = 10, out: str = "episodes", seed: int = 0,
            preset: str = "compact", split: str | None = None,
            depth: Annotated[str, tyro.conf.arg(aliases=("--depth-source",))] = "rendered", noise: float = 1.0,
            overwrite: bool = False, fsync: bool = True, progress: bool = True,
            render_samples: int | None = None) -> int:
    """Record scripted-expert demonstrations of a built-in task as native episodes.

    Prints one JSON line with the summary (episodes, successes, failure classes, frames, seconds).

    Args:
        task: built-in task (stack_extract, pick_place) or robosuite/TASK (Lift, Stack, PickPlaceCan:
            robosuite runs in a .venv-robosuite child process when it is not installed here).
        episodes: number of episodes; episode i uses seed SEED + i.
        out: output folder; episodes go to OUT/episode_XXXXXX.
        seed: seed of the first episode.
        preset: image resolution preset: compact (160x320) or paper (320x640).
        split: pick_place object positions: seen, between, beyond or heldout (default seen).
        depth: depth stored with each frame: rendered, sgbm, or onnx:PATH (a stereo network
            exported to ONNX; docs/interop.md).
        noise: scale of the expert's waypoint/action noise (0 = noiseless).
        overwrite: replace existing episode folders.
        fsync: fsync every flush (turn off only for scratch data).
        progress: show a progress bar.
        render_samples: robosuite tasks only: the renderer's multisample anti-aliasing, 0 (off, about 3x
            faster renders in software GL) to 16; default robosuite's own (4). Evaluate the policies
            trained on these episodes with the same value (``stereopatch eval --render-samples``).
    """
    if render_samples is not None and not task.startswith(ROBOSUITE):
        raise SystemExit(f"collect: --render-samples applies to robosuite tasks only, not {task!r}")
    summary = collect_episodes(task, episodes, out, seed, preset=preset, split=split, depth=depth, noise=noise,
                               overwrite=overwrite, fsync=fsync, progress=progress,
                               env_kwargs=None if render_samples is None else {"render_samples": render_samples})
    summary.pop("paths")
    print(json.dumps(summary))
    return 0


def _count(summary: dict[str, Any], info: Any, path: Path) -> None:
    """One recorded episode into a collection's summary: its outcome, frames, failure class, path."""
    summary["episodes"] += 1
    summary["successes"] += int(info.success)
    summary["frames"] += info.step
    if info.failure:
        summary["failures"][info.failure] = summary["failures"].get(info.failure, 0) + 1
    summary["paths"].append(str(path))


def _finished(summary: dict[str, Any], t0: float) -> dict[str, Any]:
    summary["success_rate"] = summary["successes"] / max(summary["episodes"], 1)
    summary["seconds"] = time.perf_counter() - t0
    return summary
