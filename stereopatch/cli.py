"""``stereopatch`` command line: model-library commands (data collection, training, checkpoints)."""

from __future__ import annotations

import sys
from typing import Literal

from stereopatch.core.cliutil import Command, Table, dispatch

COMMANDS: Table = {
    "presets": Command("stereopatch.cli:presets", "print the named config presets as JSON (the train command's tree)"),
    "collect": Command("stereopatch.envs.collect:collect", "record scripted-expert demonstrations of a built-in task"),
    "train": Command("stereopatch.training.cli:main", "train a policy (StereoPatch or a control; ACT or DP) on episodes",
                     raw=True),
    "eval": Command("stereopatch.evaluation.evaluate:eval_cli", "closed-loop evaluation campaign in the built-in simulator"),
    "features": Command("stereopatch.training.features:features_cli",
                        "precompute a policy's frozen encoder features for episodes (shared feature cache)"),
    "task-check": Command("stereopatch.training.taskcheck:task_check", "linear probes: is a task height-ambiguous in RGB and not in depth?"),
    "episodes": {
        "info": Command("stereopatch.data.cli:episodes_info", "list stored episodes: frames, cameras, outcome, complete"),
    },
    "import": Command("stereopatch.data.cli:import_episodes", "import LeRobot v3 / ACT / robomimic data as native episodes"),
    "export": Command("stereopatch.data.cli:export_episodes", "export native episodes (and recorded rollouts) as a LeRobot v3 dataset"),
    "study": {
        "run": Command("stereopatch.study.cli:run", "run a study (cells: collect -> train -> evaluate) on Ray; resumable"),
        "status": Command("stereopatch.study.cli:status", "where a study's cells stand"),
        "report": Command("stereopatch.study.cli:report", "a study's tables, Wilson intervals, milestones and plots"),
        "positions": Command("stereopatch.study.cli:positions", "replay a cell's episodes: where the gripper closes vs object and nearest anchor"),
    },
    "checkpoint": {
        "info": Command("stereopatch.checkpoint.cli:info", "summarise a policy checkpoint: config, parameters, encoders, stats"),
    },
}


def presets(name: str | None = None, head: Literal["act", "dp"] | None = None, stored: bool = False) -> int:
    """Print the named presets (or one of them) as JSON, as ``stereopatch train`` names them: the
    policy's and the perception's fields at the top, then ``rgb``, ``depth``, ``fusion``, ``wrist``,
    ``act``, ``dp`` and the training recipe ``train`` (``act.d_model`` is ``--act.d-model``).

    Args:
        name: a preset name (compact, paper, pretrained, pretrained_vitdepth); all presets when omitted.
        head: ``act`` or ``dp``: the presets as resolved for that head (DP: its observation steps,
            chunk-queue execution), as ``stereopatch train --head`` resolves them.
        stored: print the policy config as a checkpoint stores it (config.json: ``perception`` nested,
            no training recipe) instead.
    """
    import json

    from stereopatch.core.config import PRESETS, get_preset, to_dict

    names = [name] if name else list(PRESETS)
    if stored:
        out = {n: to_dict(get_preset(n, head=head)) for n in names}
    else:
        from stereopatch.training.cli import base_config, flag_tree

        out = {n: flag_tree(*base_config(n, head=head)) for n in names}
    print(json.dumps(out, indent=2))
    return 0


def main(argv: list[str] | None = None) -> int:
    try:
        return dispatch("stereopatch", COMMANDS, "StereoPatch: patch-aligned RGB-depth fusion for robot policies.", argv)
    except KeyError as e:  # unknown preset names and the like: one line, no traceback
        print(f"stereopatch: {e.args[0] if e.args else e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
