"""Closed-loop evaluation campaigns in the built-in simulator (the paper's kind of tables).

A *controller* is anything with ``reset()`` and ``act(obs, info) -> action``: the policy executor
(chunk queue / temporal ensembling) or a scripted expert, run through the same loop. Episode i of
a campaign uses reset seed ``seed + i``; for ``pick_place`` the campaign alternates seen (anchor) and
held-out positions and reports them separately. Reported: successes k/N with a 95% Wilson interval,
cumulative milestones over a common denominator (every episode), failure classes.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Any, Callable, Protocol

import numpy as np
import tyro

Z95 = 1.959963984540054


class Controller(Protocol):
    def reset(self, seed: int | None = None) -> None: ...

    def act(self, obs, info) -> np.ndarray: ...


@dataclass
class EpisodeResult:
    index: int
    seed: int
    success: bool
    milestones: dict[str, bool]
    failure: str | None
    steps: int
    split: str | None = None
    wall_s: float = 0.0
    extras: dict[str, Any] = field(default_factory=dict)


def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k/n (95% by default); (0, 1) for n = 0."""
    if n <= 0:
        return 0.0, 1.0
    if not 0 <= k <= n:
        raise ValueError(f"wilson_interval: need 0 <= k <= n, got k={k}, n={n}")
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def format_rate(k: int, n: int) -> str:
    """The paper's style: ``66/80 (82.5%)``."""
    return f"{k}/{n} ({100.0 * k / n:.1f}%)" if n else f"{k}/{n} (-)"


def summarize(results: list[EpisodeResult], milestone_order: list[str] | None = None) -> dict[str, Any]:
    """Aggregate episode results: successes with Wilson interval, cumulative milestones, failures."""
    n = len(results)
    k = sum(r.success for r in results)
    names = list(milestone_order or [])
    for r in results:
        for m in r.milestones:
            if m not in names:
                names.append(m)
    lo, hi = wilson_interval(k, n)
    failures: dict[str, int] = {}
    for r in results:
        if not r.success:
            cls = r.failure or "timeout"
            failures[cls] = failures.get(cls, 0) + 1
    out = {
        "episodes": n,
        "successes": k,
        "success_rate": k / n if n else 0.0,
        "success_ci95": [lo, hi],
        "success_str": format_rate(k, n),
        "milestones": {m: sum(bool(r.milestones.get(m)) for r in results) for m in names},
        "milestones_str": {m: format_rate(sum(bool(r.milestones.get(m)) for r in results), n) for m in names},
        "failures": failures,
        "mean_steps": float(np.mean([r.steps for r in results])) if n else 0.0,
    }
    splits = sorted({r.split for r in results if r.split})
    if splits:
        out["splits"] = {s: summarize([r for r in results if r.split == s], names) for s in splits}
    return out


def markdown_table(summary: dict[str, Any], title: str = "") -> str:
    """A paper-style table: one row per split (or one row), success, milestones, failures."""
    names = list(summary["milestones"])
    head = ["split", "success", "95% CI"] + names + ["failures"]
    rows = []
    parts = [("all", summary)] + list(summary.get("splits", {}).items())
    for name, s in parts:
        lo, hi = s["success_ci95"]
        fails = ", ".join(f"{k} {v}" for k, v in sorted(s["failures"].items())) or "-"
        rows.append([name, s["success_str"], f"[{100 * lo:.1f}, {100 * hi:.1f}]%"]
                    + [s["milestones_str"].get(m, "-") for m in names] + [fails])
    lines = ([f"**{title}**", ""] if title else []) + ["| " + " | ".join(head) + " |",
                                                        "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def run_episode(env, controller: Controller, seed: int, options: dict[str, Any] | None = None,
                writer=None, extras_fn: Callable[[], dict[str, Any]] | None = None) -> EpisodeResult:
    """One closed-loop episode; ``writer`` (an EpisodeWriter) records every step if given."""
    t0 = time.perf_counter()
    obs = env.reset(seed=seed, options=options or {})
    controller.reset(seed)  # seeded per episode: expert noise and DP sampling are reproducible
    info = None
    while True:
        action = np.asarray(controller.act(obs, info), dtype=np.float32)
        if writer is not None:
            writer.append({"rgb": obs.rgb, "depth": obs.depth, "wrist": obs.wrist, "state": obs.state,
                           "action": action, "timestamp": np.float64(obs.timestamp),
                           **({"rgb_right": obs.rgb_right} if obs.rgb_right is not None else {})})
        obs, info = env.step(action)
        if info.done:
            break
    task_state = env.task_state() if hasattr(env, "task_state") else {}
    res = EpisodeResult(index=-1, seed=seed, success=bool(info.success), milestones=dict(info.milestones),
                        failure=info.failure, steps=int(info.step), split=(options or {}).get("split"),
                        wall_s=time.perf_counter() - t0, extras=_jsonable(task_state))
    if writer is not None:
        writer.close({**info.outcome(), "seed": seed, "task_state": res.extras})
    return res


def _jsonable(d: dict[str, Any]) -> dict[str, Any]:
    return json.loads(json.dumps(d, default=lambda x: x.tolist() if hasattr(x, "tolist") else str(x)))


def episode_options(task: str, index: int) -> dict[str, Any]:
    """Reset options of campaign episode ``index``: pick_place alternates seen / held-out positions."""
    if task == "pick_place":
        return {"split": "seen" if index % 2 == 0 else "held_out"}
    return {}


# ----------------------------------------------------------------------------------------------
# controllers and campaigns


