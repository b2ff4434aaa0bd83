"""The study runner: cells as Ray tasks, state on disk, bounded retries, progress bars.

The driver (this process) owns the study folder's bookkeeping (``study.json``, each cell's
``state.json``); the stages themselves (``cells.py``) run as Ray tasks and write only their own
outputs. A stage that raises (or whose worker dies) is resubmitted up to ``retries`` more times;
then its cell is reported ``failed`` with the error, the traceback and the path of its log, and
the other cells go on.

Resources per stage (from the spec's ``[resources]``): collection and training ask for
``collect_cpus`` / ``train_cpus``; training also asks for one GPU when ``train_gpus = "auto"`` and
the cluster has GPUs (and then trains on ``cuda`` where ``stereopatch train`` takes ``--device``);
an evaluation task only orchestrates (no CPU of its own) and fans its episodes out as tasks of
``eval_cpus`` each.
"""

from __future__ import annotations

import os
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from . import cells as C
from .spec import Study
from .states import CellState, transition

STAGES = ("collect", "train", "eval")


class StudyStateError(RuntimeError):
    """The output folder cannot hold this run (another study is there, or --resume is missing)."""


# ----------------------------------------------------------------------------------------------
# tasks (defined lazily: importing this module does not import Ray)

_REMOTE: dict[str, Any] = {}


def _remote_fns():
    if _REMOTE:
        return _REMOTE
    import ray

    @ray.remote(num_cpus=0)
    class Board:
        """Progress of running stages, reported by the tasks, read by the driver."""

        def __init__(self) -> None:
            self.state: dict[str, tuple[str, int, int, float]] = {}

        def update(self, key: str, stage: str, done: int, total: int) -> None:
            self.state[key] = (stage, int(done), int(total), time.time())

        def snapshot(self) -> dict[str, tuple[str, int, int, float]]:
            return dict(self.state)

    def reporter(board, key: str):
        def progress(stage: str, done: int, total: int) -> None:
            board.update.remote(key, stage, done, total)
        return progress

    def timed(fn):
        def wrapper(*a, **kw):
            t0 = time.perf_counter()
            fn(*a, **kw)
            return {"busy_s": time.perf_counter() - t0}  # what the stage itself took, in its task
        wrapper.__name__ = fn.__name__
        return wrapper

    def run_collect(cell, root, board):
        board.update.remote("data:" + cell["data_key"], "collect", 0, max(1, cell["coverage"]["demos"]))
        return C.collect_stage(cell, root, reporter(board, "data:" + cell["data_key"]))

    def run_train(cell, root, board, gpu):
        import torch

        board.update.remote(cell["key"], "train", 0, int(cell["train"].get("steps", 0)))
        threads = max(1, int(cell["resources"]["train_cpus"]))
        torch.set_num_threads(threads)
        return C.train_stage(cell, root, reporter(board, cell["key"]), device="cuda" if gpu else None,
                             threads=threads)

    def run_eval(cell, root, board):
        from stereopatch.evaluation.on_ray import RayExecutor
        from stereopatch.evaluation.evaluate import EpisodeRunner

        board.update.remote(cell["key"], "eval", 0, C.eval_episodes(cell))
        return C.eval_stage(cell, root, reporter(board, cell["key"]),
                            executor=RayExecutor(EpisodeRunner, num_cpus=float(cell["resources"]["eval_cpus"])))

    _REMOTE.update(Board=Board, collect=ray.remote(max_retries=0)(timed(run_collect)),
                   train=ray.remote(max_retries=0)(timed(run_train)),
                   eval=ray.remote(max_retries=0, num_cpus=0)(timed(run_eval)))
    return _REMOTE


# ----------------------------------------------------------------------------------------------
# bookkeeping


def cell_state(root: Path, cell: dict[str, Any]) -> dict[str, Any]:
    from stereopatch.evaluation.results import resolve_path

    path = C.cell_dir(root, cell) / "state.json"
    st = C.read_json(path, None) or {"status": CellState.PENDING.value, "attempts": {}, "errors": []}
    for err in st.get("errors") or []:  # the log each error names is relative to state.json
        if isinstance(err, dict) and isinstance(err.get("log"), str) and err["log"]:
            err["log"] = resolve_path(err["log"], path)
    if C.stage_done(root, cell, "eval"):
        st["status"] = CellState.DONE.value
    return st


