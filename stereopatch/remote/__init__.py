"""Policies outside this process: a client of the policy server (``stereopatch_policy_server``),
:class:`RemotePolicy`, and :func:`open_policy`, which resolves ``--policy DIR`` and
``--policy ws://HOST:PORT`` alike (docs/policies.md, "Using a remote policy").

Only :mod:`.features` is imported here; the client modules import ``websockets`` and the server
package when used.
"""

from __future__ import annotations

from typing import Any

__all__ = ["open_policy", "is_remote", "RemotePolicy", "RemoteError"]


def is_remote(spec: Any) -> bool:
    """Whether a ``--policy`` value names a policy server (``ws://`` or ``wss://``)."""
    return isinstance(spec, str) and spec.strip().lower().startswith(("ws://", "wss://"))


def open_policy(spec: str, **kw: Any) -> Any:
    """A checkpoint folder -> ``load_policy`` (keywords: ``device``, ...); ``ws://HOST:PORT[?token-file=PATH]``
    -> a connected :class:`~.client.RemotePolicy` (keywords: ``token``, ``allow``, ``timeout_s``)."""
    if is_remote(spec):
        from .client import RemotePolicy

        return RemotePolicy(spec, **kw)
    from stereopatch.checkpoint.store import load_policy

    return load_policy(spec, **kw)


def __getattr__(name: str) -> Any:
    if name in ("RemotePolicy", "RemoteError"):
        from . import client

        return getattr(client, name)
    raise AttributeError(name)
