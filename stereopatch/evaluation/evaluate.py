"""Closed-loop evaluation campaigns in the built-in simulator (the paper's kind of tables).

A *controller* is anything with ``reset()`` and ``act(obs, info) -> action``: the policy executor
(chunk queue / temporal ensembling) or a scripted expert, run through the same loop. Episode i of
a campaign uses reset seed ``seed + i``; for ``pick_place`` even episodes use ``seen`` (anchor)
positions and odd ones ``heldout`` positions (of kind ``between`` or ``beyond``), reported
separately (``SCHEDULE``).

A campaign is a list of episode indices whose results are appended, one finished episode at a
time, to a results file (``eval_results``); the summary is computed from that file
(``eval_report``), so a crash or a kill loses no finished episode, ``resume`` continues a campaign
without redoing any, and a report can be redone from the file alone. Who runs the episodes is an
*executor* (``run(campaign, indices) -> iterator of EpisodeResult``): ``SerialExecutor`` in this
process, ``PoolExecutor`` in worker processes on this machine; another one (a cluster) plugs in
the same way.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Any, Callable, Iterator, Protocol, Sequence

import numpy as np
import tyro

from stereopatch import __version__
from stereopatch.evaluation.report import Z95, campaign_summary, cumulative_milestones, format_rate, markdown_table, report_title, summarize, wilson_interval
from stereopatch.evaluation.results import EpisodeResult, ResultsFileError, ResultsWriter, read_results, relative_path
from stereopatch.evaluation.controllers import Controller, make_controller  # noqa: F401  (the one protocol and factory)
from stereopatch.core.jsonsafe import dumps, jsonable

SCHEDULE = "episode i: reset seed seed+i; pick_place: even i seen, odd i heldout"


def run_episode(env, controller: Controller, seed: int, options: dict[str, Any] | None = None,
                writer=None, extras_fn: Callable[[], dict[str, Any]] | None = None,
                open_writer: Callable[[], Any] | None = None) -> EpisodeResult:
    """One closed-loop episode; ``writer`` (an EpisodeWriter) records every step if given.
    ``open_writer`` makes the writer after the reset, so that the cameras it stores are the
    episode's (before a first reset the simulator's camera poses are not computed yet)."""
    t0 = time.perf_counter()
    obs = env.reset(seed=seed, options=options or {})
    if open_writer is not None:
        writer = open_writer()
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
                        failure=info.failure, steps=int(info.step), split=task_state.get("split",
                                                                                         (options or {}).get("split")),
                        wall_s=time.perf_counter() - t0, extras=jsonable(task_state, what="task_state"),
                        kind=task_state.get("position_kind"))
    if writer is not None:
        writer.close({**info.outcome(), "seed": seed, "task_state": res.extras})
    return res


def episode_options(task: str, index: int) -> dict[str, Any]:
    """Reset options of campaign episode ``index``: pick_place alternates seen / heldout positions."""
    if task == "pick_place":
        return {"split": "seen" if index % 2 == 0 else "heldout"}
    return {}


# ----------------------------------------------------------------------------------------------
# controllers and campaigns


def policy_id(policy: str) -> str:
    """What identifies a policy across moves of its folder: ``expert``, or the sha256 of its
    ``config.json`` (which holds the weights' sha256) and ``stats.json``."""
    if policy == "expert":
        return "expert"
    from stereopatch.remote import is_remote, remote_policy_id

    if is_remote(policy):
        return remote_policy_id(policy)
    h = hashlib.sha256()
    for name in ("config.json", "stats.json"):
        f = Path(policy) / name
        if not f.is_file():
            raise FileNotFoundError(f"policy {policy}: no {name} (not a policy checkpoint directory)")
        h.update(name.encode() + b"\0" + hashlib.sha256(f.read_bytes()).digest())
    return "sha256:" + h.hexdigest()


def milestone_order(task: str) -> list[str]:
    """The task's milestones in order (the chain the cumulative counts follow)."""
    from stereopatch.envs.tasks import TASKS

    if task not in TASKS:
        raise KeyError(f"unknown task {task!r}; known tasks: {', '.join(sorted(TASKS))}")
    return list(getattr(TASKS[task], "milestone_names", ()))


@dataclass(frozen=True)
class Campaign:
    """What a campaign runs: ``episodes`` episodes of ``policy`` on ``task`` (episode i: reset seed
    ``seed + i``, options ``episode_options``), env built with ``env_kw``, each rollout recorded
    under ``record`` if given."""

    policy: str
    task: str
    episodes: int
    seed: int = 1000
    env_kw: dict[str, Any] = field(default_factory=dict)
    record: str | None = None
    device: str = "cpu"  # where the policy runs (not part of the identity: a resume may move it)
    n_action_steps: int | None = None  # reuse each chunk this many steps (queue); None: the policy's execution
    head_backend: str = "aten"  # Policy.set_linear_backend; recorded in the identity when not aten
    encoder_precision: str | None = None  # the ViT encoders' precision (controllers.set_vit_precision); None: float32

    def __post_init__(self) -> None:
        if self.episodes <= 0:
            raise ValueError(f"episodes must be positive, got {self.episodes}")

    def identity(self) -> dict[str, Any]:
        """The results file header's ``campaign``: what a resumed file must agree with."""
        from stereopatch.remote import is_remote

        pol = self.policy if self.policy == "expert" or is_remote(self.policy) else str(Path(self.policy).resolve())
        return {"policy": pol, "policy_id": policy_id(self.policy), "task": self.task, "seed": int(self.seed),
                "episodes": int(self.episodes), "env": jsonable(self.env_kw, what="env"), "schedule": SCHEDULE,
                "milestone_order": milestone_order(self.task), "record": self.record,
                **({"n_action_steps": int(self.n_action_steps)} if self.n_action_steps is not None else {}),
                **({"head_backend": self.head_backend} if self.head_backend != "aten" else {}),
                **({"encoder_precision": self.encoder_precision} if self.encoder_precision is not None else {})}


class EpisodeRunner:
    """One process's share of a campaign: an env and a controller, reused across its episodes."""

    def __init__(self, campaign: Campaign, overwrite_record: bool = False) -> None:
        from stereopatch.envs import make_env

        self.campaign, self.overwrite_record = campaign, overwrite_record
        self.env = make_env(campaign.task, **campaign.env_kw)
        try:
            self.ctrl = make_controller(campaign.policy, self.env, device=campaign.device,
                                        n_action_steps=campaign.n_action_steps, head_backend=campaign.head_backend,
                                        encoder_precision=campaign.encoder_precision)
        except BaseException:
            self.env.close()
            raise

    def run(self, i: int) -> EpisodeResult:
        """Campaign episode ``i`` (reset seed ``seed + i``), recorded under ``record`` if given."""
        c, env = self.campaign, self.env

        def open_writer():  # after the reset: the cameras are the episode's
            from stereopatch.data.store import EpisodeMeta, EpisodeWriter

            spec = env.spec
            cams = {}
            if hasattr(env, "camera"):  # the reference camera; the right one where there is a stereo pair
                cams["rgb"] = env.camera(spec.camera_names[0])
                if spec.stereo_baseline > 0:
                    cams["rgb_right"] = env.camera("right")
            meta = EpisodeMeta(fps=spec.control_hz, task=c.task, cameras=cams, action_names=list(spec.action_names),
                               state_names=list(spec.state_names))
            return EpisodeWriter(Path(c.record) / f"eval_{c.seed + i:06d}", meta, overwrite=self.overwrite_record)

        r = run_episode(env, self.ctrl, c.seed + i, episode_options(c.task, i),
                        open_writer=open_writer if c.record else None)
        r.index = i
        return r

    def close(self) -> None:
        self.env.close()


class Executor(Protocol):
    """Runs some episodes of a campaign; yields each result as soon as it is finished (any order)."""

    def run(self, campaign: Campaign, indices: Sequence[int], *, overwrite_record: bool = False
            ) -> Iterator[EpisodeResult]: ...


@contextlib.contextmanager
def _torch_threads(n: int) -> Iterator[None]:
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


class SerialExecutor:
    """Every episode in this process, in index order, with one torch thread (as every worker of
    ``PoolExecutor`` has: results do not depend on the executor). ``runner_cls`` builds the
    per-process runner (default :class:`EpisodeRunner`; a closed-loop probe passes its own)."""

    def __init__(self, runner_cls: Callable[..., Any] | None = None) -> None:
        self.runner_cls = runner_cls or EpisodeRunner

    def run(self, campaign: Campaign, indices: Sequence[int], *, overwrite_record: bool = False
            ) -> Iterator[EpisodeResult]:
        if not indices:
            return
        with _torch_threads(1):
            runner = self.runner_cls(campaign, overwrite_record)
            try:
                for i in indices:
                    yield runner.run(i)
            finally:
                runner.close()


_POOL: dict[str, Any] = {}  # per worker process: the campaign and its EpisodeRunner


def _pool_init(campaign: Campaign, overwrite_record: bool, runner_cls: Any = None) -> None:
    import threading

    import torch

    torch.set_num_threads(1)
    _POOL.update(campaign=campaign, overwrite=overwrite_record, runner=None, runner_cls=runner_cls or EpisodeRunner)
    parent = os.getppid()

    def orphan_watch() -> None:  # a killed campaign (SIGKILL) must not leave its workers behind
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=orphan_watch, name="orphan-watch", daemon=True).start()


