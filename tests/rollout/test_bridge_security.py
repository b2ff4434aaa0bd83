"""No web page may drive the robot bridge, a token is required by default, ``stopped`` comes after
the running step, and pick_place reset options are checked.

Real ``workbench bridge`` subprocesses on 127.0.0.1 (the documented default command, and a fast
driver class for the command-line cases) and in-process servers; every socket operation has a
timeout. The WebSocket upgrades are written by hand so that the headers are exactly the ones a
browser (or an attacker) would send.
"""

from __future__ import annotations

import os
import socket
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from workbench.rollout.bridge import BridgeEnv, BridgeRefused, BridgeServer
from workbench.rollout.codec import pack, unpack
from rollout_helpers import ROOT, BridgeProcess, FakeDriver, RawBridge, wait_for

HERE = Path(__file__).resolve().parent
FAST = ("--driver", "rollout_helpers:FakeDriver", "--deadman-ms", "10000")  # the command-line path without a simulator; a
# long dead-man timer, so a starved test process between two calls does not find the robot held
FAST_ENV = {"PYTHONPATH": os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")])}
A = np.array([0.0, 0.0, 0.1, 0.0], np.float32)


def upgrade(url: str, headers: list[tuple[str, str]]) -> tuple[int, str]:
    """Send a WebSocket upgrade with exactly ``headers`` (Host included); (HTTP status, body)."""
    hostport = url.split("//", 1)[1]
    host, port = hostport.rsplit(":", 1)
    lines = ["GET / HTTP/1.1", *[f"{k}: {v}" for k, v in headers], "Upgrade: websocket", "Connection: Upgrade",
             "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==", "Sec-WebSocket-Version: 13", "", ""]
    with socket.create_connection((host, int(port)), timeout=5) as s:
        s.sendall("\r\n".join(lines).encode())
        buf = b""
        while b"\r\n\r\n" not in buf:
            chunk = s.recv(4096)
            if not chunk:
                break
            buf += chunk
        head, _, body = buf.partition(b"\r\n\r\n")
        status = int(head.split(b" ", 2)[1])
        if status != 101:
            n = next((int(ln.split(b":", 1)[1]) for ln in head.split(b"\r\n")
                      if ln.lower().startswith(b"content-length:")), 0)
            while len(body) < n:
                chunk = s.recv(4096)
                if not chunk:
                    break
                body += chunk
        return status, body.decode(errors="replace")


def hello(ws, token) -> dict:
    ws.send(pack({"type": "hello", "protocol": 1, "token": token, "role": "control", "client": "test"}))
    return unpack(ws.recv(timeout=10))


def close_code(ws) -> int | None:
    from websockets.exceptions import ConnectionClosed

    try:
        while True:
            ws.recv(timeout=10)
    except ConnectionClosed as e:
        return e.rcvd.code if e.rcvd is not None else None


@pytest.fixture(scope="module")
def sim_bridge(tmp_path_factory):
    """``workbench bridge --driver sim:stack_extract``: the documented default (a token is generated)."""
    with BridgeProcess("--driver", "sim:stack_extract", "--deadman-ms", "5000",
                       log=tmp_path_factory.mktemp("bridge") / "bridge.log") as bp:
        yield bp


# ------------------------------------------------------------------------- who may connect


def test_web_pages_and_foreign_hosts_are_refused_before_any_frame(sim_bridge):
    url = sim_bridge.url
    hp = url.split("//", 1)[1]
    port = hp.rsplit(":", 1)[1]
    cases = [  # (headers, HTTP status, what the refusal says)
        ([("Host", hp), ("Origin", "http://evil.example")], 403, "cross-origin request from http://evil.example"),
        ([("Host", hp), ("Origin", "null")], 403, "pages without an origin"),
        ([("Host", hp), ("Origin", f"http://127.0.0.1:{int(port) + 1}")], 403, "cross-origin"),  # another port
        ([("Host", f"evil.example:{port}")], 400, "DNS rebinding"),
        ([("Host", f"evil.example:{port}"), ("Origin", f"http://evil.example:{port}")], 400, "DNS rebinding"),
        ([("Host", hp), ("Host", hp)], 400, "bad Host header"),
        ([("Host", hp), ("Origin", f"http://{hp}"), ("Origin", f"http://{hp}")], 403, "malformed Origin"),
    ]
    for headers, status, why in cases:
        got, body = upgrade(url, headers)
        assert got == status and why in body and body.startswith("robot bridge: "), (headers, got, body)
    # the same through a real WebSocket client: refused with the status, never a welcome
    for origin in ("http://evil.example", "null"):
        with pytest.raises(InvalidStatus) as e:
            connect(url, origin=origin, open_timeout=5, proxy=None)
        assert e.value.response.status_code == 403
    # the client of the workbench reports it as no bridge (it sends no Origin: it is let in)
    with BridgeEnv(url, sim_bridge.token, role="observe", timeout_s=30) as watcher:
        st = watcher.status()
        assert st["rejected"] >= len(cases) + 2 and st["steps"] == 0 and st["stops"] == 0


def test_the_token_is_required_by_default_and_a_loopback_origin_with_it_is_let_in(sim_bridge):
    url = sim_bridge.url
    port = url.rsplit(":", 1)[1]
    assert sim_bridge.token and "token required (generated)" in sim_bridge.printed
    for token in ("", None, "wrong-token-12345", sim_bridge.token + "x"):
        with connect(url, open_timeout=5, proxy=None) as ws:
            r = hello(ws, token)
            assert r["type"] == "error" and r["code"] == "unauthorized" and r["fatal"], r
            assert close_code(ws) == 1008
    with pytest.raises(BridgeRefused) as e:
        BridgeEnv(url, "wrong-token-12345")
    assert e.value.code == "unauthorized"
    # the right token from a page of the bridge's own origin (and under localhost) is accepted
    for host in ("127.0.0.1", "localhost"):
        u = f"ws://{host}:{port}"
        with connect(u, origin=f"http://{host}:{port}", open_timeout=5, proxy=None) as ws:
            assert hello(ws, sim_bridge.token)["type"] == "welcome"
            ws.send(pack({"type": "reset", "id": 1, "seed": 0}))
            r = unpack(ws.recv(timeout=60))
            assert r["type"] == "obs" and r["id"] == 1
            ws.send(pack({"type": "step", "id": 2, "action": np.array([*r["obs"]["state"][:3], 0.0], np.float32)}))
            assert unpack(ws.recv(timeout=60))["type"] == "obs"
            ws.send(pack({"type": "bye"}))


def test_the_generated_token_file_is_private_printed_read_by_clients_and_removed(monkeypatch, tmp_path):
    bp = BridgeProcess(*FAST, env=FAST_ENV, log=tmp_path / "bridge.log")
    try:
        port = int(bp.url.rsplit(":", 1)[1])
        path = Path(bp._rundir) / "workbench" / f"bridge-{port}.token"
        assert bp.token_file == path and path.is_file()
        assert stat.S_IMODE(path.stat().st_mode) == 0o600
        assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
        lines = bp.printed.splitlines()
        assert "serving fake on ws://" in lines[0] and "token required (generated)" in lines[0]  # URL line first
        assert lines[1].startswith(f"bridge: token in {path} (mode 0600") and bp.token not in bp.printed
        assert len(bp.token) >= 24
        # a client on this machine finds it by itself (same runtime folder): BridgeEnv and `workbench rollout`
        monkeypatch.setenv("XDG_RUNTIME_DIR", bp._rundir)
        monkeypatch.delenv("WORKBENCH_BRIDGE_TOKEN", raising=False)
        with BridgeEnv(bp.url) as env:
            assert env.welcome["type"] == "welcome"
            env.reset()
            env.step(A)
    finally:
        bp.stop()
    assert not path.exists()  # removed with the bridge


def test_workbench_rollout_needs_the_token_and_reads_it_from_a_file(sim_bridge, tmp_path):
    env_vars = {**os.environ, "XDG_RUNTIME_DIR": str(tmp_path)}  # not the bridge's runtime folder
    env_vars.pop("WORKBENCH_BRIDGE_TOKEN", None)
    cmd = [sys.executable, "-m", "workbench.cli", "rollout", "--policy", "expert", "--env", sim_bridge.url,
           "--episodes", "1", "--max-steps", "3", "--rate", "0", "--quiet"]
    r = subprocess.run(cmd, cwd=ROOT, env=env_vars, capture_output=True, text=True, timeout=180)
    assert r.returncode == 1 and "unauthorized" in r.stderr and "missing or wrong token" in r.stderr, r.stderr
    r = subprocess.run([*cmd, "--token-file", str(sim_bridge.token_file)], cwd=ROOT, env=env_vars,
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr


def test_no_token_only_on_loopback_and_token_sources(tmp_path, monkeypatch):
    from workbench.rollout.cli import bridge

    monkeypatch.delenv("WORKBENCH_BRIDGE_TOKEN", raising=False)
    with pytest.raises(SystemExit, match="--no-token is only allowed on loopback"):
        bridge(driver="sim:stack_extract", host="0.0.0.0", port=0, no_token=True)
    with pytest.raises(SystemExit, match="--no-token is only allowed on loopback"):
        bridge(driver="sim:stack_extract", host="192.168.1.5", port=0, no_token=True)
    with pytest.raises(SystemExit, match="at least 8 characters"):
        bridge(driver="rollout_helpers:FakeDriver", port=0, token="short")
    loose = tmp_path / "loose.token"
    loose.write_text("a-long-enough-token\n")
    loose.chmod(0o644)
    with pytest.raises(SystemExit, match="open to other users .*chmod 600"):
        bridge(driver="rollout_helpers:FakeDriver", port=0, token_file=str(loose))
    # --no-token on loopback serves without one, and says so
    with BridgeProcess(*FAST, "--no-token", env=FAST_ENV, log=tmp_path / "b1.log") as bp:
        assert "token off (--no-token" in bp.printed and bp.token_file is None
        assert not (Path(bp._rundir) / "workbench").exists()
        with RawBridge(bp.url) as c:
            assert c.welcome["type"] == "welcome"
    # --token-file that does not exist: a token is generated there (0600) and kept after the bridge
    tf = tmp_path / "keys" / "bridge.token"
    with BridgeProcess(*FAST, "--token-file", str(tf), env=FAST_ENV, log=tmp_path / "b2.log") as bp:
        assert bp.token_file == tf and stat.S_IMODE(tf.stat().st_mode) == 0o600
        with BridgeEnv(bp.url, token_file=str(tf)) as env:
            env.reset()
        with pytest.raises(BridgeRefused):
            BridgeEnv(bp.url, "not-the-token")
    assert tf.is_file()
    # an existing private file is read, not replaced; the environment variable also works
    tok = tf.read_text().strip()
    with BridgeProcess(*FAST, "--token-file", str(tf), env=FAST_ENV, log=tmp_path / "b3.log") as bp:
        assert f"token required (from {tf})" in bp.printed and tf.read_text().strip() == tok
        monkeypatch.setenv("WORKBENCH_BRIDGE_TOKEN", tok)
        with BridgeEnv(bp.url) as env:
            env.reset()


def test_the_server_class_checks_origin_too_and_names_can_be_allowed(monkeypatch, tmp_path):
    monkeypatch.delenv("WORKBENCH_BRIDGE_TOKEN", raising=False)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))  # no token file of an earlier bridge on this port
    with BridgeServer(FakeDriver(), token="in-process-token", allow_hosts=("robot.lab",)) as srv:
        port = srv.port
        assert upgrade(srv.url, [("Host", f"robot.lab:{port}")])[0] == 101
        assert upgrade(srv.url, [("Host", f"other.lab:{port}")])[0] == 400
        assert upgrade(srv.url, [("Host", f"robot.lab:{port}"), ("Origin", f"http://robot.lab:{port}")])[0] == 101
        assert upgrade(srv.url, [("Host", f"robot.lab:{port}"), ("Origin", "http://evil.example")])[0] == 403
        with BridgeEnv(f"ws://localhost:{port}", "in-process-token") as env:  # localhost: always allowed
            env.reset()
        # a client that reaches it by a name not allowed hears why (and what to do), not "no bridge"
        name_url = f"ws://name.invalid:{port}"
        import websockets.sync.client as wsc

        real = wsc.connect  # the name resolves nowhere: the real client, its socket opened to 127.0.0.1
        monkeypatch.setattr(wsc, "connect", lambda uri, **kw: real(
            uri, sock=socket.create_connection(("127.0.0.1", port), timeout=5), **kw))
        with pytest.raises(BridgeRefused) as e:
            BridgeEnv(name_url, "in-process-token")
        assert e.value.code == "host" and "--allow-host name.invalid" in str(e.value)
        with BridgeEnv(f"ws://robot.lab:{port}", "in-process-token") as env:  # the allowed name
            env.reset()
        monkeypatch.setattr(wsc, "connect", real)
        with pytest.raises(BridgeRefused):
            BridgeEnv(srv.url)  # no token given, none in the environment or a file: refused
    with BridgeServer(FakeDriver()) as srv:  # the class without a token (the command's --no-token)
        port = srv.port
        assert upgrade(srv.url, [("Host", f"127.0.0.1:{port}"), ("Origin", "http://evil.example")])[0] == 403
        assert upgrade(srv.url, [("Host", f"evil.example:{port}")])[0] == 400
    with pytest.raises(ValueError, match="at least 8 characters"):
        BridgeServer(FakeDriver(), token="short")


