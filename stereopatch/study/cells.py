"""The three stages of a study cell and the study folder they share.

Study folder (``--out DIR``)::

    DIR/study.json                 the resolved spec and every cell's configuration
    DIR/data/<data key>/           collected demonstrations (shared by the cells that use them) + data.json
    DIR/train/<train key>/         a ``stereopatch train`` run folder (a policy checkpoint) + done.json
    DIR/train/.feature_cache/      frozen-encoder features, shared by every training
    DIR/cells/<cell key>/          cell.json, state.json, eval.results.jsonl, eval.json, log.txt

Paths in these files are relative to the file that names them (``eval.json``: ``policy`` is
``../../train/<train key>``), and the logs name this machine's folders relative to themselves (the
study folder) or by placeholder (``<src>``, ``<site-packages>``: ``eval_results.scrub_paths``), so a
study folder reads the same on any machine it is copied to.

A stage is finished when its marker file exists (written atomically as its last act), so any
stage can be killed at any moment: collection keeps the demonstrations it had staged, training
continues from its last checkpoint (``stereopatch train --resume``), evaluation continues from its
results file (each finished episode is a line of it).

Stages are plain functions (no Ray in here): the runner wraps them in Ray tasks. A cell's state
(``state.json``'s ``status``) and the moves between states are ``states.py``'s state machine.
"""

from __future__ import annotations

import contextlib
import fcntl
import io
import json
import os
import shutil
import threading
import time
import traceback
from pathlib import Path
from typing import Any, Callable, Iterator

from stereopatch.core.jsonsafe import dumps

Progress = Callable[[str, int, int], None]  # (stage, done, total)


def write_json(path: str | Path, obj: Any) -> None:
    """Write JSON atomically (temporary name, fsync, rename); ``jsonsafe.dumps`` refuses (TypeError
    naming the file and the key path) what JSON cannot hold."""
    path = Path(path)
    text = dumps(obj, what=path.name, indent=1)  # before any file is touched
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}.{threading.get_ident()}")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_json(path: str | Path, default: Any = None) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return default


def data_dir(root: Path, cell: dict[str, Any]) -> Path:
    return Path(root) / "data" / cell["data_key"]


def train_dir(root: Path, cell: dict[str, Any]) -> Path:
    return Path(root) / "train" / cell["train_key"]


def cell_dir(root: Path, cell: dict[str, Any]) -> Path:
    return Path(root) / "cells" / cell["key"]


def stage_done(root: Path, cell: dict[str, Any], stage: str) -> bool:
    if cell.get("policy") and stage in ("collect", "train"):  # a served policy: nothing to collect or train
        return True
    marker = {"collect": data_dir(root, cell) / "data.json", "train": train_dir(root, cell) / "done.json",
              "eval": cell_dir(root, cell) / "eval.json"}[stage]
    return marker.is_file()


class _Scrubbed(io.TextIOBase):
    """A log file that writes this machine's folders relative to itself (``scrub_paths``)."""

    def __init__(self, f: Any, bases: dict[str, str]) -> None:
        self._f, self._bases = f, bases

    def write(self, s: str) -> int:
        from stereopatch.evaluation.results import scrub_paths

        self._f.write(scrub_paths(s, self._bases))
        return len(s)

    def flush(self) -> None:
        if not self._f.closed:  # also called when this wrapper is collected, after the file closed
            self._f.flush()

    def fileno(self) -> int:
        return self._f.fileno()

    def writable(self) -> bool:
        return True


@contextlib.contextmanager
def logged(log: Path, title: str, root: str | Path | None = None) -> Iterator[None]:
    """Send this stage's prints (and its traceback, if it raises) to ``log``; the study folder
    ``root`` is written relative to the log, other machine folders by placeholder."""
    from stereopatch.evaluation.results import relative_path

    log.parent.mkdir(parents=True, exist_ok=True)
    bases = {str(root): relative_path(root, log)} if root is not None else {}
    with open(log, "a", buffering=1) as raw:
        f = _Scrubbed(raw, bases)
        f.write(f"\n=== {title} ({time.strftime('%Y-%m-%d %H:%M:%S')}, pid {os.getpid()})\n")
        try:
            with contextlib.redirect_stdout(f), contextlib.redirect_stderr(f):
                yield
        except BaseException:
            f.write(traceback.format_exc())
            raise


# ----------------------------------------------------------------------------------------------
# collect


