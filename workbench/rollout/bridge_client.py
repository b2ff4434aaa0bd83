"""The robot bridge's client: :class:`BridgeEnv`, the Env protocol over the bridge (protocol in
docs/rollout.md; the server is in ``bridge.py``, which re-exports this; constants in ``protocol.py``)."""

from __future__ import annotations

import itertools
import threading
import time
from collections import deque
from typing import Any, Callable

import numpy as np

from stereopatch.envs.base import EnvSpec, StepInfo
from stereopatch.core.types import CameraModel, Observation

from .bridge_token import client_token
from .protocol import (CLOSE_BAD_DATA, DEFAULT_CLIENT_MAX_FRAME_BYTES, DEFAULT_DEADMAN_S, DEFAULT_SETTLE_S,
                       PROTOCOL_VERSION, ROLES, log)
from .codec import CodecError, decode_info, decode_observation, pack, unpack


class BridgeError(RuntimeError):
    """Base class of bridge client errors."""


class BridgeClosed(BridgeError, ConnectionError):
    """The connection to the bridge is gone (server down, network lost, closed by either side)."""


class BridgeTimeout(BridgeError, TimeoutError):
    """The bridge did not answer in time."""


class BridgeRefused(BridgeError):
    """The server refused the handshake (``code``: unauthorized, version, busy, ...)."""

    def __init__(self, code: str, message: str):
        super().__init__(f"bridge refused the connection ({code}): {message}")
        self.code = code


class BridgeUnreachable(BridgeClosed):
    """No robot bridge answered at the URL. The message is the same whatever went wrong (nothing
    listening, no answer in time, something that is not a bridge), so that it cannot be used to
    probe which ports are open; ``detail`` says what happened, for the operator's own logs."""

    def __init__(self, url: str, detail: str):
        super().__init__(f"no robot bridge answered at {url}")
        self.detail = detail


class BridgeRequestError(BridgeError):
    """The server answered a request with an error frame (``code``: bad_request, out_of_bounds,
    driver, held, cancelled, ...; ``frame``: the whole error frame, e.g. ``dims``)."""

    def __init__(self, code: str, message: str, frame: dict[str, Any] | None = None):
        super().__init__(f"bridge error ({code}): {message}")
        self.code = code
        self.frame = dict(frame or {})


class BridgeHeld(BridgeRequestError):
    """The robot is held (``latch``: why: ``stop``, ``estop``, ``deadman``, ...): ``release()``
    (``release(estop=True)`` for an e-stop) or ``reset`` before stepping again."""

    @property
    def latch(self) -> str | None:
        return self.frame.get("latch")


class BridgeCancelled(BridgeRequestError):
    """A stop (``by``: ``stop``, ``estop``, ``deadman``, ...) dropped this request before it ran:
    it did not move the robot."""

    @property
    def by(self) -> str | None:
        return self.frame.get("by")


class BridgeForbidden(BridgeRequestError):
    """The request needs a role this client does not have (``needs``: ``control``): an observer
    sent ``reset``, ``step``, ``release`` or ``stop``. Nothing was executed and the robot's state
    is unchanged."""

    @property
    def needs(self) -> str | None:
        return self.frame.get("needs")


_ERRORS = {"held": BridgeHeld, "cancelled": BridgeCancelled, "forbidden": BridgeForbidden}


def _upgrade_refusal(e: Exception) -> tuple[str, str] | None:
    """(code, message) when ``e`` is a bridge refusing the WebSocket upgrade (HTTP 400: ``host``,
    403: ``origin``; the body starts ``robot bridge: ``), else None (anything else reads as no bridge)."""
    resp = getattr(e, "response", None)
    body = getattr(resp, "body", None) or b""
    status = getattr(resp, "status_code", None)
    if status in (400, 403) and body.startswith(b"robot bridge: "):
        text = body.decode("utf-8", "replace").strip()[len("robot bridge: "):][:300]
        return ("host" if status == 400 else "origin"), text
    return None


class _Waiter:
    __slots__ = ("event", "reply")

    def __init__(self) -> None:
        self.event = threading.Event()
        self.reply: dict[str, Any] | None = None