# ------------------------------------------------------------------- stopped comes last


class SlowDriver(FakeDriver):
    """A robot whose every command takes ``step_s``; ``started`` is set when one begins."""

    def __init__(self, step_s: float):
        super().__init__()
        self.slow_s = step_s
        self.started = threading.Event()
        self.ended: list[float] = []

    def send_action(self, action):
        self.started.set()
        time.sleep(self.slow_s)
        out = super().send_action(action)
        self.ended.append(time.monotonic())
        return out


def _queued_steps_then_stop(c: RawBridge, started: threading.Event | None, first: int) -> tuple[list[dict], list[dict]]:
    """Reset, 7 queued steps, stop (once a step runs, when ``started`` is given); the frames up to
    ``stopped`` and those that come in the 0.3 s after it."""
    state = c.call({"type": "reset", "id": first, "seed": 0}, timeout=60)["obs"]["state"]
    a = np.array([*state[:3], 0.0], np.float32)
    if started is not None:
        started.clear()
    for i in range(7):
        c.send({"type": "step", "id": first + 1 + i, "action": a})
    if started is not None:
        assert started.wait(10)
    c.send({"type": "stop", "id": first + 99})
    before = c.frames_until(first + 99, timeout=60)
    after: list[dict] = []
    end = time.monotonic() + 0.3
    while time.monotonic() < end:
        try:
            after.append(c.recv(timeout=max(0.01, end - time.monotonic())))
        except TimeoutError:
            break
    return before, after


