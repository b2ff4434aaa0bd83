"""``workbench policy check`` and the check every rollout runs before anything moves
(docs/policies.md, "Contract check"; the comparison itself is ``workbench/policycheck.py``).

:func:`check_rollout` is called by ``workbench rollout`` and by the rollout service with the
policy object and the opened environment: on a mismatch it raises
:class:`~workbench.policycheck.ContractMismatch` listing every one, and the rollout is refused
before its first reset. The scripted expert is not checked (it is the environment's own).
"""

from __future__ import annotations

import sys
from typing import Annotated, Any

import tyro

__all__ = ["check_rollout", "policy_check"]


def check_rollout(policy: Any, name: str, env: Any, env_name: str = "environment") -> None:
    """Refuse (:class:`~workbench.policycheck.ContractMismatch`) a policy whose features do not
    match ``env.spec``."""
    from stereopatch.remote.features import policy_features

    from ..policycheck import env_features, require_match

    require_match(name, policy_features(policy, name), env_features(env.spec, env_name))


def policy_check(policy: str, episodes: str | None = None, env: str | None = None,
                 json_out: Annotated[bool, tyro.conf.arg(name="json")] = False, token: str | None = None,
                 token_file: str | None = None,
                 allow_bridge: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = (),
                 device: str = "cpu") -> int:
    """Compare a policy's input and output features with episodes or an environment.

    Checks keys, camera names and image shapes, dtypes, state/action dimensions (and their names and
    units where both sides record them), normalisation statistics present and finite. Prints every
    mismatch; exit 0 when they match, 2 on a mismatch or bad input.

    Args:
        policy: a policy checkpoint directory, or ``ws://HOST:PORT`` (a policy server;
            ``?token-file=PATH`` or ``$STEREOPATCH_POLICY_TOKEN`` for its token).
        episodes: a folder of episodes (one episode or a tree of them; manifests only are read).
        env: ``sim:TASK`` (the embedded simulator) or ``ws://HOST:PORT`` (a ``workbench bridge``,
            observed only: the robot is not driven).
        json_out: print the report as one JSON line on stdout.
        token: bridge token (``--env ws://``), as for ``workbench rollout``.
        token_file: file holding the bridge token.
        allow_bridge: ``HOST:PORT`` of a bridge ``--env`` may name (repeatable; default loopback only).
        device: where a checkpoint policy is loaded (its features only are read): auto, cpu, cuda, cuda:N or mps.
    """
    from stereopatch.core.jsonsafe import dumps

    from ..policycheck import check, env_features, episodes_features, report

    if (episodes is None) == (env is None):
        raise SystemExit("policy check: give one of --episodes DIR and --env sim:TASK|ws://HOST:PORT")
    from stereopatch.core.device import DeviceError, resolve_device
    from stereopatch.remote import is_remote

    if not is_remote(policy):  # an unavailable device first, as every model command does
        try:
            resolve_device(device)
        except DeviceError as e:
            print(f"policy check: {e}", file=sys.stderr, flush=True)
            return 2
    try:
        features = _policy_features(policy, device)
    except SystemExit:
        raise
    except Exception as ex:
        print(f"policy check: cannot open policy {policy!r}: {ex}", file=sys.stderr, flush=True)
        return 2
    try:
        data = episodes_features(episodes) if episodes is not None else _env_data(env, token, token_file,
                                                                                   allow_bridge)
    except SystemExit:
        raise
    except Exception as ex:
        detail = getattr(ex, "detail", None)
        what = f"episodes {episodes!r}" if episodes is not None else f"env {env!r}"
        print(f"policy check: cannot read {what}: {ex}{f' ({detail})' if detail else ''}", file=sys.stderr, flush=True)
        return 2
    found = check(features, data)
    if json_out:
        print(dumps(report(features, data, found), what="policy check report"), flush=True)
    else:
        for m in found:
            print(f"mismatch: {m.line()}", flush=True)
        n = f": {len(found)} mismatch{'es' if len(found) != 1 else ''}" if found else ""
        print(f"policy check: {features.name} {'does not match' if found else 'matches'} {data.source}{n}", flush=True)
    return 0 if not found else 2


def _policy_features(spec: str, device: str) -> Any:
    import os

    from stereopatch.remote import is_remote, open_policy
    from stereopatch.remote.features import policy_features

    if not is_remote(spec) and not os.path.isdir(spec):
        raise SystemExit(f"policy check: policy {spec!r} is neither a checkpoint directory nor ws://HOST:PORT")
    pol = open_policy(spec) if is_remote(spec) else open_policy(spec, device=device)
    try:
        return policy_features(pol, os.path.basename(os.path.normpath(spec)) if not is_remote(spec) else None)
    finally:
        getattr(pol, "close", lambda: None)()


def _env_data(env: str, token: str | None, token_file: str | None, allow_bridge: tuple[str, ...]) -> Any:
    from ..policycheck import env_features
    from .envs import open_env
    from .targets import set_default

    if not env.startswith(("sim:", "ws://", "wss://")):
        raise SystemExit(f"policy check: env {env!r}: expected sim:TASK or ws://HOST:PORT")
    try:
        set_default(allow_bridge)
    except ValueError as ex:
        raise SystemExit(f"policy check: {ex}") from None
    kw: dict[str, Any] = {}
    if env.startswith(("ws://", "wss://")):
        kw["role"] = "observe"
        if token_file:
            kw["token_file"] = token_file
    e = open_env(env, token, **kw)
    try:
        return env_features(e.spec, env)
    finally:
        e.close()