class BridgeEnv:
    """The Env protocol over the robot bridge (see the module docstring).

    ``reset`` / ``step`` / ``observe`` return observations decoded from the server's frames, with
    ``extras["age_s"]`` = how old the observation was on arrival (server-side age plus half the
    network round trip) and the other cameras in ``extras["camera_<name>"]``. ``hold()`` stops
    the robot now and may be called from any thread (the runner's e-stop does). Heartbeats go out
    every ``heartbeat_s`` (the server's value) from a background thread while the env is in use:
    when no call has been made for ``liveness_s`` seconds they stop, so a stalled control loop lets
    the server's dead-man stop the robot.

    The token: ``token``, else the file ``token_file``, else ``$WORKBENCH_BRIDGE_TOKEN``, else (a
    loopback bridge) the file ``workbench bridge`` wrote for that port (``bridge_token.py``).
    """

    hold_is_threadsafe = True
    BYE_WAIT_S = 2.0  # close(): how long to wait for the bridge to let go of the robot and close
    hold_latches = True  # after hold()/estop() the server refuses steps until release() or reset

    def __init__(self, url: str, token: str | None = None, *, role: str = "control", timeout_s: float = 10.0,
                 reset_timeout_s: float = 120.0, open_timeout_s: float = 5.0,
                 max_frame_bytes: int = DEFAULT_CLIENT_MAX_FRAME_BYTES, liveness_s: float = 2.0,
                 client: str = "workbench", on_event: Callable[[dict[str, Any]], None] | None = None,
                 token_file: str | None = None):
        from websockets.sync.client import connect

        if role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}, got {role!r}")
        token = client_token(url, token, token_file)
        self.url, self.role = url, role
        self.timeout_s, self.reset_timeout_s, self.liveness_s = float(timeout_s), float(reset_timeout_s), float(liveness_s)
        self.max_frame_bytes = int(max_frame_bytes)
        self.on_event = on_event
        self.events: deque[dict[str, Any]] = deque(maxlen=256)
        try:
            self._ws = connect(url, compression=None, max_size=self.max_frame_bytes, open_timeout=open_timeout_s,
                               close_timeout=1.0, ping_interval=None, proxy=None, user_agent_header=None)
        except Exception as e:  # refused, timed out, not WebSocket, closed mid-handshake, ...: all alike
            refusal = _upgrade_refusal(e)
            if refusal is not None:  # a bridge's own refusal of the upgrade (Host not allowed, ...)
                raise BridgeRefused(*refusal) from None
            raise BridgeUnreachable(url, f"connect: {type(e).__name__}: {e}") from None
        self._send_lock = threading.Lock()
        self._waiters: dict[int, _Waiter] = {}
        self._wlock = threading.Lock()
        self._ids = itertools.count(1)
        self._closed = threading.Event()
        self._close_reason = ""
        self._last_send = time.monotonic()
        self._last_use = time.monotonic()
        self._inflight = 0
        self.rtt_s: float | None = None
        self._info = StepInfo()
        self._task_state: dict[str, Any] | None = None
        self.last_stop: dict[str, Any] | None = None
        self.welcome = self._hello(token, client, open_timeout_s)
        self._spec = EnvSpec.from_dict(self.welcome["spec"])
        self.cameras: dict[str, CameraModel] = {n: CameraModel.from_dict(c)
                                                 for n, c in (self.welcome.get("cameras") or {}).items()}
        self.heartbeat_s = float(self.welcome.get("heartbeat_s") or DEFAULT_DEADMAN_S / 4)
        self.deadman_s = float(self.welcome.get("deadman_s") or DEFAULT_DEADMAN_S)
        # a stop is answered once the command inside the driver has returned (at most settle_timeout_s)
        self.stop_timeout_s = min(self.timeout_s, float(self.welcome.get("settle_timeout_s") or DEFAULT_SETTLE_S) + 2.0)
        self._reader = threading.Thread(target=self._read_loop, name="bridge-client-reader", daemon=True)
        self._reader.start()
        self._beater = threading.Thread(target=self._heartbeat_loop, name="bridge-client-heartbeat", daemon=True)
        self._beater.start()

    # -- connection -------------------------------------------------------------------------------
    def _hello(self, token: str | None, client: str, timeout: float) -> dict[str, Any]:
        from websockets.exceptions import ConnectionClosed

        # everything that goes wrong before a welcome (or a bridge's own refusal) reads the same
        try:
            self._ws.send(pack({"type": "hello", "protocol": PROTOCOL_VERSION, "token": token or "",
                                "role": self.role, "client": client}))
            reply = unpack(self._ws.recv(timeout=timeout), self.max_frame_bytes)
        except (ConnectionClosed, OSError) as e:
            self._ws.close()
            raise BridgeUnreachable(self.url, f"closed during the handshake: {e}") from None
        except TimeoutError:
            self._ws.close()
            raise BridgeUnreachable(self.url, f"no welcome within {timeout} s") from None
        except CodecError as e:
            self._ws.close()
            raise BridgeUnreachable(self.url, f"malformed welcome: {e}") from None
        except Exception as e:
            self._ws.close()
            raise BridgeUnreachable(self.url, f"handshake: {type(e).__name__}: {e}") from None
        if reply["type"] == "error":
            self._ws.close()
            raise BridgeRefused(str(reply.get("code")), str(reply.get("message")))
        if reply["type"] != "welcome" or reply.get("protocol") != PROTOCOL_VERSION or "spec" not in reply:
            self._ws.close()
            raise BridgeUnreachable(self.url, f"answered hello with {reply['type']!r} "
                                    f"(protocol {reply.get('protocol')!r})")
        return reply

    def _read_loop(self) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            while True:
                raw = self._ws.recv()
                try:
                    msg = unpack(raw, self.max_frame_bytes)
                except CodecError as e:
                    self._close_reason = f"malformed frame from the bridge: {e}"
                    self._ws.close(CLOSE_BAD_DATA, "bad_frame")
                    break
                id_ = msg.get("id")
                if msg["type"] == "event":
                    self.events.append(msg)
                    if self.on_event is not None:
                        try:
                            self.on_event(msg)
                        except Exception:
                            log.exception("bridge client: on_event callback failed")
                    continue
                with self._wlock:
                    w = self._waiters.pop(id_, None) if id_ is not None else None
                if w is not None:
                    w.reply = msg
                    w.event.set()
                elif msg["type"] == "error" and msg.get("fatal"):
                    self._close_reason = f"{msg.get('code')}: {msg.get('message')}"
        except ConnectionClosed as e:
            if not self._close_reason:
                rcvd = getattr(e, "rcvd", None)
                self._close_reason = (f"closed by the bridge ({rcvd.code} {rcvd.reason})" if rcvd is not None
                                      else "connection lost")
        except Exception as e:  # socket errors of every kind end the session the same way
            self._close_reason = self._close_reason or f"{type(e).__name__}: {e}"
        finally:
            self._closed.set()
            with self._wlock:
                waiters, self._waiters = list(self._waiters.values()), {}
            for w in waiters:
                w.event.set()

    def _heartbeat_loop(self) -> None:
        while not self._closed.wait(self.heartbeat_s / 2):
            now = time.monotonic()
            if self._inflight == 0 and now - self._last_use > self.liveness_s:
                continue  # the user stopped calling: let the dead-man decide
            if now - self._last_send >= self.heartbeat_s:
                try:
                    self._send({"type": "ping", "t": time.time()})
                except BridgeError:
                    return

    def _send(self, msg: dict[str, Any]) -> None:
        if self._closed.is_set():
            raise BridgeClosed(f"bridge at {self.url}: {self._close_reason or 'closed'}")
        data = pack(msg)
        try:
            with self._send_lock:
                self._ws.send(data)
                self._last_send = time.monotonic()
        except Exception as e:
            raise BridgeClosed(f"bridge at {self.url}: send failed ({type(e).__name__}: {e})") from None

    def _call(self, msg: dict[str, Any], timeout: float | None = None) -> dict[str, Any]:
        id_ = next(self._ids)
        w = _Waiter()
        with self._wlock:
            self._waiters[id_] = w
            self._inflight += 1
        self._last_use = time.monotonic()
        try:
            self._send({**msg, "id": id_})
            if not w.event.wait(self.timeout_s if timeout is None else timeout):
                raise BridgeTimeout(f"bridge at {self.url}: no answer to {msg['type']} within "
                                    f"{self.timeout_s if timeout is None else timeout} s")
        finally:
            self._last_use = time.monotonic()
            with self._wlock:
                self._inflight -= 1
                self._waiters.pop(id_, None)
        reply = w.reply
        if reply is None:
            raise BridgeClosed(f"bridge at {self.url}: {self._close_reason or 'closed'} (during {msg['type']})")
        if reply["type"] == "error":
            code = str(reply.get("code"))
            raise _ERRORS.get(code, BridgeRequestError)(code, str(reply.get("message")), reply)
        return reply

    @property
    def closed(self) -> bool:
        return self._closed.is_set()

    @property
    def close_reason(self) -> str:
        return self._close_reason

    def close(self) -> None:
        """Say bye (the server stops the robot if this client was driving it) and disconnect."""
        if not self._closed.is_set():
            try:
                self._send({"type": "bye"})
                # the bridge lets go of the robot, then closes: wait for that, so that a client that
                # connects right after this returns finds the robot free
                if threading.current_thread() is not self._reader:
                    self._reader.join(timeout=self.BYE_WAIT_S)
            except BridgeError:
                pass
        try:
            self._ws.close()
        except Exception as e:  # the connection was already broken: closing it is moot
            log.debug("bridge client: close: %s", e)
        self._closed.set()
        self._reader.join(timeout=2.0)
        self._beater.join(timeout=2.0)

    def __enter__(self) -> "BridgeEnv":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- Env protocol -----------------------------------------------------------------------------
    @property
    def spec(self) -> EnvSpec:
        return self._spec

    @property
    def info(self) -> StepInfo:
        """The StepInfo of the latest reset/step."""
        return self._info

    def _obs(self, reply: dict[str, Any], t_sent: float) -> Observation:
        try:
            obs = decode_observation(reply.get("obs"))
        except CodecError as e:
            raise BridgeRequestError("bad_frame", f"observation from the bridge: {e}") from None
        rtt = time.monotonic() - t_sent
        self.rtt_s = rtt
        server_s = float(reply.get("server_ms") or 0.0) / 1e3
        obs.extras["age_s"] = float(reply.get("age_s") or 0.0) + max(0.0, rtt - server_s) / 2
        return obs

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> Observation:
        t = time.monotonic()
        reply = self._call({"type": "reset", "seed": None if seed is None else int(seed),
                            "options": dict(options or {})}, timeout=self.reset_timeout_s)
        obs = self._obs(reply, t)
        info = decode_info(reply.get("info") or {})
        self._task_state = info.extras.pop("task_state", None)
        self._info = info
        return obs

    @property
    def action_limits(self) -> dict[str, Any]:
        """What the server enforces: ``policy`` (``reject``), ``names``, ``low``, ``high``."""
        return dict(self.welcome.get("action_limits") or {})

    def step(self, action: np.ndarray) -> tuple[Observation, StepInfo]:
        """One command. float64 actions travel as they are (the server checks them before any
        cast); anything else as float32. Raises BridgeRequestError (``out_of_bounds``,
        ``bad_request``: the robot was stopped), BridgeHeld, BridgeCancelled."""
        a = np.asarray(action)
        a = (a if a.dtype == np.float64 else a.astype(np.float32)).reshape(-1)
        t = time.monotonic()
        reply = self._call({"type": "step", "action": a})
        obs = self._obs(reply, t)
        self._info = decode_info(reply.get("info") or {})
        return obs, self._info

    def observe(self) -> Observation:
        """The newest observation without acting."""
        t = time.monotonic()
        return self._obs(self._call({"type": "observe"}), t)

    def hold(self) -> float:
        """Stop the robot now (thread-safe): requests still queued at the server are cancelled and
        the robot stays held until ``release()`` or ``reset``. Returns the round trip in seconds:
        the server has called ``driver.stop()`` and the command that was running has returned
        (``last_stop``: the ``stopped`` reply, ``running`` names that command). A driver that did
        not return in time raises BridgeRequestError ``unsettled``."""
        t = time.monotonic()
        self.last_stop = self._call({"type": "stop"}, timeout=self.stop_timeout_s)
        return time.monotonic() - t

    def estop(self) -> float:
        """Like ``hold`` but latched as an e-stop: neither ``reset`` nor a plain ``release`` clears
        it, only ``release(estop=True)``. Observers may send it too."""
        t = time.monotonic()
        self.last_stop = self._call({"type": "estop"}, timeout=self.stop_timeout_s)
        return time.monotonic() - t

    def release(self, estop: bool = False) -> None:
        """Clear the server's latch (after a stop, the dead-man, a refused action) so that steps move
        again; ``estop=True`` also clears a latched e-stop."""
        self._call({"type": "release", "estop": bool(estop)})

    def status(self) -> dict[str, Any]:
        reply = self._call({"type": "status"})
        return {k: v for k, v in reply.items() if k not in ("type", "id")}

    def ping(self) -> float:
        """One heartbeat round trip in seconds."""
        t = time.monotonic()
        self._call({"type": "ping", "t": time.time()})
        return time.monotonic() - t

    def task_state(self) -> dict[str, Any]:
        """The simulator's privileged state sent with the last reset (sim drivers only)."""
        if self._task_state is None:
            raise BridgeError(f"bridge at {self.url} ({self.welcome.get('driver')}) sends no simulator state: "
                              "the scripted expert only runs against sim: drivers")
        return self._task_state
