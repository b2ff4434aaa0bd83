"""Both console scripts and every command's --help work from the installed environment."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from stereopatch.cli import COMMANDS as SP_COMMANDS
from workbench.cli import COMMANDS as WB_COMMANDS

BIN = Path(sys.executable).parent


def _run(*args):
    return subprocess.run([str(BIN / args[0]), *args[1:]], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "COLUMNS": "100"})


@pytest.mark.parametrize("prog", ["stereopatch", "workbench"])
def test_top_level_help(prog):
    r = _run(prog, "--help")
    assert r.returncode == 0, r.stderr
    assert "commands:" in r.stdout


def _leaves(table, prefix=()):
    for name, entry in table.items():
        if isinstance(entry, dict):
            yield from _leaves(entry, prefix + (name,))
        else:
            yield prefix + (name,)


@pytest.mark.parametrize("cmd", [("stereopatch",) + c for c in _leaves(SP_COMMANDS)]
                         + [("workbench",) + c for c in _leaves(WB_COMMANDS)], ids=" ".join)
def test_every_command_has_help(cmd):
    r = _run(*cmd, "--help")
    assert r.returncode == 0, r.stderr
    assert "usage:" in r.stdout


def test_unknown_command_is_named():
    r = _run("stereopatch", "frobnicate")
    assert r.returncode == 2 and "unknown command 'frobnicate'" in r.stderr


def test_presets_command_prints_json():
    r = _run("stereopatch", "presets", "--name", "paper")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["paper"]["grid"] == [20, 40]  # the train command's tree (--grid)
    assert json.loads(r.stdout)["paper"]["train"]["steps"] == 80_000
    r = _run("stereopatch", "presets", "--name", "paper", "--stored")  # as a checkpoint's config.json
    assert json.loads(r.stdout)["paper"]["perception"]["grid"] == [20, 40]
    r = _run("stereopatch", "presets", "--name", "nope")
    assert r.returncode == 2 and "known presets" in r.stderr


def test_top_level_help_does_not_load_torch():
    """``stereopatch --help``, a bad command name, ``train --help`` and ``checkpoint info --help``
    answer without importing torch, which costs seconds: only a command that runs a model loads it."""
    import subprocess
    import sys

    code = ("import sys\nfrom stereopatch.cli import main\n"
            "for argv in (['--help'], ['no-such-command'], ['train', '--help'],\n"
            "             ['checkpoint', 'info', '--help']):\n"
            "    try:\n        main(argv)\n    except SystemExit:\n        pass\n"
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.stdout.strip().splitlines()[-1] == "False", out.stdout + out.stderr
