"""Every option of the ``workbench`` command line is documented where its help comes from: a command
built by tyro from its function names each parameter in the docstring's ``Args:`` (tyro shows that
line as the option's help), and a command that parses its own arguments gives every argparse option
a help text. (``stereopatch``'s commands: tests/train/test_train_cli.py, where ``stereopatch train``'s
flags are checked against the config tree.)"""

from __future__ import annotations

import argparse
import importlib
import inspect
import re

from stereopatch.core.cliutil import _load


def _walk(table, prefix=""):
    for k, v in table.items():
        yield from _walk(v, f"{prefix}{k} ") if isinstance(v, dict) else [(prefix + k, v)]


def _documented(fn) -> set[str]:
    doc = (inspect.getdoc(fn) or "").split("Args:", 1)
    return set(re.findall(r"^ {4}(\w+)(?: \([^)]*\))?:", doc[1], re.M)) if len(doc) == 2 else set()


def test_the_docstring_check_reads_the_args_section():
    def cmd(policy: str, frame: int = 0, *, json: bool = False) -> int:
        """Do it.

        Args:
            policy: the checkpoint folder.
            frame (int): the frame.
        """
        return 0

    assert _documented(cmd) == {"policy", "frame"}
    assert set(inspect.signature(cmd).parameters) - _documented(cmd) == {"json"}


def test_every_workbench_command_documents_each_of_its_options():
    from workbench.cli import COMMANDS

    checked, raw = 0, []
    for name, cmd in _walk(COMMANDS):
        fn = _load(cmd.target)
        if cmd.raw:
            raw.append((name, cmd))
            continue
        missing = set(inspect.signature(fn).parameters) - _documented(fn)
        assert not missing, f"workbench {name}: options without a line in its docstring's Args: {sorted(missing)}"
        checked += 1
    assert checked >= 15
    for name, cmd in raw:  # they build an argparse parser in their module's _parser(prog)
        mod = importlib.import_module(cmd.target.partition(":")[0])
        parser = mod._parser(f"workbench {name}")
        assert isinstance(parser, argparse.ArgumentParser)
        bare = [a.option_strings or [a.dest] for a in parser._actions
                if not isinstance(a, argparse._HelpAction) and not (a.help or "").strip()]
        assert not bare, f"workbench {name}: options without a help text: {bare}"