def _check_order(before: list[dict], after: list[dict], first: int) -> dict:
    stopped = before[-1]
    assert stopped["type"] == "stopped" and stopped["id"] == first + 99
    assert [m for m in after if m["type"] != "event"] == [], after  # nothing after stopped
    replies = {m["id"]: m for m in before[:-1]}
    assert set(replies) == set(range(first + 1, first + 8)), replies  # every step answered before stopped
    ran = sorted(i for i, m in replies.items() if m["type"] == "obs")
    assert ran == list(range(first + 1, first + 1 + len(ran)))  # the steps done before the stop, in order
    assert all(m["code"] == "cancelled" for m in replies.values() if m["type"] != "obs")
    assert sorted(stopped["cancelled"]) == [i for i in replies if replies[i]["type"] != "obs"
                                            and i != (stopped["running"] or {}).get("id")]
    run = stopped["running"]
    if run is not None:  # the step the worker was serving: answered before stopped
        assert run["type"] == "step" and run["id"] in replies
        if replies[run["id"]]["type"] == "obs":  # it ran: the last one that did, stopped again after it
            assert run["id"] == ran[-1] and replies[run["id"]]["preempted"]
    return stopped


def test_stopped_comes_after_the_running_step_and_names_it():
    drv = SlowDriver(step_s=0.15)
    with BridgeServer(drv, deadman_s=5.0) as srv, RawBridge(srv.url) as c:
        for k in range(6):
            first = 1000 * (k + 1)
            before, after = _queued_steps_then_stop(c, drv.started, first)
            stopped = _check_order(before, after, first)
            assert stopped["running"] == {"id": first + 1, "type": "step"}  # a step was running: that one
            assert stopped["settle_ms"] > 0 and sorted(stopped["cancelled"]) == list(range(first + 2, first + 8))
            obs = next(m for m in before if m["type"] == "obs" and m["id"] == first + 1)
            assert obs["preempted"]
            assert len(drv.ended) == k + 1  # one command per round reached the driver
            assert c.call({"type": "step", "id": first + 200, "action": A})["code"] == "held"


