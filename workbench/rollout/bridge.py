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
  ``obs``, ``stop`` -> ``stopped``, ``release`` -> ``released``, ``status`` -> ``status``;
  ``ping`` -> ``pong`` (heartbeats); ``bye`` ends the session; errors are ``error`` frames with a
  ``code``; frames that cannot be decoded end the connection (other clients are unaffected);
- dead-man: while the robot is active (after ``reset``/``step``, until ``stop``) the server calls
  ``driver.stop()`` when the controlling client has sent nothing for ``deadman_s``; the robot
  then stays held (``step`` answers ``held``) until ``release`` or ``reset``. A controlling client
  that disconnects gets the robot stopped at once.
"""

from __future__ import annotations

import hmac
import itertools
import queue
import threading
import time
from collections import deque
from typing import Any

import numpy as np

from stereopatch.envs.base import EnvSpec, StepInfo
from stereopatch.types import Observation

from ..netutil import is_loopback  # noqa: F401 - re-exported for callers
from .codec import CodecError, encode_info, encode_observation, pack, unpack
from .protocol import (CLOSE_BAD_DATA, CLOSE_GOING_AWAY, CLOSE_NORMAL, CLOSE_POLICY,  # noqa: F401
                       CLOSE_PROTOCOL, CLOSE_TOO_BIG, CLOSE_TRY_LATER, CONTROL_TYPES, DEFAULT_CLIENT_MAX_FRAME_BYTES,
                       DEFAULT_DEADMAN_S, DEFAULT_MAX_FRAME_BYTES, PROTOCOL_VERSION, ROLES, log)


def token_ok(expected: str | None, given: Any) -> bool:
    """Constant-time token check; no token configured accepts every client."""
    if not expected:
        return True
    if not isinstance(given, str):
        return False
    return hmac.compare_digest(expected.encode("utf-8"), given.encode("utf-8"))


# ----------------------------------------------------------------------------------------------
# server


class _Session:
    _ids = itertools.count(1)

    def __init__(self, ws: Any, role: str, name: str):
        self.id = next(self._ids)
        self.ws, self.role, self.name = ws, role, name
        self.last_seen = time.monotonic()
        self.active = False  # the robot moves under this client's commands: the dead-man is armed
        self.held = False  # latched by the dead-man until release / reset
        self.steps = 0
        self.busy = False  # a request of this client is being served: its silence is not its fault
        self.send_lock = threading.Lock()
        self.jobs: queue.Queue = queue.Queue(maxsize=8)
        self.worker: threading.Thread | None = None

    def send(self, msg: dict[str, Any]) -> None:
        data = pack(msg)
        with self.send_lock:
            self.ws.send(data)


class BridgeServer:
    """Serve ``driver`` over the bridge protocol on ``host:port`` (``port=0``: any free port).

    Args:
        driver: a RobotDriver (see drivers.py).
        token: clients must present it in ``hello``; required unless ``host`` is loopback.
        deadman_s: stop the robot when the controlling client is quiet this long.
        heartbeat_s: the heartbeat period clients are asked to keep (default ``deadman_s / 4``).
        max_frame_bytes: largest frame a client may send (bigger ones close that connection, 1009).
        max_clients: connections at once (control + observers).
        hello_timeout_s: a connection that has not said ``hello`` by then is closed.

    ``start()`` runs it on background threads; ``close()`` stops the robot and the server.
    ``stops`` lists every ``driver.stop()`` with its reason (``deadman``, ``client``,
    ``disconnect``, ``bad_action``, ``driver_error``, ``shutdown``).
    """

    def __init__(self, driver: Any, *, host: str = "127.0.0.1", port: int = 0, token: str | None = None,
                 deadman_s: float = DEFAULT_DEADMAN_S, heartbeat_s: float | None = None,
                 max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES, max_clients: int = 8,
                 hello_timeout_s: float = 5.0):
        if not is_loopback(host) and not token:
            raise ValueError(f"bridge: binding {host!r} (not loopback) requires a token")
        if deadman_s <= 0:
            raise ValueError(f"deadman_s must be positive, got {deadman_s}")
        self.driver = driver
        self.host, self.requested_port, self.token = host, int(port), token
        self.deadman_s = float(deadman_s)
        self.heartbeat_s = float(heartbeat_s if heartbeat_s is not None else deadman_s / 4)
        self.max_frame_bytes = int(max_frame_bytes)
        self.max_clients = int(max_clients)
        self.hello_timeout_s = float(hello_timeout_s)
        self.driver_name = str(getattr(driver, "name", type(driver).__name__))
        self._lock = threading.Lock()  # sessions / controller slot
        self._driver_lock = threading.Lock()  # reset / send_action / get_observation
        self._sessions: set[_Session] = set()
        self._controller: _Session | None = None
        self._closed = threading.Event()
        self._server: Any = None
        self._threads: list[threading.Thread] = []
        self._t0 = time.monotonic()
        self.stops: deque[dict[str, Any]] = deque(maxlen=256)
        self.stop_count = 0
        self.rejected = 0  # connections refused or closed for bad frames

    # -- lifecycle --------------------------------------------------------------------------------
    def start(self) -> "BridgeServer":
        from websockets.sync.server import serve

        self._server = serve(self._handle, self.host, self.requested_port, compression=None,
                             max_size=self.max_frame_bytes, max_queue=4, open_timeout=self.hello_timeout_s,
                             close_timeout=1.0, ping_interval=None, server_header=None)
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
        self._stop_driver("shutdown")
        with self._lock:
            sessions = list(self._sessions)
        for s in sessions:
            try:
                s.ws.close(CLOSE_GOING_AWAY, "server shutting down")
            except Exception:
                pass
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
    def _stop_driver(self, reason: str, sess: _Session | None = None, **data: Any) -> dict[str, Any]:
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

    def _deadman(self) -> None:
        period = min(0.01, self.deadman_s / 10)
        while not self._closed.wait(period):
            s = self._controller
            if s is None or not s.active or s.busy:
                continue
            quiet = time.monotonic() - s.last_seen
            if quiet > self.deadman_s:
                s.active, s.held = False, True
                rec = self._stop_driver("deadman", s, quiet_s=quiet, step=s.steps)
                log.warning("dead-man: client %s quiet for %.3f s, robot stopped", s.name, quiet)
                try:  # tell the client (the worker sends it; this thread never blocks on a socket)
                    s.jobs.put_nowait(("event", {"type": "event", "kind": "deadman", "quiet_s": quiet,
                                                 "step": s.steps, "time": rec["time"]}))
                except queue.Full:
                    pass

    # -- connections ------------------------------------------------------------------------------
    def _reject(self, ws: Any, code: str, message: str, close_code: int, id_: Any = None) -> None:
        self.rejected += 1
        log.info("bridge: rejecting %s: %s", getattr(ws, "remote_address", "?"), message)
        try:
            ws.send(pack({"type": "error", "id": id_, "code": code, "message": message, "fatal": True}))
        except Exception:
            pass
        try:
            ws.close(close_code, code)
        except Exception:
            pass

    def _handle(self, ws: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        sess: _Session | None = None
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
            log.exception("bridge: connection handler failed: %s", e)
        finally:
            if sess is not None:
                self._end_session(sess)

    def _handshake(self, ws: Any) -> _Session | None:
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
        if role not in ROLES:
            self._reject(ws, "bad_request", f"role must be one of {ROLES}, got {role!r}", CLOSE_PROTOCOL)
            return None
        sess = _Session(ws, role, str(msg.get("client", ""))[:64])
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
                   "heartbeat_s": self.heartbeat_s, "max_frame_bytes": self.max_frame_bytes})
        log.info("bridge: client %r connected as %s (session %d)", sess.name, role, sess.id)
        return sess

    def _end_session(self, sess: _Session) -> None:
        with self._lock:
            self._sessions.discard(sess)
            was_controller = self._controller is sess
            if was_controller:
                self._controller = None
        if was_controller and sess.active:
            sess.active = False
            self._stop_driver("disconnect", sess, step=sess.steps)
        try:
            sess.jobs.put_nowait(None)
        except queue.Full:
            pass

    # -- messages ---------------------------------------------------------------------------------
    def _error(self, sess: _Session, id_: Any, code: str, message: str) -> None:
        sess.send({"type": "error", "id": id_, "code": code, "message": message, "fatal": False})

    def _dispatch(self, sess: _Session, msg: dict[str, Any]) -> bool:
        """Handle one frame on the connection's reader thread; False ends the connection."""
        t, id_ = msg["type"], msg.get("id")
        if id_ is not None and (not isinstance(id_, int) or isinstance(id_, bool)):
            self._reject(sess.ws, "bad_frame", "id must be an integer", CLOSE_PROTOCOL)
            return False
        if t == "ping":
            sess.send({"type": "pong", "id": id_, "t": msg.get("t"), "server_time": time.time()})
        elif t == "stop":  # inline: never queued behind a running step
            if sess.role != "control":
                self._error(sess, id_, "forbidden", "observers cannot stop the robot; use the controlling client")
                return True
            sess.active = False
            rec = self._stop_driver("client", sess, step=sess.steps)
            sess.send({"type": "stopped", "id": id_, "stop_ms": rec["stop_ms"]})
        elif t == "status":
            sess.send({"type": "status", "id": id_, **self.status()})
        elif t == "bye":
            sess.ws.close(CLOSE_NORMAL, "bye")
            return False
        elif t in CONTROL_TYPES or t == "observe":
            if t in CONTROL_TYPES and sess.role != "control":
                self._error(sess, id_, "forbidden", f"'{t}' needs the control role")
                return True
            try:
                sess.jobs.put_nowait((t, msg))
            except queue.Full:
                self._reject(sess.ws, "overload", "too many requests in flight (at most 8)", CLOSE_POLICY)
                return False
        elif t == "hello":
            self._error(sess, id_, "bad_request", "already said hello")
        else:
            self._error(sess, id_, "unknown_type", f"unknown message type {t!r}")
        return True

    def _work(self, sess: _Session) -> None:
        """The session's request worker: driver calls happen here, one at a time across sessions."""
        while True:
            job = sess.jobs.get()
            if job is None:
                return
            kind, msg = job
            try:
                if kind == "event":
                    sess.send(msg)
                else:
                    sess.busy = True
                    try:
                        self._request(sess, kind, msg)
                    finally:
                        # the dead-man counts the client's silence from our answer on
                        sess.last_seen = max(sess.last_seen, time.monotonic())
                        sess.busy = False
            except Exception as e:
                if type(e).__name__.startswith("ConnectionClosed"):
                    return
                log.exception("bridge: request %s failed", kind)

    def _obs_reply(self, id_: Any, obs: Observation, info: StepInfo | None, t0: float, t_obs: float) -> dict[str, Any]:
        """``age_s``: what the driver says (``extras["age_s"]``) plus the time since
        ``get_observation`` returned it (``t_obs``)."""
        now = time.monotonic()
        extra_age = obs.extras.get("age_s", 0.0)
        age = (now - t_obs) + (float(extra_age) if isinstance(extra_age, (int, float)) else 0.0)
        return {"type": "obs", "id": id_, "obs": encode_observation(obs),
                "info": encode_info(info) if info is not None else None, "age_s": age,
                "server_ms": (now - t0) * 1e3}

    def _request(self, sess: _Session, kind: str, msg: dict[str, Any]) -> None:
        id_ = msg.get("id")
        t0 = time.monotonic()
        spec: EnvSpec = self.driver.spec
        if kind == "release":
            sess.held = False
            sess.send({"type": "released", "id": id_})
            return
        if kind == "observe":
            with self._driver_lock:
                obs = self.driver.get_observation()
                t_obs = time.monotonic()
            sess.send(self._obs_reply(id_, obs, None, t0, t_obs))
            return
        if kind == "reset":
            seed, options = msg.get("seed"), msg.get("options") or {}
            if (seed is not None and (not isinstance(seed, int) or isinstance(seed, bool))) or not isinstance(options, dict):
                self._error(sess, id_, "bad_request", "reset: seed must be an int or nil, options a map")
                return
            try:
                sess.active = True
                with self._driver_lock:
                    obs, info = self.driver.reset(seed, options)
                    t_obs = time.monotonic()
            except Exception as e:
                sess.active = False
                self._stop_driver("driver_error", sess, error=f"{type(e).__name__}: {e}")
                self._error(sess, id_, "driver", f"reset failed: {type(e).__name__}: {e}")
                return
            sess.held, sess.steps = False, 0
            sess.send(self._obs_reply(id_, obs, info, t0, t_obs))
            return
        # step
        if sess.held:
            self._error(sess, id_, "held", "the dead-man timer stopped the robot; send release (or reset) first")
            return
        a = msg.get("action")
        why = None
        if not isinstance(a, np.ndarray) or a.dtype.kind != "f":
            why = "action must be a float array"
        elif a.shape != (spec.action_dim,):
            why = f"action must have shape ({spec.action_dim},) {list(spec.action_names)}, got {list(a.shape)}"
        elif not np.isfinite(a).all():
            why = "action has non-finite values"
        if why:
            sess.active = False
            self._stop_driver("bad_action", sess, step=sess.steps)
            self._error(sess, id_, "bad_request", f"step: {why}; the robot was stopped")
            return
        try:
            sess.active = True  # before the command: a stop that arrives meanwhile stays in force
            with self._driver_lock:
                info = self.driver.send_action(a.astype(np.float32))
                obs = self.driver.get_observation()
                t_obs = time.monotonic()
        except Exception as e:
            sess.active = False
            self._stop_driver("driver_error", sess, error=f"{type(e).__name__}: {e}")
            self._error(sess, id_, "driver", f"step failed: {type(e).__name__}: {e}")
            return
        sess.steps += 1
        if info is None:
            info = StepInfo(step=sess.steps, done=sess.steps >= spec.max_steps,
                            failure="timeout" if sess.steps >= spec.max_steps else None)
        sess.send(self._obs_reply(id_, obs, info, t0, t_obs))

    def status(self) -> dict[str, Any]:
        """What ``status`` answers: protocol, driver, clients, controller state, stops."""
        with self._lock:
            n = len(self._sessions)
            c = self._controller
        return {"protocol": PROTOCOL_VERSION, "driver": self.driver_name, "clients": n,
                "controller": c.id if c else None, "active": bool(c and c.active), "held": bool(c and c.held),
                "steps": c.steps if c else 0, "stops": self.stop_count,
                "last_stop": dict(self.stops[-1]) if self.stops else None, "rejected": self.rejected,
                "uptime_s": time.monotonic() - self._t0}


# the client lives in bridge_client.py (kept apart for size); import it from here as before
from .bridge_client import (BridgeClosed, BridgeEnv, BridgeError, BridgeHeld, BridgeRefused,  # noqa: E402,F401
                            BridgeRequestError, BridgeTimeout)
