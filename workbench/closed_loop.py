"""``workbench closed-loop-probe``: a closed-loop probe from the command line (docs/evaluation.md,
"Closed-loop probes"); the library side is ``stereopatch.evaluation.paired``."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Annotated, Literal

import tyro

from stereopatch.core.jsonsafe import dumps


def closed_loop_probe(policy: str, task: str = "stack_extract",
                      intervention: str = "depth-edit",
                      episodes: int = 20, seed: int = 100000, cells: str | None = None,
                      modality: Literal["depth", "rgb", "both"] = "depth", h_mm: float = 30.0,
                      donor_offset: int = 500_000, out: str | None = None, resume: bool = False, workers: int = 1,
                      ray_address: str | None = None, device: str = "auto", n_action_steps: int | None = None,
                      json_out: Annotated[bool, tyro.conf.arg(name="json")] = False, quiet: bool = False) -> int:
    """Closed-loop probe: the same start states twice, as a control arm and as an intervention arm
    whose observations are edited online at every step; the success difference with a paired 95%
    interval (Newcombe) and McNemar's exact test, over all episodes and per split.

    Both arms share reset seeds (episode i: SEED + i). Each arm appends its finished episodes to its
    own results file beside --out (OUT.control.results.jsonl, OUT.intervention.results.jsonl): a
    killed probe continues with --resume, running only what is missing.

    Args:
        policy: a policy checkpoint directory, or ``expert``.
        task: built-in task (stack_extract, pick_place).
        intervention: ``depth-swap`` (depth from a donor scene stepped with the same actions),
            ``occlude`` (a patch set filled with a neutral value), ``depth-edit`` (+H_MM on the target region).
        episodes: start states (episodes per arm).
        seed: first reset seed (shared by both arms).
        cells: patch set R0,C0,R1,C1 (inclusive cells of the policy's patch grid): required for
            occlude; for depth-swap only these cells are swapped; for depth-edit a fixed region
            instead of the target's projected top face.
        modality: what occlude fills: depth (table plane), rgb (mean colour) or both.
        h_mm: depth-edit offset in millimetres (positive: farther from the camera).
        donor_offset: depth-swap: the donor scene of episode i is reset with seed SEED + i + DONOR_OFFSET.
        out: summary JSON to write (the arms' results files go beside it); default
            ``probe_<policy>_<task>_<intervention>_seed<S>_n<N>.json`` in the current folder.
        resume: continue the arms' results files (same policy, task, seed, episodes, intervention).
        workers: worker processes on this machine.
        ray_address: run the episodes as Ray tasks (HOST:PORT; ``local`` starts one on 127.0.0.1).
        device: where the policy runs: auto, cpu, cuda, cuda:N or mps.
        n_action_steps: both arms reuse each predicted chunk: infer once, execute its first N actions, then infer again (1..the policy's chunk length; queue execution), as ``stereopatch eval --n-action-steps``. Default: the policy's own execution. Recorded in both arms' results files and the summary; a resume must give the same N.
        json_out: print the summary as one JSON line on stdout (else a readable summary).
        quiet: no progress bars.
    """
    from stereopatch.evaluation.paired import ProbeError, build_paired, format_summary, run_paired
    from stereopatch.evaluation.results import ResultsFileError

    try:
        dev = "cpu"
        if policy != "expert":
            from stereopatch.core.device import resolve_device

            dev = str(resolve_device(device))
        paired = build_paired(policy, task, intervention, episodes, seed, cells=cells, modality=modality,
                              h_mm=h_mm, donor_offset=donor_offset, device=dev, n_action_steps=n_action_steps)
        if workers < 1:
            raise ProbeError(f"workers must be >= 1, got {workers}")
        name = "expert" if policy == "expert" else Path(policy).resolve().name
        path = Path(out) if out else Path(f"probe_{name}_{task}_{intervention}_seed{seed}_n{episodes}.json")
        if not quiet:
            print(f"closed-loop-probe: results files beside {path}", file=sys.stderr)
        summary = run_paired(paired, path, resume=resume, workers=workers, ray_address=ray_address,
                             progress=not quiet)
    except (ProbeError, ResultsFileError) as e:
        print(f"workbench closed-loop-probe: {e}", file=sys.stderr)
        return 2
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(dumps(summary, what="closed-loop probe summary", indent=2))
    os.replace(tmp, path)
    summary["summary_file"] = str(path)
    if json_out:
        print(dumps(summary, what="closed-loop probe summary"))
    else:
        print(format_summary(summary))
    return 0
