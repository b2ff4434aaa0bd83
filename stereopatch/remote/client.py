"""A policy behind a policy server, as a policy object (docs/policies.md, "Using a remote policy").

:class:`RemotePolicy` speaks the server package's protocol (``stereopatch_policy_server.protocol``:
WebSocket + msgpack, hello with version and token) and offers what the project's runners ask of a
policy: ``infer(obs, noise=, steps=, history=) -> PolicyOutput`` (robot units, ``(chunk, A)`` or
``(B, chunk, A)``), ``chunk``, ``action_dim``, ``state_dim``, ``n_obs_steps`` (the spec's, for a
server offering ``history``, else 1: the chunk executor then keeps the last ``n_obs_steps - 1``
observations and every inference sends them as the request's ``history``), ``cfg`` (``head``, ``n_action_steps``, ``temporal_ensemble`` from the spec's extras),
``reset()``, ``sample_noise`` (a seed per call for policies that are ``seeded``); plus the
diagnostics calls ``capture``, ``saliency_maps``, ``profile_stages`` and ``features()`` for the
contract check.

Who may be reached (the robot bridge's rules): ``ws://HOST:PORT`` with nothing after the port but
an optional ``/`` and the query ``?token-file=PATH``; HOST a loopback address or ``localhost``
unless ``HOST:PORT`` is in ``allow`` (or ``$STEREOPATCH_POLICY_ALLOW``, comma-separated), and off
loopback a token is required (given, ``?token-file=``, ``$STEREOPATCH_POLICY_TOKEN``; on loopback
also the file the server wrote for its port).

A dropped connection fails the call in progress with one :class:`RemoteError` (``connection_lost``);
the next call connects again (a new hello; refused if the server now serves another policy).
Calls are serialised (one request at a time per connection, as the protocol says).

Observations map to the server's cameras by name: a camera named in the spec's
``extras["observation_keys"]`` (camera -> ``rgb`` / ``rgb_right`` / ``wrist``) goes there; else a
camera whose name contains ``wrist`` is the wrist view, one containing ``right`` the second stereo
image, and the remaining one the scene camera (``Observation.rgb``, with ``Observation.depth`` when
the spec says ``has_depth``).
"""

from __future__ import annotations

import ipaddress
import itertools
import os
import threading
import time
from types import SimpleNamespace
from typing import Any, Iterable, Sequence
from urllib.parse import parse_qs, urlsplit

import numpy as np

from stereopatch.core.types import Observation, PolicyOutput
from stereopatch.core.validation import DataError

from .features import Feature, PolicyFeatures

__all__ = ["RemotePolicy", "RemoteError", "parse_url", "ALLOW_ENV", "INSTALL_HINT"]

ALLOW_ENV = "STEREOPATCH_POLICY_ALLOW"
INSTALL_HINT = ("the policy server package is not installed in this environment: pip install -e "
                "packages/policy-server (scripts/setup.sh does it)")
OBS_KEYS = ("rgb", "rgb_right", "wrist")


class RemoteError(DataError):
    """A remote policy call failed: ``code`` (the protocol's error code, ``connection_lost``,
    ``timeout``, ``unreachable``, ``refused``, ``not_installed``), one line naming the server. A
    ``DataError`` (kind ``not_allowed`` for a refusal, else ``invalid``), so that the command lines
    print it as one line and the API maps it to a 4xx."""

    def __init__(self, url: str, code: str, message: str):
        self.url, self.code, self.detail = url, code, " ".join(str(message).split())
        super().__init__(f"policy server {url}: {code}: {self.detail}",
                         kind="not_allowed" if code in ("refused", "unauthorized") else "invalid")


def _protocol() -> Any:
    try:
        from stereopatch_policy_server import protocol
    except ImportError:
        raise RemoteError("(none)", "not_installed", INSTALL_HINT) from None
    return protocol


def _loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _canon(host: str) -> str:
    h = host.strip().strip("[]").lower()
    try:
        return str(ipaddress.ip_address(h))
    except ValueError:
        return h


