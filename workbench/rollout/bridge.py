"""Robot bridge: a WebSocket protocol between the rollout runner and a robot driver.

``BridgeServer(driver)`` serves a :class:`~workbench.rollout.drivers.RobotDriver` (the built-in
simulator through ``workbench bridge --driver sim:TASK``, a real robot, a foreign simulator);
``BridgeEnv(url, token)`` is the client: it implements the Env protocol over the bridge, so the
runner drives an embedded simulator and a remote robot the same way. docs/rollout.md has the
protocol in full (message types, fields, encoding, handshake, errors, timers); in short:

- frames are binary WebSocket messages, one msgpack map each, numpy arrays as tagged maps
  (``codec.py``: explicit dtype/shape/bytes, a dtype whitelist, no pickle, no object dtypes);
- the client opens with ``hello`` (protocol version, token, role ``control`` or ``observe``); the
  server answers ``welcome`` (EnvSpec.to_dict, cameras with K and T, rate, timers, limits) or an
  ``error`` and closes. Tokens are compared in constant time; one ``control`` client at a time;
- requests carry an integer ``id`` that the reply repeats: ``reset`` / ``step`` / ``observe`` ->
  ``obs``, ``stop`` / ``estop`` -> ``stopped``, ``release`` -> ``released``, ``status`` ->
  ``status``; ``ping`` -> ``pong`` (heartbeats); ``bye`` ends the session; errors are ``error``
  frames with a ``code``; frames that cannot be decoded are answered ``bad_frame`` and end the
  connection (other clients are unaffected); nothing a client sends goes unanswered;
- **who may connect**: the WebSocket upgrade passes the HTTP server's rules
  (``workbench/access.py``): ``Host`` an IP address or an allowed name, ``Origin`` absent or the
  bridge's own, ``Origin: null`` and repeated ``Host``/``Origin`` headers refused (HTTP 400 / 403,
  before any frame), so no web page can drive the robot; then ``hello`` must carry the token
  (``workbench bridge`` requires one unless ``--no-token`` on loopback: ``bridge_token.py``);
- **a stop stops**: ``stop`` (control client) and ``estop`` (any client) are served at once on the
  reader thread, drop every request the controller still has queued (each answered with an
  ``error`` of code ``cancelled``), call ``driver.stop()`` and latch the robot: no ``step`` moves
  it until ``reset`` or ``release`` (an e-stop: until ``release`` with ``estop: true``). A command
  already inside the driver finishes (its reply says ``preempted``) and the robot is stopped again
  right after it; only then is ``stopped`` sent (naming that command in ``running``), so that
  after ``stopped`` nothing moves and no ``obs`` of an earlier request follows. Every other stop
  (dead-man, disconnect, a refused action, a driver error) does the same with its own latch;
- actions are checked in float64 before any cast: finite, shape ``(A,)``, inside the driver's
  declared ``action_low/high``; anything else is refused (``out_of_bounds`` / ``bad_request``)
  and stops the robot (``limits.py``; the limits are announced in ``welcome``);
- dead-man: while the robot is active (after ``reset``/``step``, until a stop) the server stops it
  when the controlling client has sent nothing for ``deadman_s``. A controlling client that
  disconnects gets the robot stopped at once.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any

from stereopatch.envs.base import EnvSpec, StepInfo
from stereopatch.core.types import Observation

from ..access import AccessPolicy, check_token_text, header_map
from ..netutil import is_loopback  # noqa: F401 - re-exported for callers
from .bridge_session import held_message, ClientSession, token_ok  # noqa: F401 - token_ok re-exported
from .codec import CodecError, encode_info, encode_observation, pack, unpack
from .limits import ActionLimits, ActionRefused
from .protocol import (CLOSE_BAD_DATA, CLOSE_GOING_AWAY, CLOSE_INTERNAL, CLOSE_NORMAL, CLOSE_POLICY,  # noqa: F401
                       CLOSE_PROTOCOL, CLOSE_TOO_BIG, CLOSE_TRY_LATER, CONTROL_TYPES, DEFAULT_CLIENT_MAX_FRAME_BYTES,
                       DEFAULT_DEADMAN_S, DEFAULT_MAX_FRAME_BYTES, DEFAULT_SETTLE_S, MAX_IN_FLIGHT, PROTOCOL_VERSION,
                       ROLES, log)


# ----------------------------------------------------------------------------------------------
# server


class BridgeServer:
    """Serve ``driver`` over the bridge protocol on ``host:port`` (``port=0``: any free port).

    Args:
        driver: a RobotDriver (see drivers.py).
        token: clients must present it in ``hello`` (8+ characters without spaces); required unless
            ``host`` is loopback (``workbench bridge`` generates one unless told ``--no-token``).
        allow_hosts: names besides IP addresses, ``localhost`` and ``host`` itself that the
            ``Host`` header may carry (DNS rebinding; the HTTP server's rule, ``access.py``).
        deadman_s: stop the robot when the controlling client is quiet this long.
        heartbeat_s: the heartbeat period clients are asked to keep (default ``deadman_s / 4``).
        max_frame_bytes: largest frame a client may send (bigger ones close that connection, 1009).
        max_clients: connections at once (control + observers).
        hello_timeout_s: a connection that has not said ``hello`` by then is closed.
        settle_timeout_s: how long a ``stop`` waits for the command already inside the driver to
            return before it answers (``stopped`` after it; past this an ``unsettled`` error).

    ``start()`` runs it on background threads; ``close()`` stops the robot and the server.
    ``stops`` lists every ``driver.stop()`` with its reason (``client``, ``estop``, ``deadman``,
    ``disconnect``, ``bad_action``, ``out_of_bounds``, ``driver_error``, ``internal``,
    ``preempted`` (again after a command that was running when a stop came), ``shutdown``).

    The robot's state is the server's, not a connection's: ``active`` (the dead-man is armed),
    the *latch* (why it was stopped; nothing moves while it is set: ``step`` answers ``held``; a
    ``reset`` or ``release`` clears it, except ``estop``, which only ``release`` with
    ``estop: true`` clears) and an *epoch* that every stop advances: a request queued before a
    stop belongs to an older epoch and is cancelled, never executed.
    """

    def __init__(self, driver: Any, *, host: str = "127.0.0.1", port: int = 0, token: str | None = None,
                 deadman_s: float = DEFAULT_DEADMAN_S, heartbeat_s: float | None = None,
                 max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES, max_clients: int = 8,
                 hello_timeout_s: float = 5.0, allow_hosts: tuple[str, ...] | list[str] = (),
                 settle_timeout_s: float = DEFAULT_SETTLE_S):
        if not is_loopback(host) and not token:
            raise ValueError(f"bridge: binding {host!r} (not loopback) requires a token")
        if token is not None:
            try:
                check_token_text(token)
            except ValueError as e:
                raise ValueError(f"bridge: {e}") from None
        if settle_timeout_s <= 0:
            raise ValueError(f"settle_timeout_s must be positive, got {settle_timeout_s}")
        if deadman_s <= 0:
            raise ValueError(f"deadman_s must be positive, got {deadman_s}")
        self.driver = driver
        self.host, self.requested_port, self.token = host, int(port), token
        self.deadman_s = float(deadman_s)
        self.heartbeat_s = float(heartbeat_s if heartbeat_s is not None else deadman_s / 4)
        self.max_frame_bytes = int(max_frame_bytes)
        self.max_clients = int(max_clients)
        self.hello_timeout_s = float(hello_timeout_s)
        self.settle_timeout_s = float(settle_timeout_s)
        # Host / Origin of the WebSocket upgrade: the HTTP server's rules (the token is hello's)
        self._access = AccessPolicy.for_server(None, host, allow_hosts)
        self.driver_name = str(getattr(driver, "name", type(driver).__name__))
        self.limits = ActionLimits(driver.spec)
        self._lock = threading.Lock()  # sessions / controller slot
        self._driver_lock = threading.Lock()  # reset / send_action / get_observation
        self._state_lock = threading.Lock()  # robot state: active, latch, epoch, steps
        self._active = False
        self._latch: str | None = None
        self._epoch = 0
        self._steps = 0
        self._sessions: set[ClientSession] = set()
        self._controller: ClientSession | None = None
        self._closed = threading.Event()
        self._server: Any = None
        self._threads: list[threading.Thread] = []
        self._t0 = time.monotonic()
        self.stops: deque[dict[str, Any]] = deque(maxlen=256)
        self.stop_count = 0
        self.cancelled = 0  # requests dropped by stops
        self.rejected = 0  # connections refused or closed for bad frames
        self.internal_errors = 0  # exceptions nobody anticipated (each answered and logged)

    # -- lifecycle --------------------------------------------------------------------------------
    def start(self) -> "BridgeServer":
        from websockets.sync.server import serve

        self._server = serve(self._handle, self.host, self.requested_port, compression=None,
                             max_size=self.max_frame_bytes, max_queue=4, open_timeout=self.hello_timeout_s,
                             close_timeout=1.0, ping_interval=None, server_header=None,
                             process_request=self._check_upgrade)
        for target, name in ((self._server.serve_forever, "bridge-serve"), (self._deadman, "bridge-deadman")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self

    @property
    def port(self) -> int:
        return int(self._server.socket.getsockname()[1])

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def close(self) -> None:
        """Stop the robot, close every connection (1001) and the listening socket."""
        if self._closed.is_set():
            return
        self._closed.set()
        self._preempt("shutdown", None)
        with self._lock:
            sessions = list(self._sessions)
        for s in sessions:
            try:
                s.ws.close(CLOSE_GOING_AWAY, "server shutting down")
            except Exception as e:  # the client went first: nothing left to close
                log.debug("bridge: closing a session at shutdown: %s", e)
        if self._server is not None:
            self._server.shutdown()
        for t in self._threads:
            t.join(timeout=2.0)

    def __enter__(self) -> "BridgeServer":
        return self.start() if self._server is None else self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def serve_forever(self) -> None:
        """Block until ``close()`` (or KeyboardInterrupt, which closes)."""
        try:
            while not self._closed.wait(0.2):
                pass
        finally:
            self.close()

    # -- stopping ---------------------------------------------------------------------------------
    def _stop_driver(self, reason: str, sess: ClientSession | None = None, **data: Any) -> dict[str, Any]:
        t0 = time.monotonic()
        err = None
        try:
            self.driver.stop()
        except Exception as e:  # a failing stop is logged loudly; nothing else can be done here
            err = f"{type(e).__name__}: {e}"
            log.error("driver.stop() failed (%s): %s", reason, err)
        rec = {"reason": reason, "time": time.time(), "t_server": t0 - self._t0,
               "stop_ms": (time.monotonic() - t0) * 1e3, "session": sess.id if sess else None, **data}
        if err:
            rec["error"] = err
        self.stops.append(rec)
        self.stop_count += 1
        return rec

    def _preempt(self, reason: str, sess: ClientSession | None, *, direct: bool = False, tell: bool = True,
                 **data: Any) -> tuple[dict[str, Any], list[Any], Any]:
        """Stop the robot for ``reason``: latch, new epoch, every queued request of the controller
        dropped, ``driver.stop()``; then (``tell``) each dropped request is answered ``cancelled``
        (see ``_tell_cancelled``). Returns the stop record, the dropped (kind, msg, epoch) and the
        request the controller's worker was serving at that instant (None if none)."""
        latch = "stop" if reason == "client" else reason
        with self._state_lock:
            self._epoch += 1
            self._active = False
            if self._latch != "estop":  # nothing weakens a latched e-stop
                self._latch = latch
            ctl = self._controller
            dropped, running = ctl.mailbox.drain() if ctl is not None else ([], None)
        rec = self._stop_driver(reason, sess, step=self._steps, cancelled=len(dropped), **data)
        self.cancelled += len(dropped)
        if tell:
            self._tell_cancelled(ctl, dropped, latch, direct)
        return rec, dropped, running

    def _tell_cancelled(self, ctl: ClientSession | None, dropped: list[Any], by: str, direct: bool) -> None:
        """Answer each dropped request ``cancelled``. ``direct``: the caller runs on ``ctl``'s own
        connection and sends them itself; otherwise they go through its mailbox (a thread never
        blocks on another client's socket)."""
        if ctl is None:
            return
        for _kind, msg, _epoch in dropped:
            frame = {"type": "error", "id": msg.get("id"), "code": "cancelled", "by": by, "fatal": False,
                     "message": f"{msg['type']} cancelled by {by} before it ran"}
            if direct:
                try:
                    ctl.send(frame)
                except Exception as e:  # the client is gone: the cancellation has no one to tell
                    log.debug("bridge: could not send a cancellation: %s", e)
            else:
                ctl.mailbox.put_frame(frame)

    def _deadman(self) -> None:
        period = min(0.01, self.deadman_s / 10)
        while not self._closed.wait(period):
            s = self._controller
            if s is None or not self._active or s.busy:
                continue
            quiet = time.monotonic() - s.last_seen
            if quiet > self.deadman_s:
                rec, _, _ = self._preempt("deadman", s, quiet_s=quiet)
                log.warning("dead-man: client %s quiet for %.3f s, robot stopped", s.name, quiet)
                # tell the client (its worker sends it; this thread never blocks on a socket)
                s.mailbox.put_frame({"type": "event", "kind": "deadman", "quiet_s": quiet, "step": self._steps,
                                     "time": rec["time"]})

    # -- connections ------------------------------------------------------------------------------
    def _check_upgrade(self, connection: Any, request: Any) -> Any:
        """Refuse the WebSocket upgrade of a web page (``Origin`` not the bridge's own, ``null``)
        or of a foreign ``Host`` (DNS rebinding), and repeated ``Host``/``Origin`` headers, with the
        HTTP server's rules: HTTP 400 (Host) or 403 (Origin) before any frame."""
        denied = self._access.check(header_map(request.headers.raw_items()), "", websocket=True)
        if denied is None:
            return None
        self.rejected += 1
        log.warning("bridge: refusing a connection from %s: %s", getattr(connection, "remote_address", "?"),
                    denied.detail)
        return connection.respond(denied.status, f"robot bridge: {denied.detail}\n")

    def _reject(self, ws: Any, code: str, message: str, close_code: int, id_: Any = None) -> None:
        self.rejected += 1
        log.info("bridge: rejecting %s: %s", getattr(ws, "remote_address", "?"), message)
        try:
            ws.send(pack({"type": "error", "id": id_, "code": code, "message": message, "fatal": True}))
        except Exception as e:  # the rejected client left before hearing why
            log.debug("bridge: could not send the rejection: %s", e)
        try:
            ws.close(close_code, code)
        except Exception as e:  # already closed by the client: the rejection stands
            log.debug("bridge: closing a rejected connection: %s", e)

    def _handle(self, ws: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        sess: ClientSession | None = None
        try:
            with self._lock:
                if len(self._sessions) >= self.max_clients:
                    self._reject(ws, "busy", f"the bridge serves at most {self.max_clients} clients", CLOSE_TRY_LATER)
                    return
            sess = self._handshake(ws)
            if sess is None:
                return
            while not self._closed.is_set():
                raw = ws.recv()
                sess.last_seen = time.monotonic()
                try:
                    msg = unpack(raw, self.max_frame_bytes)
                except CodecError as e:
                    self._reject(ws, "bad_frame", str(e), CLOSE_BAD_DATA)
                    return
                if not self._dispatch(sess, msg):
                    return
        except ConnectionClosed:
            pass
        except Exception as e:  # never let one client's problem reach the others
            self.internal_errors += 1
            log.exception("bridge: connection handler failed: %s", e)
            self._reject(ws, "internal", f"the bridge failed on this frame ({type(e).__name__}); closing",
                         CLOSE_INTERNAL)
        finally:
            if sess is not None:
                self._end_session(sess)

    def _handshake(self, ws: Any) -> ClientSession | None:
        try:
            raw = ws.recv(timeout=self.hello_timeout_s)
        except TimeoutError:
            self._reject(ws, "handshake_timeout", f"no hello within {self.hello_timeout_s} s", CLOSE_POLICY)
            return None
        try:
            msg = unpack(raw, self.max_frame_bytes)
        except CodecError as e:
            self._reject(ws, "bad_frame", str(e), CLOSE_BAD_DATA)
            return None
        if msg["type"] != "hello":
            self._reject(ws, "unauthorized", "the first frame must be hello", CLOSE_POLICY)
            return None
        if not token_ok(self.token, msg.get("token")):
            self._reject(ws, "unauthorized", "missing or wrong token", CLOSE_POLICY)
            return None
        if msg.get("protocol") != PROTOCOL_VERSION:
            self._reject(ws, "version", f"protocol {msg.get('protocol')!r} is not supported (this server speaks "
                         f"{PROTOCOL_VERSION})", CLOSE_PROTOCOL)
            return None
        role = msg.get("role", "control")
        if not isinstance(role, str) or role not in ROLES:
            self._reject(ws, "bad_request", f"role must be one of {ROLES}, got {role!r}", CLOSE_PROTOCOL)
            return None
        sess = ClientSession(ws, role, str(msg.get("client", ""))[:64])
        with self._lock:
            if role == "control":
                if self._controller is not None:
                    self._reject(ws, "busy", "another client controls the robot (connect with role 'observe')",
                                 CLOSE_TRY_LATER)
                    return None
                self._controller = sess
            self._sessions.add(sess)
        sess.worker = threading.Thread(target=self._work, args=(sess,), name=f"bridge-worker-{sess.id}", daemon=True)
        sess.worker.start()
        try:
            cams = {n: c.to_dict() for n, c in self.driver.cameras().items()}
        except Exception as e:  # uncalibrated robots still work (no point cloud)
            log.warning("driver.cameras() failed: %s", e)
            cams = {}
        spec: EnvSpec = self.driver.spec
        sess.send({"type": "welcome", "protocol": PROTOCOL_VERSION, "session": sess.id, "role": role,
                   "driver": self.driver_name, "spec": spec.to_dict(), "cameras": cams,
                   "control_hz": float(spec.control_hz), "deadman_s": self.deadman_s,
                   "heartbeat_s": self.heartbeat_s, "max_frame_bytes": self.max_frame_bytes,
                   "action_limits": self.limits.to_dict(), "latch": self._latch,
                   "settle_timeout_s": self.settle_timeout_s})
        log.info("bridge: client %r connected as %s (session %d)", sess.name, role, sess.id)
        return sess

    def _end_session(self, sess: ClientSession) -> None:
        with self._lock:
            if sess not in self._sessions:  # ended already (bye, then the connection's close)
                return
            self._sessions.discard(sess)
            was_controller = self._controller is sess
        if was_controller:
            if self._active:  # the robot was moving under this client: stop it now, latched
                self._preempt("disconnect", sess)
            sess.mailbox.drain()
            with self._lock:
                self._controller = None
        sess.mailbox.close()

    # -- messages ---------------------------------------------------------------------------------
    def _error(self, sess: ClientSession, id_: Any, code: str, message: str, **extra: Any) -> None:
        sess.send({"type": "error", "id": id_, "code": code, "message": message, "fatal": False, **extra})

    def _dispatch(self, sess: ClientSession, msg: dict[str, Any]) -> bool:
        """Handle one frame on the connection's reader thread; False ends the connection."""
        t, id_ = msg["type"], msg.get("id")
        if id_ is not None and (not isinstance(id_, int) or isinstance(id_, bool)):
            self._reject(sess.ws, "bad_frame", "id must be an integer", CLOSE_PROTOCOL)
            return False
        if t == "ping":
            sess.send({"type": "pong", "id": id_, "t": msg.get("t"), "server_time": time.time()})
        elif t in ("stop", "estop"):  # inline: never queued behind a running request, and it empties the queue
            if t == "stop" and sess.role != "control":
                self._error(sess, id_, "forbidden", "observers cannot stop the robot (they may send estop)",
                            role=sess.role, needs="control")
                return True
            self._serve_stop(sess, id_, t)
        elif t == "status":
            sess.send({"type": "status", "id": id_, **self.status()})
        elif t == "bye":  # let go of the robot first: a client that reconnects after bye finds it free
            self._end_session(sess)
            sess.ws.close(CLOSE_NORMAL, "bye")
            return False
        elif t in CONTROL_TYPES or t == "observe":
            if t in CONTROL_TYPES and sess.role != "control":  # an observer never moves the robot
                self._error(sess, id_, "forbidden", f"'{t}' needs the control role: this client joined as an "
                            "observer (it may request observations and send estop, never actions)",
                            role=sess.role, needs="control")
                return True
            if not sess.mailbox.put_request(t, msg, self._epoch):
                self._reject(sess.ws, "overload", f"too many requests in flight (at most {MAX_IN_FLIGHT})",
                             CLOSE_POLICY)
                return False
        elif t == "hello":
            self._error(sess, id_, "bad_request", "already said hello")
        else:
            self._error(sess, id_, "unknown_type", f"unknown message type {t[:40]!r}")
        return True

    def _serve_stop(self, sess: ClientSession, id_: Any, t: str) -> None:
        """``stop`` / ``estop`` on the reader thread: ``driver.stop()`` at once, the queued requests
        answered ``cancelled``; then wait (at most ``settle_timeout_s``) until the request the
        controller's worker was serving has returned from the driver and been answered, and only
        then answer ``stopped`` (naming that request in ``running``): after ``stopped`` nothing
        moves and no reply of an earlier request follows. This connection reads nothing meanwhile."""
        by = "stop" if t == "stop" else "estop"
        ctl = self._controller
        rec, dropped, running = self._preempt("client" if t == "stop" else "estop", sess, tell=False)
        self._tell_cancelled(ctl, dropped, by, direct=ctl is sess)
        t0 = time.monotonic()
        waits = [(ctl.mailbox, running)] if ctl is not None and running is not None else []
        own = sess.mailbox.current  # an observer's own observe: answered before its stopped too
        if sess is not ctl and own is not None:
            waits.append((sess.mailbox, own))
        settled = all(box.wait_done(job, max(0.0, self.settle_timeout_s - (time.monotonic() - t0)))
                      for box, job in waits)
        run = {"id": running[1].get("id"), "type": running[0]} if running is not None else None
        settle_ms = (time.monotonic() - t0) * 1e3
        cancelled = [m.get("id") for _k, m, _e in dropped]
        if not settled:
            what = f"{run['type']} (id {run['id']})" if run is not None else "observe"
            log.error("bridge: %s: the driver has not returned from %s %.1f s after driver.stop()", by, what,
                      self.settle_timeout_s)
            self._error(sess, id_, "unsettled", f"driver.stop() was called but the running {what} has not returned "
                        f"after {self.settle_timeout_s:g} s: the robot is latched ({self._latch}) but may still move",
                        running=run, latch=self._latch, stop_ms=rec["stop_ms"], cancelled=cancelled)
            return
        sess.send({"type": "stopped", "id": id_, "stop_ms": rec["stop_ms"], "settle_ms": settle_ms,
                   "latch": self._latch, "cancelled": cancelled, "running": run})

    def _work(self, sess: ClientSession) -> None:
        """The session's worker: requests in order (driver calls one at a time across sessions)
        and the frames other threads leave for this client."""
        from websockets.exceptions import ConnectionClosed

        while True:
            job = sess.mailbox.get()
            if job is None:
                return
            try:
                if job[0] == "frame":
                    sess.send(job[1])
                    continue
                _, kind, msg, epoch = job
                sess.busy = True
                try:
                    self._request(sess, kind, msg, epoch)
                finally:
                    # the dead-man counts the client's silence from our answer on
                    sess.last_seen = max(sess.last_seen, time.monotonic())
                    sess.busy = False
            except ConnectionClosed:
                return
            except Exception as e:  # a bug: the robot is stopped and the client told, never left waiting
                self.internal_errors += 1
                log.exception("bridge: request %s failed", job[1])
                if job[0] == "request" and job[1] in CONTROL_TYPES:
                    self._preempt("internal", sess, direct=True, error=f"{type(e).__name__}: {e}")
                try:
                    self._error(sess, job[2].get("id") if job[0] == "request" else None, "internal",
                                f"the bridge failed serving this request ({type(e).__name__})")
                except Exception:
                    return
            finally:
                if job is not None and job[0] == "request":
                    sess.mailbox.done()  # answered (or the client is gone): a waiting stop may answer

    def _obs_reply(self, id_: Any, obs: Observation, info: StepInfo | None, t0: float, t_obs: float,
                   **extra: Any) -> dict[str, Any]:
        """``age_s``: what the driver says (``extras["age_s"]``) plus the time since
        ``get_observation`` returned it (``t_obs``)."""
        now = time.monotonic()
        extra_age = obs.extras.get("age_s", 0.0)
        age = (now - t_obs) + (float(extra_age) if isinstance(extra_age, (int, float)) else 0.0)
        return {"type": "obs", "id": id_, "obs": encode_observation(obs),
                "info": encode_info(info) if info is not None else None, "age_s": age,
                "server_ms": (now - t0) * 1e3, **extra}

    def _admit(self, sess: ClientSession, id_: Any, kind: str, epoch: int, *, reset: bool = False) -> int | None:
        """Take the actuation slot for a request of ``epoch``: None (answered) when a stop came after
        it was queued or the latch holds the robot; else the epoch the command runs in."""
        with self._state_lock:
            latch, current = self._latch, self._epoch
            if epoch == current and (latch is None or (reset and latch != "estop")):
                self._latch, self._active = None, True
                return current
        if epoch != current:
            self.cancelled += 1
            self._error(sess, id_, "cancelled", f"{kind} cancelled by {latch or 'stop'} before it ran",
                        by=latch or "stop")
        else:
            self._error(sess, id_, "held", held_message(latch), latch=latch)
        return None

    def _after(self, sess: ClientSession, started: int) -> bool:
        """After a command: True when a stop came while it ran (then the robot is stopped again:
        the command may have been issued after ``driver.stop()``)."""
        with self._state_lock:
            preempted = self._epoch != started
        if preempted:
            self._stop_driver("preempted", sess, step=self._steps)
        return preempted

    def _request(self, sess: ClientSession, kind: str, msg: dict[str, Any], epoch: int) -> None:
        id_ = msg.get("id")
        t0 = time.monotonic()
        spec: EnvSpec = self.driver.spec
        if kind == "observe":
            try:
                with self._driver_lock:
                    obs = self.driver.get_observation()
                    t_obs = time.monotonic()
            except Exception as e:
                self._error(sess, id_, "driver", f"observe failed: {type(e).__name__}: {e}")
                return
            sess.send(self._obs_reply(id_, obs, None, t0, t_obs))
            return
        if kind == "release":
            est = msg.get("estop", False)
            if not isinstance(est, bool):
                self._error(sess, id_, "bad_request", "release: estop must be true or false")
                return
            with self._state_lock:
                latch, stale = self._latch, epoch != self._epoch
                if not stale and not (latch == "estop" and not est):
                    self._latch = None
            if stale:
                self.cancelled += 1
                self._error(sess, id_, "cancelled", f"release cancelled by {latch or 'stop'} before it ran",
                            by=latch or "stop")
            elif latch == "estop" and not est:
                self._error(sess, id_, "held", held_message(latch), latch=latch)
            else:
                sess.send({"type": "released", "id": id_, "was": latch})
            return
        if kind == "reset":
            seed, options = msg.get("seed"), msg.get("options")
            options = {} if options is None else options
            if ((seed is not None and (not isinstance(seed, int) or isinstance(seed, bool) or seed < 0))
                    or not isinstance(options, dict)):
                self._error(sess, id_, "bad_request", "reset: seed must be a non-negative int or nil, options a map")
                return
            check = getattr(self.driver, "check_reset_options", None)
            if check is not None:  # bad options are refused before anything moves (the robot is not stopped)
                try:
                    checked = check(options)
                    options = options if checked is None else checked
                except (ValueError, TypeError) as e:
                    self._error(sess, id_, "bad_request", f"reset: {e}")
                    return
            started = self._admit(sess, id_, kind, epoch, reset=True)
            if started is None:
                return
            try:
                with self._driver_lock:
                    obs, info = self.driver.reset(seed, options)
                    t_obs = time.monotonic()
            except Exception as e:
                self._preempt("driver_error", sess, direct=True, error=f"{type(e).__name__}: {e}")
                self._error(sess, id_, "driver", f"reset failed: {type(e).__name__}: {e}; the robot was stopped")
                return
            preempted = self._after(sess, started)
            if not preempted:
                self._steps = 0
            sess.send(self._obs_reply(id_, obs, info, t0, t_obs, preempted=preempted))
            return
        # step: the action is checked (float64, before any cast) before anything else
        try:
            a = self.limits.check(msg.get("action"))
        except ActionRefused as e:
            reason = "out_of_bounds" if e.code == "out_of_bounds" else "bad_action"
            self._preempt(reason, sess, direct=True)
            self._error(sess, id_, e.code, f"step: {e}; the robot was stopped", dims=e.dims)
            return
        started = self._admit(sess, id_, kind, epoch)
        if started is None:
            return
        try:
            with self._driver_lock:
                info = self.driver.send_action(a)
                obs = self.driver.get_observation()
                t_obs = time.monotonic()
        except Exception as e:
            self._preempt("driver_error", sess, direct=True, error=f"{type(e).__name__}: {e}")
            self._error(sess, id_, "driver", f"step failed: {type(e).__name__}: {e}; the robot was stopped")
            return
        preempted = self._after(sess, started)
        with self._state_lock:
            self._steps += 1
            steps = self._steps
        if info is None:
            info = StepInfo(step=steps, done=steps >= spec.max_steps,
                            failure="timeout" if steps >= spec.max_steps else None)
        sess.send(self._obs_reply(id_, obs, info, t0, t_obs, preempted=preempted))

    def status(self) -> dict[str, Any]:
        """What ``status`` answers: protocol, driver, clients, controller and robot state, stops."""
        with self._lock:
            n = len(self._sessions)
            c = self._controller
        return {"protocol": PROTOCOL_VERSION, "driver": self.driver_name, "clients": n,
                "controller": c.id if c else None, "active": self._active, "held": self._latch is not None,
                "latch": self._latch, "steps": self._steps, "stops": self.stop_count,
                "last_stop": dict(self.stops[-1]) if self.stops else None, "cancelled": self.cancelled,
                "rejected": self.rejected, "uptime_s": time.monotonic() - self._t0}


# the client lives in bridge_client.py (kept apart for size); import it from here as before
from .bridge_client import (BridgeCancelled, BridgeClosed, BridgeEnv, BridgeError, BridgeForbidden,  # noqa: E402,F401
                            BridgeHeld, BridgeRefused, BridgeRequestError, BridgeTimeout, BridgeUnreachable)