def _pool_run(i: int) -> dict[str, Any]:
    if _POOL["runner"] is None:  # built in the first task, so that its errors reach the caller
        _POOL["runner"] = _POOL["runner_cls"](_POOL["campaign"], _POOL["overwrite"])
    return asdict(_POOL["runner"].run(i))


class PoolExecutor:
    """Episodes in ``workers`` spawned processes on this machine (each builds its env and controller
    once, one torch thread each); results arrive as they finish. ``runner_cls``: as
    :class:`SerialExecutor`'s (a module-level class: the workers import it)."""

    def __init__(self, workers: int, runner_cls: Callable[..., Any] | None = None) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers = int(workers)
        self.runner_cls = runner_cls or EpisodeRunner

    def run(self, campaign: Campaign, indices: Sequence[int], *, overwrite_record: bool = False
            ) -> Iterator[EpisodeResult]:
        if not indices:
            return
        import multiprocessing as mp

        n = min(self.workers, len(indices))
        with mp.get_context("spawn").Pool(n, initializer=_pool_init,
                                          initargs=(campaign, overwrite_record, self.runner_cls)) as pool:
            for d in pool.imap_unordered(_pool_run, list(indices)):
                yield EpisodeResult(**d)


def default_results_path(campaign: Campaign, json_out: str | None = None, markdown: str | None = None) -> Path:
    """Beside the requested output (``out.json`` -> ``out.results.jsonl``; else beside the markdown),
    else ``eval_<policy>_<task>_seed<S>_n<N>.results.jsonl`` in the current directory."""
    for out in (json_out, markdown):
        if out:
            return Path(out).with_suffix(".results.jsonl")
    name = "expert" if campaign.policy == "expert" else Path(campaign.policy).resolve().name
    return Path(f"eval_{name}_{campaign.task}_seed{campaign.seed}_n{campaign.episodes}.results.jsonl")