def collect_stage(cell: dict[str, Any], root: str | Path, progress: Progress | None = None) -> dict[str, Any]:
    """Successful expert demonstrations for the cell's coverage: ``demos_per_anchor`` per anchor
    (pick_place, reset option ``anchor``) or ``demos`` in all. A failed expert episode is dropped
    and the next seed tried (at most 100 seeds per demonstration)."""
    from ..envs.collect import collect_episodes

    out = data_dir(Path(root), cell)
    if (out / "data.json").is_file():
        return read_json(out / "data.json")
    cov, col = cell["coverage"], cell["collect"]
    groups = ([({"anchor": a}, cov["demos_per_anchor"]) for a in cov["anchors"]] if cov["anchors"]
              else [({}, cov["demos"])])
    stage = out.with_name(out.name + ".staging")
    kept_per, seed, kept = _staged(stage, int(col["seed"]))
    tried = 0
    total = sum(k for _, k in groups)
    with logged(out.with_name(out.name + ".log"), f"collect {cell['task']} {cov['label']} ({kept} staged)", root):
        for options, want in groups:
            got = kept_per.get(json.dumps(options, sort_keys=True), 0)
            while got < want:
                if tried >= 100 * total:
                    raise RuntimeError(f"collect: the expert failed too often ({kept} of {total} demonstrations "
                                       f"after {tried} episodes)")
                tmp = stage / "try"
                shutil.rmtree(tmp, ignore_errors=True)
                s = collect_episodes(cell["task"], 1, tmp, seed, preset=cell["preset"], depth=col["depth"],
                                     noise=float(col["noise"]), progress=False, options=options or None,
                                     env_kwargs=cell.get("env") or None)
                seed, tried = seed + 1, tried + 1
                if s["successes"] == 1:
                    os.replace(s["paths"][0], stage / f"episode_{kept:06d}")
                    kept, got = kept + 1, got + 1
                    if progress:
                        progress("collect", kept, total)
        shutil.rmtree(stage / "try", ignore_errors=True)
        info = {"episodes": kept, "tried_this_run": tried, "seeds": [int(col["seed"]), seed - 1], "coverage": cov}
        print(json.dumps(info))
    if out.exists():  # an earlier attempt that died between the rename and the marker
        shutil.rmtree(out)
    os.replace(stage, out)
    write_json(out / "data.json", info)
    return info


def _staged(stage: Path, first_seed: int) -> tuple[dict[str, int], int, int]:
    """Demonstrations already collected into ``stage`` by an interrupted run: count per reset
    options, the next seed to try, and how many; incomplete episodes are removed."""
    from ..data.episode import is_episode, open_episode

    per: dict[str, int] = {}
    seed, kept = first_seed, 0
    stage.mkdir(parents=True, exist_ok=True)
    for p in sorted(stage.glob("episode_*")):
        try:
            ep = open_episode(p) if is_episode(p) else None
            ok = ep is not None and ep.complete and bool(ep.outcome.get("success"))
        except Exception:  # noqa: BLE001 - a torn episode is collected again
            ok = False
        if not ok or p.name != f"episode_{kept:06d}":
            shutil.rmtree(p, ignore_errors=True)
            continue
        src = ep.meta.source
        opts = {k: v for k, v in (src.get("options") or {}).items() if k != "split"}
        key = json.dumps(opts, sort_keys=True)
        per[key] = per.get(key, 0) + 1
        seed = max(seed, int(src["seed"]) + 1)
        kept += 1
    return per, seed, kept


# ----------------------------------------------------------------------------------------------
# train


def _tail_steps(log: Path, stop: threading.Event, total: int, progress: Progress) -> None:
    while not stop.wait(2.0):
        try:
            lines = log.read_text().splitlines()
            if lines:
                progress("train", int(json.loads(lines[-1])["step"]), total)
        except (OSError, ValueError, KeyError):
            pass


TRAIN_LOCK_WAIT_S = 120.0  # how long a stage waits for another process still training the same run