def test_stopped_comes_last_through_the_real_bridge_under_repetition(sim_bridge):
    """The reported case: hello, reset, 7 queued steps, stop; six rounds on the simulator."""
    with RawBridge(sim_bridge.url, sim_bridge.token) as c:
        for k in range(6):
            first = 1000 * (k + 1)
            _check_order(*_queued_steps_then_stop(c, None, first), first)
        assert c.call({"type": "status", "id": 1})["latch"] == "stop"


def test_a_driver_that_does_not_return_gets_unsettled_not_stopped():
    drv = SlowDriver(step_s=1.5)
    with BridgeServer(drv, deadman_s=5.0, settle_timeout_s=0.3) as srv, RawBridge(srv.url) as c:
        c.call({"type": "reset", "id": 1})
        c.send({"type": "step", "id": 2, "action": A})
        assert drv.started.wait(5)
        r = c.call({"type": "stop", "id": 3}, timeout=10)
        assert r["type"] == "error" and r["code"] == "unsettled" and not r["fatal"]
        assert r["running"] == {"id": 2, "type": "step"} and r["latch"] == "stop"
        assert "has not returned after 0.3 s" in r["message"]
        assert c.call({"type": "status", "id": 4}, timeout=10)["latch"] == "stop"
        got = c.replies({2}, timeout=10)  # the step ends later and says it was preempted
        assert got[2]["type"] == "obs" and got[2]["preempted"]


