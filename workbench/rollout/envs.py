"""Opening the environment a live rollout runs in, from its one-string name.

``sim:TASK`` is the embedded simulator (``drivers.make_sim_env``); ``ws://HOST:PORT`` (or ``wss://``)
is a robot behind a workbench bridge, opened in the control role (``bridge.BridgeEnv``), with the
token from the argument or the ``WORKBENCH_BRIDGE_TOKEN`` environment variable, and only if the
operator allowed that bridge (``targets.py``: ``--allow-bridge``, loopback by default). The headless
``workbench rollout`` command and the server's rollout service both open environments here.
"""

from __future__ import annotations

import os
from typing import Any

TOKEN_ENV = "WORKBENCH_BRIDGE_TOKEN"


def open_env(spec: str, token: str | None = None, depth_source: str | None = None, **kw: Any) -> Any:
    """``sim:TASK`` -> the embedded simulator; ``ws://HOST:PORT`` -> a BridgeEnv (control role).

    ``depth_source`` (``sgbm``, ``onnx:PATH``; default the environment's own depth) recomputes each
    observation's depth from its stereo pair (``stereopatch.data.depth.with_depth_source``)."""
    if spec.startswith("sim:"):
        from .drivers import make_sim_env

        env = make_sim_env(spec[4:], **kw)
    elif spec.startswith(("ws://", "wss://")):
        from .bridge import BridgeEnv
        from .targets import check as check_target

        check_target(spec)  # only the bridges the operator allowed (--allow-bridge; loopback by default)
        env = BridgeEnv(spec, token or os.environ.get(TOKEN_ENV), **kw)
    else:
        raise ValueError(f"env {spec!r}: expected sim:TASK or ws://HOST:PORT")
    if depth_source is None or depth_source == "rendered":
        return env
    from stereopatch.data.depth import with_depth_source

    try:
        return with_depth_source(env, depth_source)
    except BaseException:
        env.close()
        raise