@contextlib.contextmanager
def _training_lock(path: Path, what: str, wait_s: float = TRAIN_LOCK_WAIT_S) -> Iterator[None]:
    """Hold an exclusive lock on ``path`` while training. A worker of a killed driver can go on for
    a while (until it notices its cluster is gone); a resumed stage waits for it rather than
    training the same run beside it, and gives up after ``wait_s`` naming the holder."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as f:
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    f.seek(0)
                    raise RuntimeError(f"{what}: another process is still training it ({f.read().strip() or 'unknown'}) "
                                       f"after {wait_s:.0f} s") from None
                time.sleep(0.2)
        f.seek(0)
        f.truncate()
        f.write(f"pid {os.getpid()}")
        f.flush()
        yield  # the lock goes with the file (and with the process, however it ends)


def train_stage(cell: dict[str, Any], root: str | Path, progress: Progress | None = None,
                device: str | None = None, threads: int | None = None) -> dict[str, Any]:
    """Train the cell's policy with ``stereopatch train`` (its public entry point), continuing a
    half-finished run from its checkpoint. One process at a time trains a run (``_training_lock``)."""
    root = Path(root)
    out = train_dir(root, cell)
    with _training_lock(out.parent / f".{out.name}.lock", f"cell {cell['name']}"):
        return _train_stage(cell, root, out, progress, device, threads)


def _train_stage(cell: dict[str, Any], root: Path, out: Path, progress: Progress | None,
                 device: str | None, threads: int | None) -> dict[str, Any]:
    import inspect

    from stereopatch.training.cli import train_cli

    if (out / "done.json").is_file():
        return read_json(out / "done.json")
    resume = (out / "train_state.json").is_file()
    if out.exists() and not resume:  # died before its first checkpoint: start over
        shutil.rmtree(out)
    opts = dict(cell["train"])
    params = inspect.signature(train_cli).parameters
    if device and "device" in params:
        opts.setdefault("device", device)
    if threads and "threads" in params:
        opts.setdefault("threads", threads)
    steps = int(opts.get("steps", 10_000))
    stop = threading.Event()
    watcher = None
    if progress:
        watcher = threading.Thread(target=_tail_steps, args=(out / "train_log.jsonl", stop, steps, progress),
                                   daemon=True)
        watcher.start()
    t0 = time.perf_counter()
    try:
        with logged(cell_dir(root, cell) / "log.txt", f"train {cell['name']} ({'resume' if resume else 'new'})",
                    root):
            rc = train_cli(data=[str(data_dir(root, cell))], out=str(out), preset=cell["preset"],
                           variant=cell["variant"], head=cell["head"], seed=int(cell["seed"]), resume=resume,
                           quiet=True, cache_dir=str(root / "train" / ".feature_cache"), **opts)
            if rc:
                raise RuntimeError(f"stereopatch train exited {rc}")
    finally:
        stop.set()
        if watcher:
            watcher.join()
    last = read_json(out / "train_state.json", {})
    missing = [f for f in ("config.json", "stats.json", "model.safetensors") if not (out / f).is_file()]
    if missing:  # a training that saved no policy is not finished: never mark it done
        raise RuntimeError(f"stereopatch train finished without a policy in {out} (no {', '.join(missing)})")
    info = {"step": last.get("step"), "resumed": resume, "wall_s": time.perf_counter() - t0}
    write_json(out / "done.json", info)
    if progress:
        progress("train", steps, steps)
    return info


# ----------------------------------------------------------------------------------------------
# evaluate


def eval_episodes(cell: dict[str, Any]) -> int:
    ev = cell["eval"]
    return int(ev["seen"]) + int(ev["heldout"]) if "seen" in ev else int(ev["episodes"])


def eval_stage(cell: dict[str, Any], root: str | Path, progress: Progress | None = None,
               executor: Any = None) -> dict[str, Any]:
    """Closed-loop evaluation of the cell's policy; episodes append to ``eval.results.jsonl`` as
    they finish (a killed evaluation continues there), the summary goes to ``eval.json``."""
    from stereopatch.evaluation.evaluate import evaluate, summary_for_file

    root = Path(root)
    cdir = cell_dir(root, cell)
    if (cdir / "eval.json").is_file():
        return read_json(cdir / "eval.json")
    n = eval_episodes(cell)
    results = cdir / "eval.results.jsonl"
    stop = threading.Event()
    watcher = None
    if progress:
        def tail() -> None:
            while not stop.wait(2.0):
                with contextlib.suppress(OSError):
                    progress("eval", max(0, len(results.read_text().splitlines()) - 1), n)

        watcher = threading.Thread(target=tail, daemon=True)
        watcher.start()
    try:
        with logged(cdir / "log.txt", f"eval {cell['name']} ({n} episodes from seed {cell['eval']['seed']})", root):
            summary = evaluate(cell.get("policy") or str(train_dir(root, cell)), cell["task"], n, seed=int(cell["eval"]["seed"]),
                               progress=False, env_kw={"preset": cell["preset"], **(cell.get("env") or {})},
                               results=str(results),
                               resume=results.is_file(), executor=executor,
                               n_action_steps=cell["eval"].get("n_action_steps"))
    finally:
        stop.set()
        if watcher:
            watcher.join()
    summary["cell"] = {k: cell[k] for k in ("key", "name", "variant", "head", "seed", "coverage", "task")}
    write_json(cdir / "eval.json", summary_for_file(summary, cdir / "eval.json"))
    if progress:
        progress("eval", n, n)
    return summary
