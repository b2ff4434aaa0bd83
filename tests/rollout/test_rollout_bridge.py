"""The robot bridge over real sockets: handshake, auth, malformed/oversized frames, dead-man, holds.

The module's bridge is a real ``workbench bridge --driver sim:stack_extract`` subprocess on
127.0.0.1 with a token; protocol details are also checked against an in-process server with a
fast fake driver. Every socket operation has a timeout.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from workbench.rollout.bridge import (PROTOCOL_VERSION, BridgeEnv, BridgeHeld, BridgeRefused, BridgeRequestError,
                                      BridgeServer)
from workbench.rollout.codec import pack, unpack
from rollout_helpers import BridgeProcess, FakeDriver, wait_for

TOKEN = "s3cret-token"
DEADMAN_S = 0.3


@pytest.fixture(scope="module")
def sim_bridge(tmp_path_factory):
    log = tmp_path_factory.mktemp("bridge") / "bridge.log"
    with BridgeProcess("--driver", "sim:stack_extract", "--token", TOKEN, "--deadman-ms", str(DEADMAN_S * 1e3),
                       "--max-frame-kb", "64", log=log) as b:
        yield b


def raw(url: str):
    return connect(url, compression=None, open_timeout=5, close_timeout=1, max_size=None, proxy=None)


def hello(ws, token=TOKEN, role="control", protocol=PROTOCOL_VERSION) -> dict:
    ws.send(pack({"type": "hello", "protocol": protocol, "token": token, "role": role, "client": "test"}))
    return unpack(ws.recv(timeout=10))


def close_code(ws) -> int | None:
    """Wait for the server to close ``ws``; its close code."""
    try:
        while True:
            ws.recv(timeout=10)
    except ConnectionClosed as e:
        return e.rcvd.code if e.rcvd is not None else None


def test_handshake_carries_spec_cameras_rate(sim_bridge):
    with BridgeEnv(sim_bridge.url, TOKEN, timeout_s=20) as env:
        w = env.welcome
        assert w["protocol"] == PROTOCOL_VERSION and w["driver"] == "sim:stack_extract" and w["role"] == "control"
        assert env.spec.task == "stack_extract" and env.spec.action_names == ("x", "y", "z", "gripper")
        assert w["control_hz"] == env.spec.control_hz == 20.0
        assert w["deadman_s"] == pytest.approx(DEADMAN_S) and 0 < w["heartbeat_s"] < DEADMAN_S
        assert set(env.cameras) == {"left", "right", "wrist"}
        assert env.cameras["left"].K.shape == (3, 3) and env.cameras["left"].T_world_from_cam.shape == (4, 4)
        obs = env.reset(seed=3)
        H, W = env.spec.image_sizes["left"]
        assert obs.rgb.shape == (H, W, 3) and obs.rgb.dtype == np.uint8 and obs.depth.dtype == np.float32
        assert np.allclose(obs.camera.K, env.cameras["left"].K) and obs.extras["age_s"] >= 0
        obs2, info = env.step(np.array([*obs.state[:3], 0.0], np.float32))
        assert info.step == 1 and not info.done and obs2.state.shape == (4,)
        assert env.ping() < 5.0


def _controller_loop(url: str, stop: threading.Event, out: dict) -> None:
    try:
        with BridgeEnv(url, TOKEN, timeout_s=20) as env:
            obs = env.reset(seed=1)
            out["ready"].set()
            while not stop.is_set():
                obs, info = env.step(np.array([*obs.state[:3], 0.0], np.float32))
                out["steps"] += 1
                if info.done:
                    obs = env.reset(seed=2)
    except Exception as e:  # reported to the test
        out["error"] = f"{type(e).__name__}: {e}"
        out["ready"].set()


def test_bad_clients_are_rejected_while_a_controller_keeps_stepping(sim_bridge):
    url = sim_bridge.url
    stop = threading.Event()
    out = {"steps": 0, "error": None, "ready": threading.Event()}
    t = threading.Thread(target=_controller_loop, args=(url, stop, out), daemon=True)
    t.start()
    try:
        assert out["ready"].wait(30) and out["error"] is None
        before = out["steps"]
        # unauthenticated: wrong token, no token, a request before hello
        for token in ("wrong", "", None):
            with raw(url) as ws:
                r = hello(ws, token=token)
                assert r["type"] == "error" and r["code"] == "unauthorized"
                assert close_code(ws) == 1008
        with raw(url) as ws:
            ws.send(pack({"type": "step", "id": 1, "action": np.zeros(4, np.float32)}))
            assert unpack(ws.recv(timeout=10))["code"] == "unauthorized" and close_code(ws) == 1008
        # malformed: garbage bytes, a text frame, a bad array, before and after the handshake
        with raw(url) as ws:
            ws.send(b"\xc1\x00not msgpack")
            assert unpack(ws.recv(timeout=10))["code"] == "bad_frame" and close_code(ws) == 1007
        with raw(url) as ws:
            ws.send('{"type": "hello"}')
            assert close_code(ws) == 1007
        with raw(url) as ws:
            assert hello(ws, role="observe")["type"] == "welcome"
            ws.send(pack({"type": "observe", "id": 1}) + b"trailing")
            assert close_code(ws) == 1007
        with raw(url) as ws:
            assert hello(ws, role="observe")["type"] == "welcome"
            ws.send(b"\x82\xa4type\xa4step\xa6action\x83\xa6__nd__\xa7float32\xa5shape\x91\x04\xa4data\xc4\x03abc")
            assert close_code(ws) == 1007
        # oversized (the server accepts 64 KiB here)
        with raw(url) as ws:
            ws.send(b"\0" * (1 << 20))
            assert close_code(ws) == 1009
        with raw(url) as ws:
            assert hello(ws, role="observe")["type"] == "welcome"
            ws.send(pack({"type": "ping", "pad": b"x" * (100 << 10)}))
            assert close_code(ws) == 1009
        # a second controller is refused; an observer may look but not act
        with pytest.raises(BridgeRefused) as e:
            BridgeEnv(url, TOKEN)
        assert e.value.code == "busy"
        with pytest.raises(BridgeRefused) as e:
            BridgeEnv(url, "nope", role="observe")
        assert e.value.code == "unauthorized"
        with BridgeEnv(url, TOKEN, role="observe", timeout_s=20) as obs_env:
            assert obs_env.observe().rgb.ndim == 3
            with pytest.raises(BridgeRequestError) as e:
                obs_env.step(np.zeros(4, np.float32))
            assert e.value.code == "forbidden"
            st = obs_env.status()
            assert st["clients"] == 2 and st["rejected"] >= 9
        time.sleep(0.3)
        assert out["error"] is None and out["steps"] > before  # served throughout
    finally:
        stop.set()
        t.join(30)
    assert out["error"] is None


def test_quiet_client_gets_the_robot_stopped_by_the_deadman(sim_bridge):
    url = sim_bridge.url
    with raw(url) as ws, BridgeEnv(url, TOKEN, role="observe", timeout_s=20) as watcher:
        assert hello(ws)["type"] == "welcome"
        ws.send(pack({"type": "reset", "id": 1, "seed": 0}))
        r = unpack(ws.recv(timeout=30))
        assert r["type"] == "obs"
        state = r["obs"]["state"]
        ws.send(pack({"type": "step", "id": 2, "action": np.array([*state[:3], 0.0], np.float32)}))
        assert unpack(ws.recv(timeout=30))["type"] == "obs"
        stops0 = watcher.status()["stops"]
        t_quiet = time.monotonic()  # from now on this client sends nothing
        seen = None
        while time.monotonic() - t_quiet < DEADMAN_S + 3.0:
            st = watcher.status()
            if st["stops"] > stops0:
                seen = time.monotonic() - t_quiet
                break
            time.sleep(0.02)
        assert seen is not None, "the dead-man did not stop the robot"
        last = st["last_stop"]
        assert last["reason"] == "deadman" and st["held"] and not st["active"]
        # the server measured how long the client had been quiet when it stopped the robot
        assert DEADMAN_S <= last["quiet_s"] <= DEADMAN_S + 0.4  # checked every 10 ms; slack for a busy CI
        assert seen <= DEADMAN_S + 1.0
        # the quiet client is told, and its next step is refused until it releases
        ev = unpack(ws.recv(timeout=10))
        assert ev["type"] == "event" and ev["kind"] == "deadman"
        ws.send(pack({"type": "step", "id": 3, "action": np.array([*state[:3], 0.0], np.float32)}))
        assert unpack(ws.recv(timeout=10))["code"] == "held"
        ws.send(pack({"type": "release", "id": 4}))
        assert unpack(ws.recv(timeout=10))["type"] == "released"
        ws.send(pack({"type": "step", "id": 5, "action": np.array([*state[:3], 0.0], np.float32)}))
        assert unpack(ws.recv(timeout=30))["type"] == "obs"


# ---------------------------------------------------------------------------------- in-process


@pytest.fixture
def fake_server():
    drv = FakeDriver()
    with BridgeServer(drv, deadman_s=DEADMAN_S) as srv:
        yield srv, drv


def test_a_client_that_said_bye_has_let_go_of_the_robot_when_close_returns(fake_server):
    """close() says bye and waits for the bridge to release the robot before it closes, so a client
    that connects as controller right after close() returns is never refused as busy."""
    srv, drv = fake_server
    for i in range(4):
        env = BridgeEnv(srv.url, client=f"round-{i}")
        env.reset(seed=i)
        env.step(np.array([0, 0, 0.1, 0], np.float32))
        assert srv.status()["controller"] is not None
        env.close()
        assert srv.status()["controller"] is None  # no waiting: released before the close
    with BridgeEnv(srv.url) as env:  # and the next controller is welcome at once
        env.reset(seed=9)


def test_heartbeats_keep_an_idle_client_alive_and_a_stalled_one_held(fake_server):
    srv, drv = fake_server
    with BridgeEnv(srv.url, liveness_s=0.1) as env:
        obs = env.reset(seed=0)
        env.step(np.array([0, 0, 0.1, 0], np.float32))
        time.sleep(DEADMAN_S + 0.5)  # no calls for longer than liveness_s: heartbeats stop
        assert drv.stops and srv.stops[-1]["reason"] == "deadman"
        assert any(e["kind"] == "deadman" for e in env.events)
        with pytest.raises(BridgeHeld):
            env.step(np.array([0, 0, 0.1, 0], np.float32))
        env.release()
        env.step(np.array([0, 0, 0.1, 0], np.float32))
    # the server learns of the close on its own thread: connect again once it has let go of the robot
    assert wait_for(lambda: srv.status()["controller"] is None, timeout=5)
    with BridgeEnv(srv.url, liveness_s=10.0) as env:
        env.reset(seed=0)
        env.step(np.array([0, 0, 0.1, 0], np.float32))
        n = len(drv.stops)
        time.sleep(DEADMAN_S * 3)  # idle but alive: the heartbeats keep the dead-man fed
        assert len(drv.stops) == n
        obs, info = env.step(np.array([0.01, 0, 0.1, 0], np.float32))
        assert info.step == 2 and np.allclose(obs.state[:3], [0.01, 0, 0.1])
        time.sleep(0.3)
        # the age is what the driver reports plus the time since get_observation, not since the last step
        assert env.observe().extras["age_s"] < 0.25
    assert srv.stops[-1]["reason"] == "disconnect" or srv.stops[-1]["reason"] == "client"


def test_bad_actions_stop_the_robot_and_keep_the_session(fake_server):
    srv, drv = fake_server
    with BridgeEnv(srv.url) as env:
        env.reset()
        for bad in (np.array([0, np.nan, 0.1, 0]), np.zeros(3)):
            n = len(drv.stops)
            with pytest.raises(BridgeRequestError) as e:
                env.step(bad)
            assert e.value.code == "bad_request" and len(drv.stops) == n + 1
            assert srv.stops[-1]["reason"] == "bad_action"
        assert drv.actions == []  # nothing malformed reached the driver
        with pytest.raises(BridgeHeld) as e:  # the stop latched: a release (or reset) comes first
            env.step(np.array([0, 0, 0.1, 0], np.float32))
        assert e.value.latch == "bad_action"
        env.release()
        env.step(np.array([0, 0, 0.1, 0], np.float32))
        assert len(drv.actions) == 1
        t = env.hold()
        assert srv.stops[-1]["reason"] == "client" and t < 5.0


def test_stop_is_served_while_a_step_is_running():
    drv = FakeDriver(step_s=0.5)  # a slow robot command
    with BridgeServer(drv) as srv, BridgeEnv(srv.url) as env:
        env.reset()
        done: list[float] = []
        th = threading.Thread(target=lambda: (env.step(np.array([0, 0, 0.1, 0], np.float32)),
                                              done.append(time.monotonic())), daemon=True)
        th.start()
        time.sleep(0.1)
        t0 = time.monotonic()
        env.hold()  # the e-stop path: not queued behind the running step
        t1 = time.monotonic()
        th.join(5)
        # driver.stop() came at once, while the step ran (not after it) ...
        assert drv.stops and drv.stops[0] - t0 < 0.3 and drv.stops[0] < t0 + 0.4
        # ... and the acknowledgement only once that step had returned and been answered
        # (the driver's own clock: the client thread that appends to `done` may be scheduled after hold()
        # has returned, so its time says nothing about the order on the wire)
        assert done and drv.step_ends and drv.step_ends[0] <= t1 and env.last_stop["running"]["type"] == "step"
        assert env.last_stop["settle_ms"] > 100


def test_version_mismatch_and_non_loopback_without_token(fake_server):
    srv, _ = fake_server
    with raw(srv.url) as ws:
        r = hello(ws, token="", protocol=99)
        assert r["code"] == "version" and close_code(ws) == 1002
    with pytest.raises(ValueError, match="token"):
        BridgeServer(FakeDriver(), host="0.0.0.0")


def test_bridge_command_refuses_a_network_bind_without_token(monkeypatch):
    from workbench.rollout.cli import TOKEN_ENV, bridge

    monkeypatch.delenv(TOKEN_ENV, raising=False)
    with pytest.raises(SystemExit, match="--no-token is only allowed on loopback"):
        bridge(driver="sim:stack_extract", host="0.0.0.0", port=0, no_token=True)
    with pytest.raises(SystemExit, match="at most one of --token, --token-file and --no-token"):
        bridge(driver="sim:stack_extract", port=0, token="s3cret-token", no_token=True)
    with pytest.raises(SystemExit, match="driver"):
        bridge(driver="nonsense", port=0, no_token=True)


def test_a_silent_connection_is_closed_after_the_hello_timeout():
    with BridgeServer(FakeDriver(), hello_timeout_s=0.3) as srv, BridgeEnv(srv.url) as env:
        env.reset()
        with raw(srv.url) as ws:
            t = time.monotonic()
            assert unpack(ws.recv(timeout=5))["code"] == "handshake_timeout"
            assert close_code(ws) == 1008 and time.monotonic() - t < 3.0
        env.step(np.array([0, 0, 0.1, 0], np.float32))  # the other client was never disturbed