def prepare(study: Study, out: str | Path, resume: bool) -> list[dict[str, Any]]:
    """Check the output folder, write ``study.json`` and each cell's ``cell.json``; a resume keeps
    what ``study.json`` holds beyond the spec (:func:`merged_manifest`)."""
    root = Path(out)
    manifest = root / "study.json"
    old: Any = {}
    if manifest.is_file():
        old = C.read_json(manifest, {})
        old = old if isinstance(old, dict) else {}
        if not resume:
            raise StudyStateError(f"{root} already holds study {old.get('name')!r}; "
                                  "pass --resume to continue it (finished cells are kept) or pick another --out")
    elif root.exists() and any(not p.name.startswith(".") for p in root.iterdir()) and not resume:
        raise StudyStateError(f"{root} is not empty and holds no study; pick another --out")
    cells = [c.to_dict() for c in study.cells]
    C.write_json(manifest, merged_manifest(old, {"name": study.name, "retries": study.retries, "spec": study.raw,
                                                 "cells": [c["key"] for c in cells]}))
    for c in cells:
        C.write_json(C.cell_dir(root, c) / "cell.json", c)
    return cells


def merged_manifest(old: dict[str, Any], ours: dict[str, Any]) -> dict[str, Any]:
    """``study.json`` as a resumed run writes it: the spec's own keys (``ours``) replace theirs, every
    other key of the file stays, and so does every cell it lists that the spec has not (a cell
    evaluated elsewhere and copied in, such as a served policy's), after the spec's cells."""
    cells = list(ours["cells"])
    kept = old.get("cells") if isinstance(old.get("cells"), list) else []
    for k in kept:
        if k not in cells:
            cells.append(k)
    return {**old, **ours, "cells": cells}


def state_for_file(st: dict[str, Any], path: Path, root: Path) -> dict[str, Any]:
    """A cell's state as ``state.json`` stores it: each error's log relative to the file, its message
    and traceback without this machine's folders (the study folder relative to the file)."""
    from stereopatch.evaluation.results import relative_path, scrub_paths

    bases = {str(root): relative_path(root, path)}
    errors = []
    for err in st.get("errors") or []:
        if isinstance(err, dict):
            err = dict(err)
            if isinstance(err.get("log"), str) and err["log"]:
                err["log"] = relative_path(err["log"], path)
            for k in ("error", "traceback"):
                if isinstance(err.get(k), str):
                    err[k] = scrub_paths(err[k], bases)
        errors.append(err)
    return {**st, "errors": errors}


def _save_state(root: Path, cell: dict[str, Any], st: dict[str, Any]) -> None:
    path = C.cell_dir(root, cell) / "state.json"
    C.write_json(path, state_for_file(st, path, Path(root)))


# ----------------------------------------------------------------------------------------------
# the run


def run_study(study: Study, out: str | Path, *, ray_address: str | None = None, resume: bool = False,
              stop_after: str = "eval", num_cpus: int | None = None, dashboard: bool = False,
              progress: bool = True, poll_s: float = 0.5) -> dict[str, Any]:
    """Run every unfinished cell; returns ``{"cells", "done", "failed", "skipped", "stopped", ...}``.

    ``stop_after`` (collect | train | eval) ends each cell after that stage."""
    if stop_after not in STAGES:
        raise ValueError(f"stop_after must be one of {STAGES}, got {stop_after!r}")
    t_start = time.perf_counter()
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    lock = _lock(root)
    try:
        return _run(study, root, ray_address=ray_address, resume=resume, stop_after=stop_after, num_cpus=num_cpus,
                    dashboard=dashboard, progress=progress, poll_s=poll_s, t_start=t_start)
    finally:
        lock.close()