def run_campaign(campaign: Campaign, results: str | os.PathLike, *, executor: Executor | None = None,
                 resume: bool = False, progress: bool = True, fsync: bool = True) -> dict[str, Any]:
    """Run the episodes of ``campaign`` the results file does not have yet, appending each one as it
    finishes; returns the summary computed from the file (``eval_report.campaign_summary``) plus
    this run's ``wall_s``, ``episodes_run``, ``episodes_resumed`` and ``episodes_per_min``."""
    import torch
    from tqdm import tqdm

    executor = executor or SerialExecutor()
    t0 = time.perf_counter()
    # what results are bit-identical under (docs/evaluation.md, "Reproducibility"): the kernel set
    # of the process that opened the file (workers on this machine share it)
    info = {"stereopatch": __version__, "torch": torch.__version__,
            "cpu_capability": torch.backends.cpu.get_cpu_capability()}
    with ResultsWriter(results, campaign.identity(), resume=resume, fsync=fsync, info=info) as writer:
        done = len(writer.done)
        todo = [i for i in range(campaign.episodes) if i not in writer.done]
        wins = sum(r.success for r in writer.done.values())
        name = "expert" if campaign.policy == "expert" else Path(campaign.policy).name
        with tqdm(total=campaign.episodes, initial=done, desc=f"eval {name} on {campaign.task}", unit="ep",
                  disable=not progress) as bar:
            if done:
                bar.set_postfix(success=f"{wins}/{done}", resumed=done)
            with contextlib.closing(executor.run(campaign, todo, overwrite_record=resume)) as it:
                for r in it:
                    r.finished = time.time()
                    writer.append(r)
                    wins += bool(r.success)
                    bar.update(1)
                    bar.set_postfix(success=f"{wins}/{len(writer.done)}")
    wall = time.perf_counter() - t0
    summary = campaign_summary(read_results(results))
    summary.update({"wall_s": wall, "episodes_run": len(todo), "episodes_resumed": done,
                    "episodes_per_min": len(todo) / max(wall, 1e-9) * 60.0})
    return summary