# ------------------------------------------------------------------- pick_place reset options

BAD_OPTIONS = [
    ({"position": [1e9, 1e9]}, "outside the workspace"),
    ({"position": [float("nan"), 0.0]}, "position must be finite"),
    ({"position": [float("inf"), 0.0]}, "position must be finite"),
    ({"position": [0.1]}, "two numbers"),
    ({"position": [0.1, 0.0, 0.0]}, "two numbers"),
    ({"position": "0.1,0"}, "two numbers"),
    ({"position": [True, 0.0]}, "two numbers"),
    ({"position": [0.3, 0.0]}, "outside the workspace"),
    ({"anchor": -1}, "anchor must be an integer in 0..8, got -1"),
    ({"anchor": 9}, "anchor must be an integer in 0..8, got 9"),
    ({"anchor": 1.0}, "anchor must be an integer"),
    ({"anchor": True}, "anchor must be an integer"),
    ({"anchor": 2, "position": [0.0, 0.0]}, "position or anchor, not both"),
    ({"split": "nowhere"}, "split must be one of"),
    ({"split": 3}, "split must be a string"),
    ({"positon": [0.0, 0.0]}, "unknown reset option(s) positon"),
]


def test_pick_place_reset_options_are_validated():
    from stereopatch.envs import make_env

    env = make_env("pick_place", render=False)
    try:
        for opts, msg in BAD_OPTIONS:
            with pytest.raises(ValueError) as e:
                env.reset(0, options=opts)
            assert msg in str(e.value) and str(e.value).startswith("pick_place: "), (opts, str(e.value))
        # valid options place the object where they say (the cube's centre, half a cube above the table)
        env.reset(0, options={"anchor": 4})
        assert np.allclose(env.task_state()["object_pos"][:2], env.anchors[4], atol=2e-3)
        env.reset(0, options={"position": [0.05, -0.02]})
        st = env.task_state()
        assert np.allclose(st["object_pos"][:2], [0.05, -0.02], atol=2e-3) and st["position_kind"] == "given"
        env.reset(0, options={"anchor": np.int64(8), "split": "seen"})  # as recorded episodes replay them
        assert np.allclose(env.task_state()["object_pos"][:2], env.anchors[8], atol=2e-3)
        env.reset(1, options={"split": "held_out"})
        assert env.task_state()["split"] == "heldout"
    finally:
        env.close()


def test_pick_place_reset_options_through_the_bridge_are_refused_before_anything_moves():
    from workbench.rollout.drivers import SimDriver

    drv = SimDriver("pick_place", render=False)
    try:
        with BridgeServer(drv, deadman_s=5.0) as srv, RawBridge(srv.url) as c:
            for i, (opts, msg) in enumerate(BAD_OPTIONS[:3] + BAD_OPTIONS[8:9]):  # the reported ones
                r = c.call({"type": "reset", "id": i, "seed": 0, "options": opts}, timeout=60)
                assert r["type"] == "error" and r["code"] == "bad_request" and not r["fatal"], r
                assert r["message"].startswith("reset: pick_place: ") and msg in r["message"], r
            st = c.call({"type": "status", "id": 50})
            assert st["stops"] == 0 and st["latch"] is None and not st["active"]  # refused, not a driver fault
            r = c.call({"type": "reset", "id": 51, "seed": 0, "options": {"position": [0.05, -0.02]}}, timeout=60)
            assert r["type"] == "obs"
            pos = r["info"]["extras"]["task_state"]["object_pos"]
            assert np.allclose(np.asarray(pos)[:2], [0.05, -0.02], atol=2e-3)
    finally:
        drv.close()
