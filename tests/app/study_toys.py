"""A tiny real study folder for the workbench tests: its stages run in-process (no Ray): collect 2
stack_extract demonstrations, train a StereoPatch-ACT for 4 steps, evaluate 2 episodes; a second cell
(appearance) stays unfinished."""

from __future__ import annotations

from pathlib import Path

RAW = {"study": {"name": "tiny", "task": "stack_extract", "variants": ["stereopatch", "appearance"]},
       "coverage": [{"demos": 2}], "train": {"steps": 4, "batch_size": 4, "val_fraction": 0.0, "threads": 1},
       "eval": {"episodes": 2, "seed": 90000}}


def make_study(root: Path) -> list[dict]:
    """Write the study into ``root``; returns its cells (the first one finished)."""
    import torch

    from stereopatch.study import cells as C
    from stereopatch.study.runner import prepare
    from stereopatch.study.spec import parse_spec

    torch.set_num_threads(1)
    cells = prepare(parse_spec(RAW), root, resume=False)
    C.collect_stage(cells[0], root)
    C.train_stage(cells[0], root)
    C.eval_stage(cells[0], root)
    return cells