def evaluate(policy: str, task: str, episodes: int, seed: int = 1000, workers: int = 1, record: str | None = None,
             progress: bool = True, env_kw: dict[str, Any] | None = None, *, results: str | os.PathLike | None = None,
             resume: bool = False, executor: Executor | None = None, fsync: bool = True,
             n_action_steps: int | None = None, head_backend: str = "aten",
             encoder_precision: str | None = None) -> dict[str, Any]:
    """Run a campaign; returns the summary dict (per-episode results under ``results``).

    ``results``: the results file (JSON lines) the episodes are appended to; ``resume`` continues
    the campaign it holds. Without ``results`` a temporary file is used and removed afterwards.
    ``executor`` replaces the default (``SerialExecutor`` for one worker, else ``PoolExecutor``).
    ``n_action_steps``: reuse each chunk for that many steps (``controllers.reuse_mode``);
    ``head_backend``: ``Policy.set_linear_backend`` of the loaded policy (``controllers.open_with_backend``);
    ``encoder_precision``: its ViT encoders' precision (``controllers.set_vit_precision``; None: as loaded)."""
    campaign = Campaign(policy, task, int(episodes), int(seed), dict(env_kw or {}), record,
                        n_action_steps=n_action_steps, head_backend=head_backend, encoder_precision=encoder_precision)
    if executor is None:
        executor = SerialExecutor() if int(workers) <= 1 else PoolExecutor(int(workers))
    if results is not None:
        return run_campaign(campaign, results, executor=executor, resume=resume, progress=progress, fsync=fsync)
    with tempfile.TemporaryDirectory(prefix="stereopatch-eval-") as tmp:
        summary = run_campaign(campaign, Path(tmp) / "results.jsonl", executor=executor, progress=progress,
                               fsync=False)
    summary["results_file"] = None
    return summary


# ----------------------------------------------------------------------------------------------
# command line


def _write_atomic(path: str | os.PathLike, text: str) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def summary_for_file(summary: dict[str, Any], file: str | os.PathLike) -> dict[str, Any]:
    """The summary as ``file`` stores it: ``policy`` and ``results_file`` relative to ``file`` (a
    reader resolves them against it: ``eval_results.resolve_path``)."""
    out = dict(summary)
    pol = out.get("policy")
    if isinstance(pol, str) and pol and pol != "expert" and not pol.startswith(("ws://", "wss://")):
        out["policy"] = relative_path(pol, file)
    if out.get("results_file"):
        out["results_file"] = relative_path(out["results_file"], file)
    return out


def write_report(summary: dict[str, Any], json_out: str | None = None, markdown: str | None = None) -> str:
    """Write the summary JSON (paths relative to it) and/or the markdown table; returns the table."""
    table = markdown_table(summary, title=report_title(summary))
    if json_out:
        _write_atomic(json_out, dumps(summary_for_file(summary, json_out), what="summary", indent=2))
    if markdown:
        _write_atomic(markdown, table + "\n")
    return table


def _reuse_refused(policy: str, n_action_steps: int | None) -> str | None:
    """Why ``--n-action-steps`` does not fit ``policy`` (its chunk length read from the checkpoint's
    config, or asked of a policy server), or None."""
    from stereopatch.evaluation.controllers import ExecutionError, reuse_mode

    if n_action_steps is None:
        return None
    if policy == "expert":
        return "--n-action-steps is for a policy: the scripted expert predicts no chunks"
    try:
        reuse_mode(None, n_action_steps)
        from stereopatch.remote import describe, is_remote

        if is_remote(policy):
            chunk = int(describe(policy)["chunk"])
        else:
            from stereopatch.checkpoint.store import read_meta

            chunk = int(read_meta(policy)[2].chunk)
        reuse_mode(None, n_action_steps, chunk)
    except ExecutionError as e:
        return str(e)
    return None


