"""A small lazy subcommand dispatcher on top of tyro.

Each command is named by ``"module:function"`` and imported only when it runs, so ``--help`` is
instant and a command's heavy imports (torch, mujoco) cost nothing to the others. Groups nest one
level (``stereopatch checkpoint info PATH``). Every command's own ``--help`` comes from tyro, built
from the function's signature and docstring.
"""

from __future__ import annotations

import importlib
import sys
from dataclasses import dataclass
from typing import Callable, Sequence, Union


@dataclass(frozen=True)
class Command:
    target: str  # "package.module:function"
    help: str
    raw: bool = False  # the function parses its own arguments: called as fn(args, prog=...)


Table = dict[str, Union[Command, "dict[str, Command]"]]


def _load(target: str) -> Callable:
    mod, _, fn = target.partition(":")
    return getattr(importlib.import_module(mod), fn)


def _usage(prog: str, table: Table, description: str) -> str:
    lines = [f"usage: {prog} COMMAND [ARGS...]", "", description, "", "commands:"]
    width = max(len(k) for k in table) + 2
    for name, cmd in table.items():
        if isinstance(cmd, dict):
            sub = ", ".join(cmd)
            lines.append(f"  {name:<{width}}{'group: ' + sub}")
        else:
            lines.append(f"  {name:<{width}}{cmd.help}")
    lines += ["", f"Run '{prog} COMMAND --help' for the options of a command."]
    return "\n".join(lines)


def dispatch(prog: str, table: Table, description: str, argv: Sequence[str] | None = None) -> int:
    """Run the command named by ``argv[0]``; print usage for ``--help`` or an unknown name."""
    import tyro

    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage(prog, table, description))
        return 0 if args else 2
    name, rest = args[0], args[1:]
    if name not in table:
        print(f"{prog}: unknown command {name!r}\n", file=sys.stderr)
        print(_usage(prog, table, description), file=sys.stderr)
        return 2
    entry = table[name]
    if isinstance(entry, dict):
        return dispatch(f"{prog} {name}", entry, f"'{name}' commands", rest)
    fn = _load(entry.target)
    from stereopatch.core.validation import DataError

    try:
        result = fn(rest, prog=f"{prog} {name}") if entry.raw else tyro.cli(fn, args=rest, prog=f"{prog} {name}")
    except DataError as e:  # invalid or missing data (a checkpoint, an episode, a config): one line, no traceback
        print(f"{prog} {name}: {e}", file=sys.stderr)
        return 2
    except ValueError as e:
        # --device names a device this machine does not have: one line, exit 2. The class is looked
        # up only where the command loaded it: importing it here would load torch for every --help.
        device = sys.modules.get("stereopatch.core.device")
        if device is not None and isinstance(e, device.DeviceError):
            print(f"{prog} {name}: {e}", file=sys.stderr)
            return 2
        raise
    return int(result) if isinstance(result, int) else 0
