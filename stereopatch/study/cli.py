"""``stereopatch study run|status|report``: the command-line face of studies."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Literal

import tyro

from stereopatch.core.jsonsafe import dumps

Spec = Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="SPEC.toml")]
Dir = Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="DIR")]


def run(spec: Spec, out: str, ray_address: str | None = None, resume: bool = False,
        stop_after: Literal["collect", "train", "eval"] = "eval", num_cpus: int | None = None,
        dashboard: bool = False, quiet: bool = False) -> int:
    """Run a study: every cell collect -> train -> evaluate, as Ray tasks; finished cells are skipped.

    Prints one JSON line at the end (cells, done, skipped, failed with their logs). Exit status 1
    when a cell failed after its retries.

    Args:
        spec: the study TOML file (see docs/studies.md).
        out: the study folder (created; holds data, trainings, per-cell results).
        ray_address: HOST:PORT of a running Ray cluster; default: an embedded Ray on 127.0.0.1.
        resume: continue the study already in OUT (skip finished cells, resume half-trained ones).
        stop_after: end each cell after this stage (e.g. train everything now, evaluate later).
        num_cpus: CPUs of the embedded Ray instance (default: all of this machine's).
        dashboard: start Ray's dashboard (embedded instance only; bound to 127.0.0.1).
        quiet: no progress bars.
    """
    from stereopatch.core.raynet import RayConnectError
    from .runner import StudyStateError, run_study
    from .spec import SpecError, load_spec

    try:
        study = load_spec(spec)
        summary = run_study(study, out, ray_address=ray_address, resume=resume, stop_after=stop_after,
                            num_cpus=num_cpus, dashboard=dashboard, progress=not quiet)
    except (SpecError, StudyStateError, RayConnectError) as e:
        print(f"study run: {e}", file=sys.stderr)
        return 2
    print(dumps(summary, what="study run summary"))
    return 1 if summary["failed"] else 0


def status(out: Dir, json_out: Annotated[bool, tyro.conf.arg(name="json")] = False) -> int:
    """Where a study stands: each cell's stage, training step, evaluation episodes, failures.

    Args:
        out: the study folder.
        json_out: print JSON instead of a table.
    """
    from .status import StudyFolderError, study_status, format_status

    try:
        st = study_status(out)
    except StudyFolderError as e:
        print(f"study status: {e}", file=sys.stderr)
        return 2
    print(json.dumps(st, indent=1) if json_out else format_status(st))
    return 0


def report(out: Dir, json: str | None = None, markdown: str | None = None, plot: list[str] | None = None,
           title: str | None = None) -> int:
    """Aggregate a study's finished cells: the paper-style table, Wilson intervals, cumulative
    milestones, failure classes, and plots (success vs coverage per variant; seen vs held-out).

    Args:
        out: the study folder.
        json: write the report (``cells`` with variant, head, coverage, seed, splits, milestones,
            failures) to this file; default OUT/report.json.
        markdown: write the tables to this markdown file; default OUT/report.md.
        plot: write the plots to these files (.png or .svg; needs matplotlib); may repeat.
        title: the report's title (default: the study's name).
    """
    from .report import build_report, markdown_report
    from .status import StudyFolderError

    try:
        rep = build_report(out, title=title)
    except StudyFolderError as e:
        print(f"study report: {e}", file=sys.stderr)
        return 2
    jpath = Path(json) if json else Path(out) / "report.json"
    mpath = Path(markdown) if markdown else Path(out) / "report.md"
    from .cells import write_json

    write_json(jpath, rep)
    md = markdown_report(rep)
    mpath.parent.mkdir(parents=True, exist_ok=True)
    mpath.write_text(md)
    for p in plot or []:
        from .plots import save_plots

        save_plots(rep, p)
    print(md)
    return 0


def positions(out: Dir, cell: str, split: Literal["seen", "heldout", "all"] = "heldout", limit: int | None = None,
              json_out: Annotated[str | None, tyro.conf.arg(name="json")] = None) -> int:
    """Replay a cell's evaluation episodes: where does the gripper first close, relative to the
    object and to the nearest demonstration anchor? (Needs the cell's trained policy.)

    Args:
        out: the study folder.
        cell: the cell's name (e.g. stereopatch-act-9x2-s0) or key.
        split: which evaluation episodes to replay.
        limit: at most this many episodes.
        json_out: write the per-episode rows and the summary to this file.
    """
    from .positions import replay_positions
    from .status import StudyFolderError

    try:
        res = replay_positions(out, cell, None if split == "all" else split, limit)
    except StudyFolderError as e:
        print(f"study positions: {e}", file=sys.stderr)
        return 2
    if json_out:
        from .cells import write_json

        write_json(json_out, res)
    print(json.dumps(res["summary"], indent=1))
    return 0