def _backend_refused(policy: str, head_backend: str) -> str | None:
    """Why ``--head-backend`` does not fit ``policy`` (its head kind read from the checkpoint's config),
    or None; ``Policy.set_linear_backend`` refuses the same when the policy loads."""
    from stereopatch.core.linear import LINEAR_BACKENDS

    if head_backend not in LINEAR_BACKENDS:
        return f"--head-backend must be {' or '.join(LINEAR_BACKENDS)} (got {head_backend!r})"
    if head_backend == "aten":
        return None
    from stereopatch.remote import is_remote

    if policy == "expert":
        return "--head-backend is for a policy: the scripted expert runs no network"
    if is_remote(policy):
        return f"--head-backend {head_backend} is for a policy checkpoint: a policy server ({policy}) runs its own backend"
    from stereopatch.checkpoint.store import read_meta
    from stereopatch.model.policy import head_backend_refusal

    why = head_backend_refusal(read_meta(policy)[2].head, head_backend)
    return f"--head-backend {head_backend}: {why}" if why else None


def _precision_refused(policy: str, precision: str | None) -> str | None:
    """Why ``--encoder-precision`` does not fit ``policy`` (its encoder kinds read from the checkpoint's
    config), or None; ``controllers.set_vit_precision`` refuses the same when the policy loads."""
    from stereopatch.evaluation.controllers import encoder_precision_refusal

    if precision is None:
        return None
    why = encoder_precision_refusal(precision)
    if why:
        return why
    from stereopatch.remote import is_remote

    if policy == "expert":
        return "--encoder-precision is for a policy: the scripted expert runs no encoder"
    if is_remote(policy):
        return f"--encoder-precision {precision} is for a policy checkpoint: a policy server ({policy}) runs its own encoders"
    from stereopatch.checkpoint.store import read_meta

    per = read_meta(policy)[2].perception
    return encoder_precision_refusal(precision, [c.kind for c in (per.rgb, per.depth) if c is not None])


