"""Serve a :class:`~stereopatch_policy_server.adapter.PolicyAdapter` over the protocol (``protocol.py``).

``serve(adapter)`` starts a :class:`PolicyServer` on a background thread (an asyncio event loop
running ``websockets``) and returns it; ``close()`` stops it. The rules (docs/policies.md,
"Protocol"):

- **who may connect**: the WebSocket upgrade is checked before any frame, with the robot bridge's
  rules: ``Host`` an IP address, ``localhost``, the bind name or a name of ``allow_hosts`` (DNS
  rebinding; else HTTP 400); ``Origin`` absent (programs), the server's own, or one of
  ``allow_origins`` (else HTTP 403; ``Origin: null`` too); a repeated ``Host`` or ``Origin`` is
  refused. Then ``hello`` must carry the token (compared in constant time). Binding anything but
  loopback without a token is refused.
- **nothing drops the server**: a message above ``max_message_bytes`` is answered ``too_large``
  before it is decoded (above 4x that, the WebSocket layer closes that connection, 1009); garbage
  is ``malformed``, an unknown type ``unknown_type``; the connection stays open. An adapter that
  raises gives ``policy_error``, non-finite actions ``nan_output``.
- **inference off the event loop**: requests run in one worker thread, one at a time (over all
  connections), so the loop keeps answering WebSocket pings during a long inference; a connection
  reads its next request only after answering the last.
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import itertools
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Iterable
from urllib.parse import urlsplit

import numpy as np

from . import __version__
from . import protocol as P
from .adapter import AdapterError, PolicyAdapter
from .token import check_token_text, is_loopback

log = logging.getLogger("stereopatch_policy_server")


# ----------------------------------------------------------------------------------------------
# who may connect (the robot bridge's Host / Origin rules)


def _split_host(value: str) -> tuple[str, int | None]:
    v = value.strip()
    if v.startswith("["):
        end = v.find("]")
        if end < 0:
            raise ValueError(f"malformed host {value!r}")
        host, rest = v[1:end], v[end + 1:]
        if rest and not rest.startswith(":"):
            raise ValueError(f"malformed host {value!r}")
        port_s = rest[1:]
    elif v.count(":") > 1:
        raise ValueError(f"malformed host {value!r} (an IPv6 address needs brackets)")
    else:
        host, _, port_s = v.partition(":")
    if port_s and (not port_s.isdigit() or not 0 < int(port_s) < 65536):
        raise ValueError(f"malformed port in host {value!r}")
    host = host.lower().rstrip(".")
    if not host or any(c in host for c in "/\\@ ?#,"):
        raise ValueError(f"malformed host {value!r}")
    return host, int(port_s) if port_s else None


def _is_ip(h: str) -> bool:
    try:
        ipaddress.ip_address(h)
        return True
    except ValueError:
        return False


def upgrade_problem(headers: Iterable[tuple[str, str]], allowed_hosts: frozenset[str],
                    allowed_origins: frozenset[str]) -> tuple[int, str] | None:
    """``(HTTP status, reason)`` when a WebSocket upgrade with these headers must be refused."""
    seen: dict[str, list[str]] = {}
    for k, v in headers:
        seen.setdefault(k.lower(), []).append(v)
    for k in ("host", "origin"):
        if len(seen.get(k, [])) > 1:
            return 400, f"repeated {k.title()} header"
    host = (seen.get("host") or [None])[0]
    h_host = h_port = None
    if host is not None:
        try:
            h_host, h_port = _split_host(host)
        except ValueError as e:
            return 400, f"bad Host header: {e}"
        if not _is_ip(h_host) and h_host not in allowed_hosts:
            return 400, (f"Host {host!r} is not served here (protection against DNS rebinding); use an IP address "
                         f"or start the server with --allow-host {h_host}")
    origin = (seen.get("origin") or [None])[0]
    if origin is None:
        return None
    o = origin.strip()
    if o.lower() == "null":
        return 403, "connections from pages without an origin (sandboxed frames, local files) are refused"
    if o.rstrip("/").lower() in allowed_origins:
        return None
    u = urlsplit(o)
    try:
        o_host, o_port = u.hostname, u.port
    except ValueError:
        return 403, f"malformed Origin {origin!r}"
    if u.scheme not in ("http", "https") or not o_host:
        return 403, f"malformed Origin {origin!r}"
    default = 443 if u.scheme == "https" else 80
    if h_host is not None and o_host.lower().rstrip(".") == h_host and (o_port or default) == (h_port or default):
        return None
    return 403, f"cross-origin connection from {origin} refused (start the server with --allow-origin {o} to allow it)"


# ----------------------------------------------------------------------------------------------
# server


class PolicyServer:
    """Serve ``adapter`` on ``host:port`` (``port=0``: a free port). ``token``: clients must present
    it in ``hello`` (required unless ``host`` is loopback). ``start()`` runs it on a background
    thread; ``close()`` closes every connection (1001) and the adapter."""

    def __init__(self, adapter: PolicyAdapter, *, host: str = "127.0.0.1", port: int = 0, token: str | None = None,
                 allow_hosts: Iterable[str] = (), allow_origins: Iterable[str] = (), limits: P.Limits | None = None,
                 hello_timeout_s: float = P.HELLO_TIMEOUT_S, ping_interval_s: float | None = 20.0):
        if not is_loopback(host) and not token:
            raise ValueError(f"policy server: binding {host!r} (not loopback) requires a token")
        if token is not None:
            check_token_text(token)
        if not isinstance(port, int) or not 0 <= port <= 65535:
            raise ValueError(f"policy server: port must be in 0..65535, got {port!r}")
        self.adapter, self.host, self.requested_port, self.token = adapter, host, int(port), token
        self.limits = limits or P.Limits()
        self.hello_timeout_s, self.ping_interval_s = float(hello_timeout_s), ping_interval_s
        names = {"localhost"}
        for h in [host, *allow_hosts]:
            h = h.strip().lower().rstrip(".")
            if h and not _is_ip(h):
                names.add(h)
        self.allowed_hosts = frozenset(names)
        self.allowed_origins = frozenset(o.strip().rstrip("/").lower() for o in allow_origins if o.strip())
        self.name = str(getattr(adapter, "name", type(adapter).__name__))
        caps = set(getattr(adapter, "capabilities", ()) or ())
        unknown = caps - set(P.CAPABILITIES)
        if unknown:
            raise ValueError(f"policy server: unknown capabilities {sorted(unknown)} (known: {', '.join(P.CAPABILITIES)})")
        self.capabilities = sorted(caps)
        self.spec = P.check_spec(adapter.spec())
        layout = adapter.token_layout()
        self.layout = None if layout is None else P.check_token_layout(layout)
        self._sessions = itertools.count(1)
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy-infer")
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Future | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._port: int | None = None
        self._closed = False
        self.served = 0  # requests answered (errors included)
        self.rejected = 0  # upgrades refused, fatal hello errors

    # -- lifecycle --------------------------------------------------------------------------------
    def start(self) -> "PolicyServer":
        self._thread = threading.Thread(target=self._run, name="policy-server", daemon=True)
        self._thread.start()
        self._ready.wait(30)
        if self._error is not None:
            raise self._error
        if self._port is None:
            raise RuntimeError("policy server: did not start within 30 s")
        return self

    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as e:  # reported to start(); a running server logs it
            self._error = e
            if self._port is not None:
                log.error("policy server stopped: %s", e)
        finally:
            self._ready.set()

    async def _main(self) -> None:
        from websockets.asyncio.server import serve as ws_serve

        self._loop = asyncio.get_running_loop()
        self._stop = self._loop.create_future()
        async with ws_serve(self._handle, self.host, self.requested_port, compression=None,
                            max_size=self.limits.max_message_bytes * P.HARD_LIMIT_FACTOR, max_queue=4,
                            ping_interval=self.ping_interval_s, ping_timeout=self.ping_interval_s,
                            open_timeout=self.hello_timeout_s, close_timeout=2.0, server_header=None,
                            process_request=self._check_upgrade) as server:
            self._port = int(next(iter(server.sockets)).getsockname()[1])
            self._ready.set()
            await self._stop

    @property
    def port(self) -> int:
        assert self._port is not None, "the server is not started"
        return self._port

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(lambda: self._stop.done() or self._stop.set_result(None))
        if self._thread is not None:
            self._thread.join(10)
        self._executor.shutdown(wait=True, cancel_futures=True)
        try:
            self.adapter.close()
        except Exception as e:  # closing must not fail the shutdown
            log.warning("policy server: adapter.close() failed: %s", e)

    def serve_forever(self) -> None:
        """Block until ``close()`` (or KeyboardInterrupt, which closes)."""
        try:
            while self._thread is not None and self._thread.is_alive():
                self._thread.join(0.2)
        finally:
            self.close()

    def __enter__(self) -> "PolicyServer":
        return self.start() if self._thread is None else self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- connections ------------------------------------------------------------------------------
    def _check_upgrade(self, connection: Any, request: Any) -> Any:
        problem = upgrade_problem(request.headers.raw_items(), self.allowed_hosts, self.allowed_origins)
        if problem is None:
            return None
        self.rejected += 1
        log.warning("policy server: refusing a connection: %s", problem[1])
        return connection.respond(problem[0], f"policy server: {problem[1]}\n")

    async def _send(self, ws: Any, msg: dict[str, Any]) -> None:
        try:
            data = P.pack(msg)
        except P.ProtocolError as e:  # the adapter returned something that cannot travel
            data = P.pack(P.error("policy_error", e.message, msg.get("id")))
        if len(data) > self.limits.max_reply_bytes:
            data = P.pack(P.error("too_large", f"the reply of {len(data)} bytes exceeds max_reply_bytes "
                                               f"{self.limits.max_reply_bytes}", msg.get("id")))
        await ws.send(data)

    async def _fatal(self, ws: Any, e: P.ProtocolError) -> None:
        self.rejected += 1
        try:
            await ws.send(P.pack(e.to_message()))
            await ws.close(P.CLOSE_FOR.get(e.code, P.CLOSE_POLICY), e.message[:120])
        except Exception as ex:  # the client left before hearing why
            log.debug("policy server: fatal error not delivered: %s", ex)

    async def _handle(self, ws: Any) -> None:
        try:
            raw = await asyncio.wait_for(ws.recv(), self.hello_timeout_s)
        except asyncio.TimeoutError:
            await self._fatal(ws, P.ProtocolError("unauthorized", f"no hello within {self.hello_timeout_s:g} s"))
            return
        except Exception:  # closed before hello
            return
        try:
            hello = P.check_hello(P.unpack(raw, self.limits.max_message_bytes))
            if self.token is not None and not hmac.compare_digest(self.token.encode(),
                                                                   str(hello.get("token") or "").encode()):
                raise P.ProtocolError("unauthorized", "missing or wrong token (pass the server's token or token file)")
        except P.ProtocolError as e:
            if e.code not in P.FATAL_CODES:
                e = P.ProtocolError("unauthorized", f"the first message must be a valid hello ({e.message})")
            await self._fatal(ws, e)
            return
        session = next(self._sessions)
        await self._send(ws, P.server_hello(self.name, session, self.capabilities, self.spec, self.layout,
                                            self.limits, __version__))
        loop = asyncio.get_running_loop()
        try:
            async for raw in ws:
                try:
                    req = P.check_request(P.unpack(raw, self.limits.max_message_bytes), self.spec, self.limits,
                                          self.capabilities)
                except P.ProtocolError as e:
                    self.served += 1
                    await self._send(ws, e.to_message())
                    continue
                if req["type"] == "bye":
                    await ws.close(P.CLOSE_NORMAL, "bye")
                    return
                reply = await loop.run_in_executor(self._executor, self._serve, req)
                self.served += 1
                await self._send(ws, reply)
        except Exception as e:  # the connection went away (ConnectionClosed) or the server is closing
            log.debug("policy server: session %d ended: %s", session, e)

    # -- requests (on the worker thread) ------------------------------------------------------------
    def _serve(self, req: dict[str, Any]) -> dict[str, Any]:
        t0 = time.perf_counter()
        try:
            return getattr(self, f"_do_{req['type']}")(req, t0)
        except P.ProtocolError as e:
            e.id = req["id"]
            return e.to_message()
        except NotImplementedError:
            return P.error("capability_missing", f"this policy does not implement {req['type']}", req["id"])
        except AdapterError as e:
            return P.error("policy_error", str(e) or type(e).__name__, req["id"])
        except Exception as e:  # the adapter failed: one line to the client, the server keeps serving
            log.exception("policy server: %s failed", req["type"])
            return P.error("policy_error", f"{req['type']} failed: {type(e).__name__}: {e}", req["id"])

    @staticmethod
    def _ms(t0: float) -> float:
        return (time.perf_counter() - t0) * 1e3

    def _actions(self, out: Any, batch: int) -> tuple[np.ndarray, np.ndarray | None]:
        if not isinstance(out, tuple) or len(out) != 2:
            raise P.ProtocolError("policy_error", "infer_batch must return (actions, normalised actions or None)")
        a = P.check_actions(out[0], batch, self.spec)
        an = None if out[1] is None else P.check_actions(out[1], batch, self.spec, "normalised actions")
        if an is not None and an.shape != a.shape:
            raise P.ProtocolError("policy_error", f"normalised actions {list(an.shape)} differ from actions {list(a.shape)}")
        return a, an

    def _history_kw(self, history: Any) -> dict[str, Any]:
        """``history=`` for an adapter that reads one (capability ``history``); other adapters are
        called as before (the protocol says a policy without it ignores the history)."""
        return {"history": history} if history is not None and "history" in self.capabilities else {}

    def _do_infer(self, req: dict[str, Any], t0: float) -> dict[str, Any]:
        obs, seed, hist = req["observations"], req["seed"], req.get("history")
        if "batched" in self.capabilities or len(obs) == 1:
            a, an = self._actions(self.adapter.infer_batch(obs, seed, **self._history_kw(hist)), len(obs))
        else:  # the server loops: one observation per call
            parts = [self._actions(self.adapter.infer_batch([o], seed, **self._history_kw(
                None if hist is None else [hist[i]])), 1) for i, o in enumerate(obs)]
            a = np.concatenate([p[0] for p in parts])
            an = None if any(p[1] is None for p in parts) else np.concatenate([p[1] for p in parts])
        return P.infer_result(req["id"], a, an, self._ms(t0))

    def _do_capture(self, req: dict[str, Any], t0: float) -> dict[str, Any]:
        out = self.adapter.capture(req["observation"], req["seed"], **self._history_kw(req.get("history")))
        layout = P.check_token_layout(out.get("token_layout") or self.layout)
        layers = P.check_layers(out.get("layers"), layout)
        a, an = self._actions((out.get("actions"), out.get("actions_normalized")), 1)
        return P.capture_result(req["id"], layout, layers, a, an, self._ms(t0))

    def _do_saliency(self, req: dict[str, Any], t0: float) -> dict[str, Any]:
        obs = req["observation"]
        out = self.adapter.saliency(obs, req["seed"], req["units"], **self._history_kw(req.get("history")))
        images, depth = out.get("images") or {}, out.get("depth") or {}
        for cam, g in images.items():
            g = np.asarray(g)
            if cam not in obs["images"] or g.shape != obs["images"][cam].shape:
                raise P.ProtocolError("policy_error", f"saliency of image {cam!r} has shape {list(g.shape)}, "
                                                      f"expected the image's shape")
        for cam, g in depth.items():
            if cam not in obs["images"] or np.asarray(g).shape != obs["images"][cam].shape[:2]:
                raise P.ProtocolError("policy_error", f"saliency of depth {cam!r} must be (H, W) of its image")
        for v in [*images.values(), *depth.values()] + ([out["state"]] if out.get("state") is not None else []):
            if not np.isfinite(np.asarray(v, np.float64)).all():
                raise P.ProtocolError("nan_output", "the policy returned non-finite saliency gradients")
        a, an = self._actions((out.get("actions"), out.get("actions_normalized")), 1)
        return P.saliency_result(req["id"], images, depth, out.get("state"), float(out.get("objective", 0.0)), a, an,
                                 req["seed"], self._ms(t0))

    def _do_profile(self, req: dict[str, Any], t0: float) -> dict[str, Any]:
        stages = self.adapter.profile(req["observation"], req["repeats"])
        if not isinstance(stages, list) or not all(isinstance(s, dict) and "name" in s and "ms" in s for s in stages):
            raise P.ProtocolError("policy_error", "profile must return a list of {name, ms}")
        return P.profile_result(req["id"], stages, req["repeats"], self._ms(t0))

    def _do_reset(self, req: dict[str, Any], t0: float) -> dict[str, Any]:
        self.adapter.reset()
        return P.reset_result(req["id"])


def serve(adapter: PolicyAdapter, host: str = "127.0.0.1", port: int = 0, token: str | None = None, *,
          allow_hosts: Iterable[str] = (), allow_origins: Iterable[str] = (), limits: P.Limits | None = None,
          **kw: Any) -> PolicyServer:
    """Start serving ``adapter`` (on a background thread) and return the running :class:`PolicyServer`."""
    return PolicyServer(adapter, host=host, port=port, token=token, allow_hosts=allow_hosts,
                        allow_origins=allow_origins, limits=limits, **kw).start()