def parse_url(spec: str, allow: Iterable[str] = ()) -> tuple[str, str | None]:
    """``(ws://HOST:PORT, token file or None)`` of a ``--policy ws://...`` value; ValueError saying what
    is wrong (the form, a host not allowed). Nothing is resolved or connected."""
    form = "expected ws://HOST:PORT[?token-file=PATH] (or wss://)"
    try:
        u = urlsplit(spec.strip())
        port = u.port
    except ValueError as e:
        raise ValueError(f"policy {spec!r}: {e}; {form}") from None
    if u.scheme not in ("ws", "wss") or not u.hostname or port is None:
        raise ValueError(f"policy {spec!r}: {form}")
    if u.username or u.password or u.path not in ("", "/") or u.fragment:
        raise ValueError(f"policy {spec!r}: nothing but an optional '/' and ?token-file= may follow the port; {form}")
    q = parse_qs(u.query, keep_blank_values=True, strict_parsing=False) if u.query else {}
    unknown = sorted(set(q) - {"token-file"})
    if unknown or any(len(v) != 1 for v in q.values()):
        raise ValueError(f"policy {spec!r}: unknown query {', '.join(unknown) or 'repeated token-file'}; {form}")
    token_file = q["token-file"][0] if "token-file" in q else None
    if token_file == "":
        raise ValueError(f"policy {spec!r}: ?token-file= names no file")
    host = _canon(u.hostname)
    allowed = {_canon_pair(a) for a in [*allow, *filter(None, os.environ.get(ALLOW_ENV, "").split(","))]}
    if allowed:
        if (host, port) not in allowed:
            raise ValueError(f"policy {spec!r}: {host}:{port} is not in the allowed policy servers "
                             f"({', '.join(f'{h}:{p}' for h, p in sorted(allowed))})")
    elif not _loopback(host):
        raise ValueError(f"policy {spec!r}: only loopback policy servers are allowed unless HOST:PORT is listed "
                         f"(allow=... or ${ALLOW_ENV})")
    bracket = f"[{host}]" if ":" in host else host
    return f"{u.scheme}://{bracket}:{port}", token_file


def _canon_pair(text: str) -> tuple[str, int]:
    host, sep, port = text.strip().rpartition(":")
    if not sep or not port.isdigit():
        raise ValueError(f"allowed policy server {text!r}: expected HOST:PORT")
    return _canon(host), int(port)


