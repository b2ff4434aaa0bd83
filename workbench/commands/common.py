"""What every diagnostics command shares: the policy ``--policy`` names (as a
:class:`~workbench.diagnostics.contract.DiagnosablePolicy`), the episodes and frames of
``--episodes``, one-line input errors (stderr, exit status 2) and JSON output.

Every command reaches its policy through the policy contract only; a diagnostic the policy lacks
a capability for ends in one line ``workbench CMD: policy X lacks <capability>: <why>`` and exit
status 2 (``MissingCapability`` is a ``ValueError`` like every user error).
"""

from __future__ import annotations

import functools
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Optional

from stereopatch.core.jsonsafe import dumps

from ..episodes import check_frame

PROG = "workbench"

__all__ = ["PROG", "DiagnosticsInputError", "guarded", "OpenedPolicy", "open_policy", "episodes_under",
           "select_episode", "frame_of", "check_policy_frame", "print_json", "write_json", "frame_ref", "parse_ref"]


class DiagnosticsInputError(ValueError):
    """Bad command-line input; the message says what is wrong and what is allowed."""


def guarded(name: str) -> Callable[[Callable[..., int]], Callable[..., int]]:
    """Turn the expected input errors of command ``name`` into one stderr line and exit status 2."""

    def deco(fn: Callable[..., int]) -> Callable[..., int]:
        @functools.wraps(fn)
        def run(*args: Any, **kw: Any) -> int:
            try:
                return fn(*args, **kw)
            except (ValueError, IndexError, KeyError, FileNotFoundError, NotADirectoryError) as e:
                msg = e.args[0] if (isinstance(e, KeyError) and e.args) else str(e)
                print(f"{PROG} {name}: {msg}", file=sys.stderr)
                return 2

        return run

    return deco


# ----------------------------------------------------------------------------------------------
# the policy


@dataclass
class OpenedPolicy:
    """A command's policy: ``policy`` (the contract), ``label`` (what ``--policy`` said, for the
    JSON's ``policy`` key) and ``device`` (where it runs)."""

    policy: Any  # DiagnosablePolicy
    label: str
    device: str


def open_policy(spec: Any, device: str = "auto") -> OpenedPolicy:
    """The policy ``--policy`` names, as a DiagnosablePolicy: a checkpoint folder (loaded on
    ``device``; an unavailable device is refused before any file is read), a policy server
    ``ws://HOST:PORT`` (``stereopatch.remote.open_policy``; it runs where the server runs), or, for
    Python callers, an object that satisfies the contract (or a StereoPatch Policy) as it is."""
    from stereopatch.remote import is_remote
    from stereopatch.remote import open_policy as open_any

    from workbench.diagnostics.adapter import as_diagnosable

    if not isinstance(spec, (str, Path)):
        d = as_diagnosable(spec)
        return OpenedPolicy(d, d.name, "in process")
    if is_remote(spec):
        return OpenedPolicy(as_diagnosable(open_any(str(spec))), str(spec), "remote")
    from stereopatch.checkpoint.store import load_policy
    from stereopatch.core.device import resolve_device

    dev = resolve_device(device)
    p = Path(spec)
    if not p.exists():
        raise DiagnosticsInputError(f"policy checkpoint {str(spec)!r} does not exist")
    return OpenedPolicy(as_diagnosable(load_policy(p, device=dev)), str(spec), str(dev))


def check_policy_frame(policy: Any, obs: Any, where: str) -> None:
    """The frame's state has the policy's state dimension (``observation_spec().state_dim``)."""
    S, want = int(obs.state.shape[0]), int(policy.observation_spec().state_dim)
    if S != want:
        raise DiagnosticsInputError(f"{where}: the frame's state has {S} dims but the policy expects {want}")


# ----------------------------------------------------------------------------------------------
# episodes and frames


def episodes_under(root: str) -> list[tuple[str, Path]]:
    """``[(name, path)]`` of the episodes under ``root``; the name is the path relative to root."""
    from stereopatch.data.store import list_episodes

    r = Path(root)
    if not r.exists():
        raise DiagnosticsInputError(f"episode folder {root!r} does not exist")
    paths = list_episodes(r)
    if not paths:
        raise DiagnosticsInputError(f"no episodes under {root!r}")
    return [(p.name if p == r else str(p.relative_to(r)), p) for p in paths]


def select_episode(root: str, episode: str):
    """Open the episode named ``episode`` (its name, its folder name, or its index in the sorted
    listing) under ``root``."""
    from stereopatch.data.store import open_episode

    eps = episodes_under(root)
    names = [n for n, _ in eps]
    hit = [p for n, p in eps if n == episode]
    if not hit:
        hit = [p for n, p in eps if p.name == episode]
        if len(hit) > 1:
            raise DiagnosticsInputError(f"episode name {episode!r} is ambiguous under {root!r}; use one of "
                                        f"{', '.join(n for n, p in eps if p.name == episode)}")
    if not hit and episode.lstrip("-").isdigit():
        i = int(episode)
        if not -len(eps) <= i < len(eps):
            raise DiagnosticsInputError(f"episode index {i} is out of range: {root!r} holds {len(eps)} episodes "
                                        f"(0..{len(eps) - 1})")
        hit = [eps[i][1]]
    if not hit:
        shown = ", ".join(names[:8]) + (f", ... ({len(names)} in all)" if len(names) > 8 else "")
        raise DiagnosticsInputError(f"unknown episode {episode!r} under {root!r}; known: {shown}")
    return open_episode(hit[0])


def frame_of(ep: Any, t: int):
    """Frame ``t`` of ``ep`` (negative counts from the end) as an Observation."""
    return ep.observation(check_frame(ep.name, len(ep), t, negative=True, error=DiagnosticsInputError))


def frame_ref(ep: Any, t: int) -> dict[str, Any]:
    return {"episode": ep.name, "frame": int(t if t >= 0 else len(ep) + t), "frames": len(ep)}


def parse_ref(s: str) -> tuple[str, int]:
    """``EPISODE@FRAME`` as ``(episode, frame)``."""
    name, sep, t = s.rpartition("@")
    if not sep or not t.lstrip("-").isdigit():
        raise DiagnosticsInputError(f"frame reference {s!r} must be EPISODE@FRAME")
    return name, int(t)


# ----------------------------------------------------------------------------------------------
# output


def print_json(d: Any) -> None:
    print(dumps(d, what="output"))


def write_json(out: dict[str, Any], target: Optional[str]) -> None:
    """``out`` to the file ``target`` (``-`` or None: stdout)."""
    if target in (None, "-"):
        print_json(out)
        return
    p = Path(target)
    if p.parent and not p.parent.exists():
        raise DiagnosticsInputError(f"folder {str(p.parent)!r} for --json does not exist")
    p.write_text(dumps(out, what="output", indent=1) + "\n")
