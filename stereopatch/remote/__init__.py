"""Policies outside this process: a client of the policy server (``stereopatch_policy_server``),
:class:`RemotePolicy`, and :func:`open_policy`, which resolves ``--policy DIR`` and
``--policy ws://HOST:PORT`` alike (docs/policies.md, "Using a remote policy").

Only :mod:`.features` is imported here; the client modules import ``websockets`` and the server
package when used.
"""

from __future__ import annotations

from typing import Any

__all__ = ["open_policy", "is_remote", "remote_policy_id", "policy_label", "RemotePolicy", "RemoteError"]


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


def remote_policy_id(spec: str) -> str:
    """What identifies a served policy (for a results file header): ``remote:sha256:...`` of the
    policy name and spec its server declares (connects once)."""
    import hashlib
    import json

    from .client import RemotePolicy

    with RemotePolicy(spec) as rp:
        text = json.dumps({"policy": rp.name, "spec": rp.spec}, sort_keys=True, default=str)
    return "remote:sha256:" + hashlib.sha256(text.encode()).hexdigest()


def policy_label(spec: str) -> str:
    """A short name of a ``--policy`` value: a checkpoint folder's name, or ``HOST_PORT`` of a server."""
    from pathlib import Path

    if is_remote(spec):
        from urllib.parse import urlsplit

        u = urlsplit(spec.strip())
        return f"remote_{(u.hostname or 'host').replace(':', '_')}_{u.port}"
    return Path(spec).name


def __getattr__(name: str) -> Any:
    if name in ("RemotePolicy", "RemoteError"):
        from . import client

        return getattr(client, name)
    raise AttributeError(name)
