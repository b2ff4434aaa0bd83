"""Policies outside this process: a client of the policy server (``stereopatch_policy_server``),
:class:`RemotePolicy`, and :func:`open_policy`, which resolves ``--policy DIR`` and
``--policy ws://HOST:PORT`` alike (docs/policies.md, "Using a remote policy").

Only :mod:`.features` is imported here; the client modules import ``websockets`` and the server
package when used.
"""

from __future__ import annotations

from typing import Any

__all__ = ["open_policy", "is_remote", "describe", "remote_policy_id", "policy_label", "RemotePolicy", "RemoteError"]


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


def describe(spec: str, **kw: Any) -> dict[str, Any]:
    """What a registry lists of a served policy, in ``stereopatch.checkpoint.store.describe``'s keys
    (``path`` is the ``ws://`` spec; ``problems`` empty): connects once, says hello, closes. A server
    that cannot be reached or refuses is a :class:`RemoteError` (a one-line ``DataError``)."""
    from .client import RemotePolicy

    with RemotePolicy(spec, **kw) as rp:
        s = rp.spec
        ex = s.get("extras") or {}
        cams = s["cameras"]
        scene = next((c for c, k in rp.camera_keys().items() if k == "rgb"), None)
        shape = next((c["image_shape"][:2] for c in cams if c["name"] == scene), None)
        norm = s.get("normalization") if isinstance(s.get("normalization"), dict) else {}
        return {"path": spec, "name": rp.name, "remote": {"url": rp.url, "server": rp.hello.get("server"),
                                                          "capabilities": sorted(rp.capabilities),
                                                          "cameras": [c["name"] for c in cams]},
                "head": str(ex.get("head") or "remote"),
                "perception": {"variant": str(ex.get("perception") or "remote"), "grid": s.get("grid"),
                               "image_size": None if shape is None else list(shape)},
                "state_dim": int(s["state_dim"]), "action_dim": int(s["action_dim"]), "chunk": int(s["chunk"]),
                "n_obs_steps": rp.n_obs_steps, "n_action_steps": rp.cfg.n_action_steps, "temporal_ensemble": rp.cfg.temporal_ensemble,
                "normalization_mode": norm.get("mode"), "problems": []}


def remote_policy_id(spec: str) -> str:
    """What identifies a served policy (for a results file header): ``remote:sha256:...`` of the
    policy name and spec its server declares (connects once)."""
    import hashlib

    from stereopatch.core.jsonsafe import dumps

    from .client import RemotePolicy

    with RemotePolicy(spec) as rp:
        text = dumps({"policy": rp.name, "spec": rp.spec}, what="served policy spec", sort_keys=True)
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