class RemotePolicy:
    """A policy served by ``stereopatch_policy_server`` (see the module docstring).

    ``spec``: ``ws://HOST:PORT[?token-file=PATH]``; ``token``: the token itself; ``allow``:
    ``HOST:PORT`` pairs besides loopback; ``timeout_s``: the longest wait for one reply."""

    def __init__(self, spec: str, token: str | None = None, *, allow: Iterable[str] = (), timeout_s: float = 120.0,
                 open_timeout_s: float = 5.0, client: str = "stereopatch", device: Any = None, **_: Any):
        self.P = _protocol()
        from stereopatch_policy_server.token import client_token

        try:
            self.url, token_file = parse_url(spec, allow)
        except ValueError as e:
            raise RemoteError(spec, "refused", str(e)) from None
        try:
            self._token = client_token(self.url, token, token_file)
        except ValueError as e:
            raise RemoteError(self.url, "refused", str(e)) from None
        host = urlsplit(self.url).hostname or ""
        if not _loopback(_canon(host)) and not self._token:
            raise RemoteError(self.url, "refused", "a token is required off loopback (token=, ?token-file=PATH or "
                                                   "$STEREOPATCH_POLICY_TOKEN)")
        self.timeout_s, self.open_timeout_s, self.client = float(timeout_s), float(open_timeout_s), client
        self._lock = threading.RLock()
        self._ids = itertools.count(1)
        self._ws: Any = None
        self.hello: dict[str, Any] = {}
        self.reconnects = 0
        self.in_flight: str | None = None  # the request type awaiting its reply, if any
        self._connect()
        self.name = str(self.hello.get("policy") or "remote")

    # -- connection --------------------------------------------------------------------------------
    def _connect(self) -> None:
        from websockets.sync.client import connect

        P = self.P
        try:
            ws = connect(self.url, compression=None, max_size=P.DEFAULT_MAX_REPLY_BYTES * P.HARD_LIMIT_FACTOR,
                         open_timeout=self.open_timeout_s, close_timeout=1.0, ping_interval=None, proxy=None,
                         user_agent_header=None)
        except Exception as e:  # refused, timed out, not WebSocket: all read alike
            raise RemoteError(self.url, "unreachable", f"cannot connect ({type(e).__name__}: {e})") from None
        try:
            ws.send(P.pack(P.hello(self._token, self.client)))
            reply = P.check_reply(P.unpack(ws.recv(timeout=self.open_timeout_s + 5), P.DEFAULT_MAX_REPLY_BYTES), "hello")
        except P.ProtocolError as e:
            ws.close()
            raise RemoteError(self.url, e.code, e.message) from None
        except TimeoutError:
            ws.close()
            raise RemoteError(self.url, "timeout", "no hello from the server") from None
        except Exception as e:
            ws.close()
            raise RemoteError(self.url, "unreachable", f"closed during the handshake ({type(e).__name__}: {e})") from None
        old = self.hello
        if old and (old.get("policy") != reply.get("policy") or old.get("spec") != reply.get("spec")):
            ws.close()
            raise RemoteError(self.url, "refused", f"the server now serves policy {reply.get('policy')!r} with another "
                                                   f"spec than {old.get('policy')!r}; open it again")
        self._ws, self.hello = ws, reply
        self.limits = reply["limits"]

    @property
    def connected(self) -> bool:
        return self._ws is not None

    def _drop(self) -> None:
        ws, self._ws = self._ws, None
        if ws is not None:
            try:
                ws.close()
            except Exception:  # noqa: BLE001 - a connection already broken: dropping it is all that is left
                pass

    def call(self, msg: dict[str, Any], request_type: str, timeout_s: float | None = None) -> dict[str, Any]:
        """Send one request and return its checked reply; :class:`RemoteError` on any failure."""
        from websockets.exceptions import ConnectionClosed

        P = self.P
        with self._lock:
            if self._ws is None:
                self.reconnects += 1
                self._connect()
            id_ = int(msg["id"]) if "id" in msg else None
            try:
                data = P.pack(msg)
            except P.ProtocolError as e:
                raise RemoteError(self.url, e.code, e.message) from None
            try:
                self.in_flight = request_type
                self._ws.send(data)
                raw = self._ws.recv(timeout=self.timeout_s if timeout_s is None else timeout_s)
            except TimeoutError:
                self._drop()  # a late reply would answer the next request
                raise RemoteError(self.url, "timeout", f"no reply to {request_type} within "
                                                       f"{self.timeout_s if timeout_s is None else timeout_s:g} s") from None
            except (ConnectionClosed, OSError, RuntimeError) as e:
                self._drop()
                raise RemoteError(self.url, "connection_lost", f"the server went away during {request_type} "
                                  f"({type(e).__name__}); the next call reconnects") from None
            finally:
                self.in_flight = None
            try:
                return P.check_reply(P.unpack(raw, P.DEFAULT_MAX_REPLY_BYTES * P.HARD_LIMIT_FACTOR), request_type, id_)
            except P.ProtocolError as e:
                if e.fatal:
                    self._drop()
                raise RemoteError(self.url, e.code, e.message) from None

    def close(self) -> None:
        with self._lock:
            ws = self._ws
            if ws is not None:
                try:
                    ws.send(self.P.pack(self.P.bye()))
                except Exception:  # noqa: BLE001 - the goodbye is a courtesy: a server gone already needs none
                    pass
            self._drop()

    def __enter__(self) -> "RemotePolicy":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self._drop()
        except Exception:  # noqa: BLE001 - at interpreter exit the connection's modules may be gone already
            pass

    # -- what the server declared ------------------------------------------------------------------
    @property
    def spec(self) -> dict[str, Any]:
        return self.hello["spec"]

    @property
    def capabilities(self) -> frozenset[str]:
        return frozenset(self.hello.get("capabilities") or ())

    @property
    def token_layout(self) -> dict[str, Any] | None:
        return self.hello.get("token_layout")

    @property
    def chunk(self) -> int:
        return int(self.spec["chunk"])

    @property
    def action_dim(self) -> int:
        return int(self.spec["action_dim"])

    @property
    def state_dim(self) -> int:
        return int(self.spec["state_dim"])

    @property
    def n_obs_steps(self) -> int:
        """The steps the policy conditions on (spec extras ``n_obs_steps``) when the server offers
        ``history``, else 1. The server keeps no history: the caller sends it (``infer(history=)``)."""
        n = (self.spec.get("extras") or {}).get("n_obs_steps")
        ok = "history" in self.capabilities and isinstance(n, int) and not isinstance(n, bool) and n >= 1
        return min(int(n), self.P.MAX_HISTORY + 1) if ok else 1

    @property
    def cfg(self) -> SimpleNamespace:
        """What the chunk executors read of a config: ``head``, ``n_action_steps``, ``temporal_ensemble``."""
        ex = self.spec.get("extras") or {}
        n = ex.get("n_action_steps")
        te = ex.get("temporal_ensemble")
        return SimpleNamespace(name=self.name, head=str(ex.get("head") or "remote"),
                               n_action_steps=int(n) if isinstance(n, int) and 1 <= n <= self.chunk else self.chunk,
                               temporal_ensemble=float(te) if isinstance(te, (int, float)) else None)

    def camera_keys(self) -> dict[str, str]:
        """Server camera name -> Observation field (``rgb``, ``rgb_right``, ``wrist``)."""
        cams = [c["name"] for c in self.spec["cameras"]]
        given = (self.spec.get("extras") or {}).get("observation_keys") or {}
        out: dict[str, str] = {}
        for c in cams:
            if given.get(c) in OBS_KEYS:
                out[c] = given[c]
            elif "wrist" in c.lower():
                out[c] = "wrist"
            elif "right" in c.lower():
                out[c] = "rgb_right"
        rest = [c for c in cams if c not in out]
        if len(rest) > 1 or len(set(out.values())) != len(out):
            raise RemoteError(self.url, "malformed", f"cannot tell which camera of {cams} is the scene camera; the server "
                                                     f"should name them in spec.extras.observation_keys")
        if rest:
            out[rest[0]] = "rgb"
        return out

    def features(self) -> PolicyFeatures:
        """The contract check's view of the server's spec."""
        spec = self.spec
        keys = self.camera_keys()
        ins: list[Feature] = []
        for c in spec["cameras"]:
            k = keys[c["name"]]
            ins.append(Feature(k, tuple(c["image_shape"]), "uint8", camera=c["name"]))
            if c.get("has_depth") and k == "rgb":
                ins.append(Feature("depth", tuple(c["image_shape"][:2]), "float32", units="m", camera=c["name"]))
        ins.append(Feature("state", (self.state_dim,), "float32", names=_names(spec.get("state_names")),
                           units=spec.get("state_units")))
        outs = [Feature("action", (self.action_dim,), "float32", names=_names(spec.get("action_names")),
                        units=spec.get("action_units"))]
        norm = spec.get("normalization")
        mode = None
        if isinstance(norm, dict):
            mode = norm.get("mode") if isinstance(norm.get("mode"), str) else None
            norm = {k: v for k, v in norm.items() if isinstance(v, dict)}
        return PolicyFeatures(name=self.name, inputs=tuple(ins), outputs=tuple(outs), chunk=self.chunk,
                              stats=norm if isinstance(norm, dict) else None, stats_mode=mode,
                              extras={"url": self.url, "capabilities": sorted(self.capabilities)})

    # -- requests ------------------------------------------------------------------------------------
    def encode(self, obs: Observation) -> dict[str, Any]:
        """One Observation as the protocol's observation map (cameras by :meth:`camera_keys`)."""
        keys = self.camera_keys()
        images, depth = {}, {}
        for c in self.spec["cameras"]:
            k = keys[c["name"]]
            im = getattr(obs, k, None)
            if im is None:
                raise ValueError(f"the policy reads camera {c['name']!r} ({k}) but the observation has no {k}")
            images[c["name"]] = np.ascontiguousarray(im, dtype=np.uint8)
            if c.get("has_depth") and k == "rgb":
                depth[c["name"]] = np.ascontiguousarray(obs.depth, dtype=np.float32)
        return self.P.observation(images, np.asarray(obs.state, np.float32), depth or None)

    def _seed(self, noise: Any) -> int | None:
        if noise is None or "seeded" not in self.capabilities:
            return None
        a = np.asarray(noise).reshape(-1)
        return int(a[0]) % (2 ** 63) if a.size else None

    def sample_noise(self, batch_size: int, seed: int | None = None, generator: Any = None,
                     steps: int | None = None) -> np.ndarray | None:
        """For a ``seeded`` server: ``(batch_size,)`` int64 seeds (the first is sent with the request),
        drawn from ``generator`` (a torch Generator) or ``seed``; None for a deterministic policy."""
        if "seeded" not in self.capabilities:
            return None
        if generator is not None:
            import torch

            s = int(torch.randint(0, 2 ** 62, (1,), generator=generator).item())
        else:
            s = 0 if seed is None else int(seed)
        return np.full((int(batch_size),), s, np.int64)

    def _history(self, history: Sequence[Observation] | None) -> list[dict[str, Any]] | None:
        """One observation's earlier observations (oldest first), the last ``n_obs_steps - 1``, encoded;
        None when the policy reads none."""
        n = self.n_obs_steps
        if history is None or n <= 1:
            return None
        return [self.encode(h) for h in list(history)[-(n - 1):]]

    def infer_batch(self, observations: Sequence[Observation], seed: int | None = None,
                    history: Sequence[Sequence[Observation]] | None = None) -> tuple[np.ndarray, np.ndarray | None, float]:
        """``(actions (B, chunk, A) robot units, normalised or None, server ms)``, split by the server's ``max_batch``.
        ``history``: per observation, the earlier observations of its rollout (oldest first)."""
        obs = list(observations)
        if not obs:
            raise ValueError("infer_batch needs at least one observation")
        if history is not None and len(history) != len(obs):
            raise ValueError(f"history holds {len(history)} lists for {len(obs)} observations")
        enc = [self.encode(o) for o in obs]
        hist = None if history is None or self.n_obs_steps <= 1 else [self._history(h) for h in history]
        mb = int(self.limits.max_batch)
        parts, server_ms = [], 0.0
        for s in range(0, len(enc), mb):
            r = self.call(self.P.infer(next(self._ids), enc[s:s + mb], seed, None if hist is None else hist[s:s + mb]),
                          "infer")
            parts.append((r["actions"], r.get("actions_normalized")))
            server_ms += float(r.get("server_ms") or 0.0)
        A = np.concatenate([p[0] for p in parts])
        An = None if any(p[1] is None for p in parts) else np.concatenate([p[1] for p in parts])
        return A, An, server_ms

    def infer(self, obs: Any, *, capture: bool = False, noise: Any = None, steps: int | None = None,
              history: Any = None) -> PolicyOutput:
        """As ``Policy.infer``: one Observation -> ``actions (chunk, A)``; a list -> ``(B, chunk, A)``;
        robot units; ``timing`` holds ``total``, ``server`` and ``network`` ms. ``history``: the earlier
        steps, oldest first, each one Observation or a batch (a list) as the chunk executor passes them;
        sent to a server offering ``history``. ``capture`` is not offered remotely (see :meth:`capture`)."""
        if capture:
            raise ValueError("a remote policy captures attention through capture(), not infer(capture=True)")
        t0 = time.perf_counter()
        single = isinstance(obs, Observation)
        batch = [obs] if single else list(obs)
        per_obs = None
        if history is not None and self.n_obs_steps > 1:
            past = [[h] if isinstance(h, Observation) else list(h) for h in history]
            if any(len(h) != len(batch) for h in past):
                raise ValueError(f"every history step must hold {len(batch)} observations (this call's batch); "
                                 f"call reset() between episodes or batch sizes")
            per_obs = [[h[i] for h in past] for i in range(len(batch))]
        A, An, server_ms = self.infer_batch(batch, self._seed(noise), per_obs)
        total = (time.perf_counter() - t0) * 1e3
        if single:
            A, An = A[0], None if An is None else An[0]
        return PolicyOutput(actions=A, timing={"total": total, "server": server_ms, "network": max(total - server_ms, 0.0)},
                            actions_normalized=An)

    def reset(self) -> None:
        """Clear the server-side queue / history (when the server offers ``reset``)."""
        if "reset" in self.capabilities:
            self.call(self.P.reset(next(self._ids)), "reset")

    def capture(self, obs: Observation, seed: int | None = None, history: Sequence[Observation] | None = None
                ) -> dict[str, Any]:
        """Attention capture of one frame: ``token_layout``, ``layers`` (name, kind, weights (heads, Q, K)),
        ``actions`` (1, chunk, A). ``history``: the frames before it (oldest first; else the frame is
        repeated for a policy that reads earlier steps); no rollout's history is touched."""
        self._need("attention", "capture")
        return self.call(self.P.capture(next(self._ids), self.encode(obs), seed, self._history(history)), "capture")

    def saliency_maps(self, obs: Observation, seed: int | None = None, units: str = "normalized",
                      history: Sequence[Observation] | None = None) -> dict[str, Any]:
        """Input saliency of one frame: gradients per camera image and depth map (see the protocol);
        ``history`` as for :meth:`capture`."""
        self._need("saliency", "saliency")
        return self.call(self.P.saliency(next(self._ids), self.encode(obs), seed, units, self._history(history)),
                         "saliency")

    def profile_stages(self, obs: Observation, repeats: int = 5) -> dict[str, Any]:
        """Per-stage latency measured by the server (median over ``repeats``)."""
        self._need("profile", "profile")
        return self.call(self.P.profile(next(self._ids), self.encode(obs), int(repeats)), "profile")

    def _need(self, cap: str, what: str) -> None:
        if cap not in self.capabilities:
            raise RemoteError(self.url, "capability_missing", f"policy {self.name!r} lacks {cap!r}, which {what} needs "
                                                              f"(it offers: {', '.join(sorted(self.capabilities)) or 'infer only'})")


def _names(v: Any) -> tuple[str, ...] | None:
    return None if not v else tuple(str(x) for x in v)
