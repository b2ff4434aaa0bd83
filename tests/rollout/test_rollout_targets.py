"""Rollout targets are restricted to the bridges the operator allowed (``--allow-bridge``, loopback
by default): refused before any connection, and failures to reach an allowed one all read alike."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import threading
import time

import pytest

from workbench.rollout import targets
from workbench.rollout.targets import AllowList, TargetRefused
from rollout_helpers import ROOT


@pytest.mark.parametrize("url", ["ws://127.0.0.1:8765", "ws://127.0.0.3:18999", "ws://localhost:9",
                                 "ws://LOCALHOST:9/", "ws://[::1]:8765/", "wss://127.0.0.1:1"])
def test_loopback_bridges_are_allowed_by_default(url):
    host, port = AllowList().check(url)
    assert port in (8765, 18999, 9, 1) and host in ("127.0.0.1", "127.0.0.3", "localhost", "::1")


@pytest.mark.parametrize("url, why", [
    ("ws://127.0.0.3:18999/any", "path"), ("ws://127.0.0.1:1/?a=b", "path"), ("ws://127.0.0.1:1#x", "path"),
    ("ws://u:p@127.0.0.1:1", "user"), ("ws://127.0.0.1", "port"), ("ws://127.0.0.1:0", "port"),
    ("ws://127.0.0.1:99999", "port"), ("http://127.0.0.1:1", "ws://"), ("ws://10.0.0.5:8765", "loopback"),
    ("ws://0.0.0.0:8765", "loopback"), ("ws://example.com:8765", "loopback"), ("ws://127.1:8765", "loopback"),
    ("ws://127.0.0.1:1 /x", "ws://"), ("ws://", "ws://")])
def test_everything_else_is_refused_by_default(url, why):
    with pytest.raises(TargetRefused, match=why):
        AllowList().check(url)


def test_a_list_allows_exactly_its_pairs():
    allow = AllowList.parse(["Robot-PC:8765", "[::1]:9000", "127.0.0.1:7000"])
    assert allow.check("ws://robot-pc:8765") == ("robot-pc", 8765)
    assert allow.check("wss://[0:0::1]:9000/") == ("::1", 9000)
    assert allow.check("ws://127.0.0.1:7000") == ("127.0.0.1", 7000)
    for url in ("ws://127.0.0.1:7001", "ws://robot-pc:8766", "ws://localhost:7000", "ws://127.0.0.2:7000"):
        with pytest.raises(TargetRefused, match="--allow-bridge"):
            allow.check(url)
    assert AllowList.parse([]) == AllowList() and "loopback" in AllowList().describe()


@pytest.mark.parametrize("spec", ["", "robot", "robot:", ":80", "robot:0", "robot:65536", "robot:x", "::1:80",
                                  "a b:80", "ws://x:80", "x/y:80", "u@x:80"])
def test_bad_allow_specs_are_errors(spec):
    with pytest.raises(ValueError, match="HOST:PORT"):
        AllowList.parse([spec])


# ---------------------------------------------------------------------------------- listeners


class Listener:
    """A TCP listener on 127.0.0.1 that is not a bridge: ``mode`` silent (accepts, says nothing),
    close (accepts and hangs up), http (answers every request with a 404)."""

    def __init__(self, mode: str):
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.mode, self.accepted, self._stop = mode, 0, threading.Event()
        self._conns: list[socket.socket] = []
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except OSError:
                continue
            self.accepted += 1
            if self.mode == "close":
                conn.close()
            elif self.mode == "http":
                conn.settimeout(2)
                try:
                    conn.recv(4096)
                    conn.sendall(b"HTTP/1.1 404 Not Found\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")
                except OSError:
                    pass
                conn.close()
            else:
                self._conns.append(conn)

    def close(self) -> None:
        self._stop.set()
        self._t.join(2)
        for c in self._conns:
            c.close()
        self.sock.close()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def api(tmp_path):
    from fastapi.testclient import TestClient

    from workbench.api import ApiConfig, create_app
    from workbench.rollout.service import service_for
    from workbench.session import Session

    session = Session([], [], data_roots=[tmp_path])
    before = targets.get_default()
    with TestClient(create_app(session, ApiConfig())) as client:
        yield client
    targets.set_default(before)
    service_for(session).close()


def test_api_refuses_targets_outside_the_list_before_connecting(api):
    r = api.post("/api/rollout/start", json={"env": "ws://127.0.0.3:18999/any"})
    assert r.status_code == 403 and "path" in r.json()["detail"]
    r = api.post("/api/rollout/start", json={"env": "ws://10.255.255.1:8765"})
    assert r.status_code == 403 and "loopback" in r.json()["detail"]
    bystander = Listener("silent")  # an open loopback port the operator did not list
    try:
        targets.set_default(["127.0.0.1:1"])
        t = time.monotonic()
        r = api.post("/api/rollout/start", json={"env": f"ws://127.0.0.1:{bystander.port}"})
        assert r.status_code == 403 and "--allow-bridge" in r.json()["detail"] and time.monotonic() - t < 2
        time.sleep(0.3)
        assert bystander.accepted == 0  # refused before any connection was made
    finally:
        bystander.close()
    assert api.get("/api/rollout/status").json()["state"] == "idle"


def test_failures_to_reach_an_allowed_target_do_not_tell_open_from_closed_ports(api):
    listeners = [Listener(m) for m in ("silent", "close", "http")]
    try:
        details = []
        for port in [free_port(), *(x.port for x in listeners)]:
            r = api.post("/api/rollout/start", json={"env": f"ws://127.0.0.1:{port}"})
            assert r.status_code == 400, r.text
            details.append(r.json()["detail"].replace(str(port), "PORT"))
        assert len(set(details)) == 1, details
        assert "cannot open" in details[0] and not re.search(r"refused|errno|timed out|404|handshake|http",
                                                             details[0], re.I)
        assert all(x.accepted >= 1 for x in listeners)  # they really were tried
    finally:
        for x in listeners:
            x.close()


def _workbench(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    exe = os.path.join(os.path.dirname(sys.executable), "workbench")
    return subprocess.run([exe, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "PYTHONUNBUFFERED": "1"})


def test_rollout_command_takes_the_allow_list():
    bystander = Listener("silent")
    try:
        for args, what in ((["--env", "ws://10.255.255.1:8765"], "loopback"),
                           (["--env", f"ws://127.0.0.1:{bystander.port}", "--allow-bridge", "127.0.0.1:1",
                             "--allow-bridge", "[::1]:2"], "--allow-bridge")):
            p = _workbench("rollout", "--policy", "expert", "--quiet", *args)
            assert p.returncode != 0 and "not allowed" in p.stderr and what in p.stderr, p.stderr
        assert bystander.accepted == 0
        p = _workbench("rollout", "--policy", "expert", "--allow-bridge", "nonsense")
        assert p.returncode != 0 and "HOST:PORT" in p.stderr
    finally:
        bystander.close()


def test_serve_takes_the_allow_list():
    import urllib.error
    import urllib.request

    p = _workbench("serve", "--allow-bridge", "robot", "--port", "0")
    assert p.returncode == 2 and "--allow-bridge" in p.stderr and "HOST:PORT" in p.stderr
    sys.path.insert(0, str(ROOT / "tests" / "app"))
    from servers import Served

    bystander = Listener("silent")
    try:
        with Served(["--no-warm", "--allow-bridge", "127.0.0.1:1", "--allow-bridge", "robot-pc:8765"]) as s:
            req = urllib.request.Request(f"{s.api}/api/rollout/start", method="POST",
                                         data=f'{{"env": "ws://127.0.0.1:{bystander.port}"}}'.encode(),
                                         headers={"Content-Type": "application/json"})
            with pytest.raises(urllib.error.HTTPError) as e:
                urllib.request.urlopen(req, timeout=30)
            assert e.value.code == 403 and b"--allow-bridge" in e.value.read()
        assert bystander.accepted == 0
    finally:
        bystander.close()