def eval_cli(policy: str | None = None, task: str = "stack_extract", episodes: int = 50, seed: int = 1000,
             workers: int = 1, json_out: Annotated[str | None, tyro.conf.arg(name="json")] = None,
             markdown: str | None = None, record: str | None = None, results: str | None = None,
             resume: bool = False, report_only: str | None = None, ray_address: str | None = None,
             device: str = "auto", n_action_steps: int | None = None, head_backend: str = "aten",
             encoder_precision: str | None = None, render_samples: int | None = None, quiet: bool = False) -> int:
    """Closed-loop evaluation of a policy (or ``expert``) in the built-in simulator.

    Episode i uses reset seed SEED + i; on pick_place even episodes are at seen (anchor) positions
    and odd ones at heldout positions (kinds between / beyond), reported separately. Every finished
    episode is appended at once to a results file (JSON lines, fsynced) and the summary is computed
    from that file: a killed campaign loses no finished episode and continues with --resume, and
    --report-only FILE redoes the report from the file. An existing results file is never
    overwritten: without --resume it is refused. Milestones are cumulative: an episode counts for a
    milestone only if it also reached every earlier one in the task's order.

    Args:
        policy: a policy checkpoint directory, ``ws://HOST:PORT`` (a policy server; docs/policies.md), or ``expert`` for the task's scripted expert.
        task: built-in task (stack_extract, pick_place) or robosuite/TASK (Lift, Stack, PickPlaceCan; robosuite runs in a .venv-robosuite child process: docs/simulator.md).
        episodes: number of rollouts.
        seed: first reset seed (pick seeds the policy was not trained on).
        workers: worker processes on this machine.
        json_out: write the summary (with per-episode results) to this JSON file.
        markdown: write the paper-style table to this markdown file.
        record: record every rollout as a native episode under this folder.
        results: results file (JSON lines); default beside --json (X.json -> X.results.jsonl), else beside --markdown, else in the current folder.
        resume: continue the campaign in the results file, running only the episodes it lacks (same policy, task, seed, episodes required).
        report_only: only write the report (--json, --markdown, printed table) from this results file (or an older summary JSON); runs nothing.
        ray_address: run the episodes as tasks on this Ray cluster (HOST:PORT; ``local`` starts one on 127.0.0.1) instead of --workers processes; results are the same.
        device: where the policy runs: auto, cpu, cuda, cuda:N or mps (auto: the first GPU when torch sees one; each worker loads its own copy there).
        n_action_steps: reuse each predicted chunk: infer once, execute its first N actions, then infer again (1..the policy's chunk length; queue execution, no temporal ensembling). Default: the policy's own execution (ACT with temporal ensembling infers every step). Recorded in the results file and the summary (``n_action_steps``); a resume must give the same N.
        head_backend: aten (the default) or onednn: the policy's fusion and ACT head linear layers on oneDNN kernels at inference (float32 on the CPU, equal to aten within 1e-5; docs/policy.md); refused for the expert, a policy server and a Diffusion Policy head. Recorded in the results file when not aten (a resume must agree).
        encoder_precision: the frozen ViT encoders' precision: float32, bfloat16, float16, int8, ort-float32, ort-int8, ort-int8-all, ort-int8-lean or ov-int8 (docs/fidelity.md, "Encoder precision options", for each one's measured bound). Default: none given, the checkpoint's own (float32 on the CPU). Set on every evaluated policy (each worker's too) on its ViT encoders only: compact stand-ins keep float32, and a policy without a ViT encoder, the expert and a policy server are refused. Recorded in the results file and the summary when given (a resume must agree).
        render_samples: robosuite tasks only: the renderer's multisample anti-aliasing, 0 (off) to 16; default robosuite's own (4). Give the value the policy's demonstrations were recorded with (``stereopatch collect --render-samples``, a study's ``[env]``). Part of the campaign's identity (a resume must agree).
        quiet: no progress bar.
    """
    try:
        if report_only:
            summary = campaign_summary(read_results(report_only))
        else:
            from stereopatch.core.device import resolve_device

            dev = str(resolve_device(device))  # an unavailable device is refused before anything runs
            if policy is None:
                raise SystemExit("eval: --policy is required (a checkpoint directory or 'expert'), "
                                 "unless --report-only FILE is given")
            from stereopatch.remote import is_remote

            if policy != "expert" and not is_remote(policy) and not os.path.isdir(policy):
                raise SystemExit(f"eval: policy {policy!r} is neither 'expert', a checkpoint directory nor ws://HOST:PORT")
            if episodes <= 0:
                raise SystemExit(f"eval: --episodes must be positive, got {episodes}")
            refused = (_reuse_refused(policy, n_action_steps) or _backend_refused(policy, head_backend)
                       or _precision_refused(policy, encoder_precision))
            if refused:
                print(f"eval: {refused}", file=sys.stderr)
                return 2
            if render_samples is not None and not task.startswith("robosuite/"):
                print(f"eval: --render-samples applies to robosuite tasks only, not {task!r}", file=sys.stderr)
                return 2
            env_kw = {} if render_samples is None else {"render_samples": render_samples}
            campaign = Campaign(policy, task, episodes, seed, env_kw, record, device=dev, n_action_steps=n_action_steps,
                                head_backend=head_backend, encoder_precision=encoder_precision)
            path = Path(results) if results else default_results_path(campaign, json_out, markdown)
            if not quiet:
                print(f"eval: results file {path}", file=sys.stderr)
            if ray_address:
                from stereopatch.evaluation.on_ray import ray_executor

                with ray_executor(ray_address, EpisodeRunner) as ex:
                    summary = run_campaign(campaign, path, resume=resume, progress=not quiet, executor=ex)
            else:
                summary = run_campaign(campaign, path, resume=resume, progress=not quiet,
                                       executor=SerialExecutor() if workers <= 1 else PoolExecutor(workers))
    except ResultsFileError as e:
        raise SystemExit(f"eval: {e}") from None
    table = write_report(summary, json_out, markdown)
    print(table)
    if not summary["complete"]:
        miss = summary["missing"]
        print(f"eval: incomplete campaign: {len(miss)} episode(s) missing (indices {miss[:10]}"
              f"{' ...' if len(miss) > 10 else ''}); continue it with --resume", file=sys.stderr)
    return 0