def _lock(root: Path):
    """An exclusive lock on the study folder: two drivers never run the same study at once."""
    import fcntl

    f = open(root / ".lock", "a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.seek(0)
        who = f.read().strip()
        f.close()
        raise StudyStateError(f"{root} is in use by another 'study run' ({who or 'unknown process'})") from None
    f.seek(0)
    f.truncate()
    f.write(f"pid {os.getpid()}")
    f.flush()
    return f


def _run(study: Study, root: Path, *, ray_address: str | None, resume: bool, stop_after: str, num_cpus: int | None,
         dashboard: bool, progress: bool, poll_s: float, t_start: float) -> dict[str, Any]:
    from stereopatch.core.raynet import init_ray, shutdown_ray
    from .spec import check_resources

    if ray_address is None:  # the embedded instance has what this machine (or --num-cpus) gives it
        check_resources(study, num_cpus or os.cpu_count(), None, "this machine" if not num_cpus else "--num-cpus")
    cells = prepare(study, root, resume)
    last = STAGES.index(stop_after)
    states = {c["key"]: cell_state(root, c) for c in cells}
    # a stage's result stands on its own: a finished evaluation needs neither its demonstrations nor
    # its trained policy again (neither is shipped with a study's results), so a cell is finished
    # when its last requested stage is
    todo = [c for c in cells if not C.stage_done(root, c, STAGES[last])]
    skipped = len(cells) - len(todo)
    summary: dict[str, Any] = {"name": study.name, "out": str(root), "cells": len(cells), "skipped": skipped,
                               "done": 0, "failed": [], "stopped_after": stop_after}
    if not todo:
        summary.update(wall_s=time.perf_counter() - t_start, overhead_s=0.0, ray=None)
        return summary
    info = init_ray(ray_address, num_cpus=num_cpus, dashboard=dashboard)
    t_ray = time.perf_counter()
    try:
        res = info["resources"]  # a task that asks for more than the cluster has would wait forever
        check_resources(study, res.get("CPU", 0), res.get("GPU", 0),
                        "the embedded Ray instance" if info["embedded"] else f"the Ray cluster at {ray_address}")
        summary["ray"] = {k: info[k] for k in ("address", "embedded", "resources")}
        fns = _remote_fns()
        board = fns["Board"].remote()
        gpu = info["resources"].get("GPU", 0) > 0
        sched = Scheduler(root=root, todo=todo, states=states, tasks=fns, board=board, gpu=gpu,
                          retries=study.retries, stop_after=stop_after, progress=progress)
        summary["stage_wall_s"] = sched.loop(poll_s)
        summary["done"] = sched.finished
        summary["failed"] = sched.failed
        summary["busy_s"] = sched.busy_s
    finally:
        t_stop = time.perf_counter()
        shutdown_ray(info)
    wall = time.perf_counter() - t_start
    summary["wall_s"] = wall
    summary["ray_start_s"] = t_ray - t_start
    # when cells run one at a time (one CPU), what is neither Ray's start nor a stage's own work
    # is the runner's overhead: scheduling, task start-up, bookkeeping
    summary["ray_stop_s"] = time.perf_counter() - t_stop
    summary["overhead_s"] = max(0.0, t_stop - t_ray - summary.get("busy_s", 0.0))
    return summary


@dataclass(kw_only=True)
class Scheduler:
    """Runs the unfinished stages of the cells ``todo`` on Ray and keeps their ``state.json``.

    Each cell moves through the states of :mod:`.states` (every move checked by
    ``states.transition``); ``states`` holds each cell's ``state.json`` content (``cell_state``),
    updated and saved as the cell moves. :meth:`loop` runs until every cell is finished or failed
    and returns the wall time per stage; ``finished``, ``failed`` and ``busy_s`` then say how it went.
    """

    root: Path  # the study folder
    todo: list[dict[str, Any]]  # the cells to run, in the spec's order (``Cell.to_dict()``)
    states: dict[str, dict[str, Any]]  # cell key -> its state.json content
    tasks: dict[str, Any]  # the Ray tasks ``collect`` / ``train`` / ``eval`` (``_remote_fns``)
    board: Any  # the progress actor the tasks report to
    gpu: bool = False  # the cluster has a GPU (``train_gpus = "auto"`` then asks for one)
    retries: int = 0  # further attempts of a stage that raised, before its cell is failed
    stop_after: str = "eval"  # the last stage to run (collect | train | eval)
    progress: bool = True  # draw progress bars

    finished: int = field(default=0, init=False)  # cells finished in this run
    failed: list[dict[str, Any]] = field(default_factory=list, init=False)  # {"cell", "name", "stage", "error", "log"}
    busy_s: float = field(default=0.0, init=False)  # the stages' own time, summed over their tasks
    stage_wall: dict[str, float] = field(default_factory=dict, init=False)  # stage -> wall time of its tasks

    def __post_init__(self) -> None:
        if self.stop_after not in STAGES:
            raise ValueError(f"stop_after must be one of {STAGES}, got {self.stop_after!r}")
        self.root = Path(self.root)
        self.last = STAGES.index(self.stop_after)
        self.cells: dict[str, dict[str, Any]] = {c["key"]: c for c in self.todo}
        self.order = {c["key"]: i for i, c in enumerate(self.todo)}
        # every cell of this run starts pending; its state.json status changes with its first move
        self.phase: dict[str, CellState] = {k: CellState.PENDING for k in self.cells}
        self.inflight: dict[Any, tuple[str, str]] = {}  # ref -> (stage, cell key or data key)
        self.data_waiting: dict[str, list[str]] = {}
        self.data_ok: set[str] = set()
        self.bars: dict[str, Any] = {}
        self.overall: Any = None
        self.started: dict[Any, float] = {}
        self.train_queue: list[str] = []
        self.cpus = 1.0
        self.holding = False

    def _move(self, key: str, new: CellState) -> dict[str, Any]:
        """Move cell ``key`` to ``new`` (a legal move, or IllegalTransition); its state, not yet saved."""
        self.phase[key] = transition(self.phase[key], new, f"cell {self.cells[key]['name']}")
        st = self.states[key]
        st["status"] = new.value
        return st

    def _running(self, stage: str) -> int:
        return sum(1 for s, _ in self.inflight.values() if s == stage)

    def _pump(self) -> None:
        """Start queued trainings while CPUs are left. Evaluations come first: each evaluation in
        flight holds back one training slot, so finished trainings are evaluated (and their results
        written) before the next trainings start, rather than queueing behind all of them."""
        while self.train_queue and not self.holding:
            cell = self.cells[self.train_queue[0]]
            slots = max(1, int(self.cpus // max(float(cell["resources"]["train_cpus"]), 1e-3)))
            if self._running("train") + self._running("eval") >= slots and self._running("train") + \
                    self._running("eval") > 0:
                return
            self.submit("train", self.train_queue.pop(0))

    # submission -------------------------------------------------------------------------------

    def _opts(self, stage: str, cell: dict[str, Any]) -> dict[str, Any]:
        r = cell["resources"]
        if stage == "collect":
            return {"num_cpus": float(r["collect_cpus"])}
        if stage == "train":
            want_gpu = r["train_gpus"] == 1 or (r["train_gpus"] == "auto" and self.gpu)
            return {"num_cpus": float(r["train_cpus"]), "num_gpus": 1 if want_gpu else 0}
        return {}

    def submit(self, stage: str, key: str) -> None:
        cell = self.cells[key]
        keys = self.data_waiting.get(cell["data_key"], [key]) if stage == "collect" else [key]
        for k in keys:
            st = self._move(k, CellState.running(stage))
            st["attempts"][stage] = st["attempts"].get(stage, 0) + 1
            _save_state(self.root, self.cells[k], st)
        if stage == "collect":
            ref = self.tasks["collect"].options(**self._opts(stage, cell)).remote(cell, str(self.root), self.board)
        elif stage == "train":
            opts = self._opts(stage, cell)
            ref = self.tasks["train"].options(**opts).remote(cell, str(self.root), self.board, opts["num_gpus"] > 0)
        else:
            ref = self.tasks["eval"].remote(cell, str(self.root), self.board)
        self.inflight[ref] = (stage, key if stage != "collect" else cell["data_key"])
        self.started[ref] = time.perf_counter()

    def advance(self, key: str, after: str | None) -> None:
        """Submit the next unfinished stage of cell ``key`` (after stage ``after`` finished)."""
        cell = self.cells[key]
        start = 0 if after is None else STAGES.index(after) + 1
        for j in range(self.last, start - 1, -1):  # continue after the latest finished stage
            if C.stage_done(self.root, cell, STAGES[j]):
                start = j + 1
                break
        for i in range(start, self.last + 1):
            stage = STAGES[i]
            if C.stage_done(self.root, cell, stage):
                if stage == "collect":
                    self.data_ok.add(cell["data_key"])
                continue
            if stage == "collect":
                dk = cell["data_key"]
                if dk in self.data_ok:
                    continue
                waiting = self.data_waiting.setdefault(dk, [])
                waiting.append(key)
                if len(waiting) == 1:
                    self.submit("collect", key)
                return
            if stage == "train":
                _save_state(self.root, cell, self._move(key, CellState.QUEUED))
                self.train_queue.append(key)
                # half-finished trainings first (finish what was started), then the spec's order
                self.train_queue.sort(key=lambda k: (not (C.train_dir(self.root, self.cells[k])
                                                          / "train_state.json").is_file(), self.order[k]))
                self._pump()
            else:
                self.submit(stage, key)
            return
        self._finish(key)

    def _finish(self, key: str) -> None:
        _save_state(self.root, self.cells[key], self._move(key, CellState.finished(self.stop_after)))
        self.finished += 1
        self._close_bar(key)
        if self.overall is not None:
            self.overall.update(1)

    def _fail(self, key: str, stage: str, err: dict[str, Any]) -> None:
        cell = self.cells[key]
        st = self._move(key, CellState.FAILED)
        st["failed_stage"] = stage
        _save_state(self.root, cell, st)
        self.failed.append({"cell": key, "name": cell["name"], "stage": stage, "error": err["error"],
                            "log": err["log"]})
        self._close_bar(key)
        if self.overall is not None:
            self.overall.update(1)
            self.overall.write(f"study: cell {cell['name']} failed in {stage}: {err['error']} (log: {err['log']})")

    def on_error(self, stage: str, key: str, exc: BaseException) -> None:
        keys = self.data_waiting.pop(key, []) if stage == "collect" else [key]
        log = (str(C.data_dir(self.root, self.cells[keys[0]]).with_name(key + ".log")) if stage == "collect"
               else str(C.cell_dir(self.root, self.cells[key]) / "log.txt"))
        cause = getattr(exc, "cause", None) or exc
        err = {"stage": stage, "error": f"{type(cause).__name__}: {cause}".splitlines()[0][:500],
               "traceback": "".join(traceback.format_exception(exc))[-4000:], "time": time.time(), "log": log}
        n = self.states[keys[0]]["attempts"].get(stage, 0)
        for k in keys:
            st = self.states[k]
            st["errors"].append(err)
            _save_state(self.root, self.cells[k], st)
        if n <= self.retries:
            if stage == "collect":
                self.data_waiting[key] = keys
                self.submit("collect", keys[0])
            else:
                self.submit(stage, key)
            return
        for k in keys:
            self._fail(k, stage, err)

    # the loop ---------------------------------------------------------------------------------

    def loop(self, poll_s: float) -> dict[str, float]:
        import ray
        from tqdm import tqdm

        self.overall = tqdm(total=len(self.cells), desc="study cells", unit="cell", disable=not self.progress,
                            position=0, leave=True)
        try:
            self.cpus = float(ray.cluster_resources().get("CPU", 1.0))
            self.holding = True  # queue every cell's first stage, then start them in priority order
            for key in list(self.cells):
                # a new run gives every stage a fresh retry budget
                self.states[key]["attempts"] = {s: 0 for s in STAGES}
                self.advance(key, None)
            self.holding = False
            self._pump()
            while self.inflight or self.train_queue:
                if not self.inflight:
                    self._pump()
                done, _ = ray.wait(list(self.inflight), num_returns=1, timeout=poll_s)
                for ref in done:
                    stage, key = self.inflight.pop(ref)
                    self.stage_wall[stage] = self.stage_wall.get(stage, 0.0) + time.perf_counter() - self.started.pop(ref)
                    try:
                        self.busy_s += ray.get(ref)["busy_s"]
                    except Exception as e:  # the stage raised, or its worker died
                        self.on_error(stage, key, e)
                        continue
                    if stage == "collect":
                        self.data_ok.add(key)
                        for k in self.data_waiting.pop(key, []):
                            self.advance(k, "collect")
                    else:
                        self.advance(key, stage)
                self._pump()
                self._draw()
        finally:
            for b in self.bars.values():
                b.close()
            self.overall.close()
        return self.stage_wall

    def _draw(self) -> None:
        if not self.progress:
            return
        import ray
        from tqdm import tqdm

        try:
            snap = ray.get(self.board.snapshot.remote(), timeout=5)
        except Exception:  # noqa: BLE001 - progress is cosmetic
            return
        running = {key for _, key in self.inflight.values()}
        for key, (stage, done, total, _) in snap.items():
            k = key.split(":", 1)[1] if key.startswith("data:") else key
            if k not in running:
                continue
            label = (f"collect {self.cells[self.data_waiting[k][0]]['coverage']['label']}"
                     if key.startswith("data:") and self.data_waiting.get(k) else
                     f"{self.cells[k]['name']} {stage}" if k in self.cells else key)
            bar = self.bars.get(key)
            if bar is None or bar.desc != label or bar.total != total:
                if bar is not None:
                    bar.close()
                bar = self.bars[key] = tqdm(total=total, desc=label, leave=False, position=len(self.bars) + 1,
                                            file=sys.stderr)
            bar.n = done
            bar.refresh()

    def _close_bar(self, key: str) -> None:
        b = self.bars.pop(key, None)
        if b is not None:
            b.close()