def make_controller(policy_spec: str, env):
    """``expert`` (the task's scripted expert, through the same loop) or a policy checkpoint dir."""
    if policy_spec == "expert":
        from .envs.experts import make_expert

        expert = make_expert(env)

        class _Expert:
            def reset(self, seed: int | None = None) -> None:
                expert.reset(seed)

            def act(self, obs, info):
                return expert.act(obs, info)

        return _Expert()
    from .checkpoint import load_policy
    from .executor import ChunkExecutor

    executor = ChunkExecutor(load_policy(policy_spec), seed=0)

    class _Policy:
        def reset(self, seed: int | None = None) -> None:
            executor.seed = seed if seed is not None else executor.seed
            executor.reset()

        def act(self, obs, info):
            return executor.step(obs)

    return _Policy()


def _worker(args: tuple) -> list[dict[str, Any]]:
    policy_spec, task, indices, seed, record, env_kw = args
    import torch

    torch.set_num_threads(1)
    from .envs import make_env

    env = make_env(task, **env_kw)
    try:
        ctrl = make_controller(policy_spec, env)
        out = []
        for i in indices:
            out.append(asdict(_one(env, ctrl, task, i, seed, record)))
        return out
    finally:
        env.close()


def _one(env, ctrl, task: str, i: int, seed: int, record: str | None) -> EpisodeResult:
    """Campaign episode ``i`` (reset seed ``seed + i``), recorded under ``record`` if given."""
    writer = None
    if record:
        from .data.store import EpisodeMeta, EpisodeWriter

        spec = env.spec
        cams = {"rgb": env.camera("left"), "rgb_right": env.camera("right")} if hasattr(env, "camera") else {}
        meta = EpisodeMeta(fps=spec.control_hz, task=task, cameras=cams, action_names=list(spec.action_names),
                           state_names=list(spec.state_names))
        writer = EpisodeWriter(Path(record) / f"eval_{seed + i:06d}", meta)
    r = run_episode(env, ctrl, seed + i, episode_options(task, i), writer=writer)
    r.index = i
    return r


def evaluate(policy: str, task: str, episodes: int, seed: int = 1000, workers: int = 1, record: str | None = None,
             progress: bool = True, env_kw: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run a campaign; returns the summary dict (with per-episode results under ``results``)."""
    from tqdm import tqdm

    if episodes <= 0:
        raise ValueError(f"episodes must be positive, got {episodes}")
    env_kw = dict(env_kw or {})
    t0 = time.perf_counter()
    workers = max(1, min(int(workers), episodes))
    results: list[EpisodeResult] = []
    bar = tqdm(total=episodes, desc=f"eval {Path(policy).name if policy != 'expert' else 'expert'} on {task}",
               disable=not progress, unit="ep")
    if workers == 1:
        from .envs import make_env

        env = make_env(task, **env_kw)
        try:
            ctrl = make_controller(policy, env)
            for i in range(episodes):
                results.append(_one(env, ctrl, task, i, seed, record))
                bar.update(1)
                bar.set_postfix(success=f"{sum(r.success for r in results)}/{len(results)}")
        finally:
            env.close()
    else:
        import multiprocessing as mp

        chunks = [list(range(w, episodes, workers)) for w in range(workers)]
        # one episode per task so the progress bar moves; each worker process keeps its env per call
        jobs = [(policy, task, [i], seed, record, env_kw) for c in chunks for i in c]
        with mp.get_context("spawn").Pool(workers) as pool:
            for out in pool.imap_unordered(_worker, jobs):
                results.extend(EpisodeResult(**r) for r in out)
                bar.update(len(out))
    bar.close()
    results.sort(key=lambda r: r.index)
    order = ["reach", "grasp", "lift", "place"]
    summary = summarize(results, [m for m in order if any(m in r.milestones for r in results)])
    summary.update({"policy": policy, "task": task, "seed": seed, "wall_s": time.perf_counter() - t0,
                    "episodes_per_min": episodes / max(1e-9, time.perf_counter() - t0) * 60.0,
                    "results": [asdict(r) for r in results]})
    return summary


def eval_cli(policy: str, task: str = "stack_extract", episodes: int = 50, seed: int = 1000, workers: int = 1,
             json_out: Annotated[str | None, tyro.conf.arg(name="json")] = None, markdown: str | None = None, record: str | None = None,
             quiet: bool = False) -> int:
    """Closed-loop evaluation of a policy (or ``expert``) in the built-in simulator.

    Args:
        policy: a policy checkpoint directory, or ``expert`` for the task's scripted expert.
        task: built-in task (stack_extract, pick_place).
        episodes: number of rollouts; episode i uses reset seed ``seed + i``.
        seed: first reset seed (pick seeds the policy was not trained on).
        workers: worker processes on this machine.
        json_out: write the summary (with per-episode results) to this JSON file.
        markdown: write the paper-style table to this markdown file.
        record: record every rollout as a native episode under this folder.
        quiet: no progress bar.
    """
    if policy != "expert" and not os.path.isdir(policy):
        raise SystemExit(f"eval: policy {policy!r} is neither 'expert' nor a checkpoint directory")
    summary = evaluate(policy, task, episodes, seed, workers, record, progress=not quiet)
    table = markdown_table(summary, title=f"{Path(policy).name} on {task} (seeds {seed}..{seed + episodes - 1})")
    if json_out:
        Path(json_out).parent.mkdir(parents=True, exist_ok=True)
        Path(json_out).write_text(json.dumps(summary, indent=2))
    if markdown:
        Path(markdown).write_text(table + "\n")
    print(table)
    return 0
