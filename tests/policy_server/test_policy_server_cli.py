"""``stereopatch-policy-server`` as a process: the ready line, the token file, a server killed in the
middle of a request, and the package importing nothing of stereopatch or workbench."""

from __future__ import annotations

import ast
import json
import os
import signal
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import stereopatch_policy_server
from stereopatch_policy_server import protocol as P
from stereopatch_policy_server.client import PolicyClient
from stereopatch_policy_server.token import default_token_path
from policy_server_helpers import T, obs
from process_helpers import stop

HELPERS = str(Path(__file__).with_name("policy_server_helpers.py"))
PKG = Path(stereopatch_policy_server.__file__).parent


def _start(*args: str, env: dict | None = None) -> tuple[subprocess.Popen, dict]:
    p = subprocess.Popen([sys.executable, "-m", "stereopatch_policy_server", *args], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})})
    line = p.stdout.readline()
    if not line:
        p.wait(10)
        raise AssertionError(f"the server did not start: {p.stderr.read()}")
    return p, json.loads(line)


def test_ready_line_and_generated_token_file(tmp_path, rng):
    env = {"XDG_RUNTIME_DIR": str(tmp_path)}
    p, info = _start(f"{HELPERS}:linear", "--kwargs", '{"batched": false}', env=env)
    try:
        assert info["url"].startswith("ws://127.0.0.1:") and info["pid"] == p.pid and info["policy"] == "linear"
        assert "batched" not in info["capabilities"]
        port = int(info["url"].rsplit(":", 1)[1])
        tf = Path(info["token_file"])
        assert tf == tmp_path / "workbench" / f"policy-{port}.token"
        assert stat.S_IMODE(tf.stat().st_mode) == 0o600 and stat.S_IMODE(tf.parent.stat().st_mode) == 0o700
        token = tf.read_text().strip()
        with PolicyClient(info["url"], token=token) as c:
            assert c.infer([obs(rng)])[0].shape == (1, T, 3)
        with pytest.raises(P.ProtocolError, match="unauthorized"):
            PolicyClient(info["url"], token="not-the-token")
        os.environ["XDG_RUNTIME_DIR"], old = str(tmp_path), os.environ.get("XDG_RUNTIME_DIR")
        try:  # a loopback client finds the port's default token file by itself
            assert default_token_path(port) == tf
            with PolicyClient(info["url"]) as c:
                c.reset()
        finally:
            if old is None:
                os.environ.pop("XDG_RUNTIME_DIR")
            else:
                os.environ["XDG_RUNTIME_DIR"] = old
    finally:
        stop(p)
    assert p.returncode == 0 and not tf.exists()  # removed when the server stops


def test_token_file_option_and_refusals(tmp_path):
    tf = tmp_path / "t.token"
    p, info = _start(f"{HELPERS}:linear", "--token-file", str(tf))
    stop(p)
    assert info["token_file"] == str(tf) and tf.exists()  # a token file that was asked for is kept
    tf.chmod(0o644)
    r = subprocess.run([sys.executable, "-m", "stereopatch_policy_server", f"{HELPERS}:linear", "--token-file",
                        str(tf)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "open to other users" in r.stderr and "Traceback" not in r.stderr
    for args, words in [(["--no-token", "--host", "0.0.0.0"], "loopback only"),
                        (["--kwargs", "[1]"], "must be a JSON map"),
                        (["--kwargs", '{"nope": 1}'], "unexpected keyword argument"),
                        (["--port", "-5", "--no-token"], "")]:
        r = subprocess.run([sys.executable, "-m", "stereopatch_policy_server", f"{HELPERS}:linear", *args],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and words in r.stderr and "Traceback" not in r.stderr, r.stderr
    r = subprocess.run([sys.executable, "-m", "stereopatch_policy_server", "no_such_module_xyz:f", "--no-token"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "cannot import 'no_such_module_xyz'" in r.stderr


def test_server_killed_mid_request_gives_one_clear_error(rng):
    p, info = _start(f"{HELPERS}:linear", "--kwargs", '{"delay_s": 3.0}', "--no-token")
    try:
        c = PolicyClient(info["url"], timeout_s=20)
        threading.Timer(0.5, lambda: os.kill(p.pid, signal.SIGKILL)).start()
        t0 = time.monotonic()
        with pytest.raises(P.ProtocolError) as e:
            c.infer([obs(rng)])
        assert time.monotonic() - t0 < 3.0  # at once, not after the inference or the timeout
        assert e.value.code == "connection_lost" and "went away during infer" in e.value.message
        with pytest.raises(P.ProtocolError) as e2:  # and the client says so again, without hanging
            c.infer([obs(rng)])
        assert e2.value.code == "connection_lost" and "is closed" in e2.value.message
        c.close()
    finally:
        p.wait(10)


def test_the_package_imports_nothing_of_stereopatch_or_workbench():
    code = ("import sys, stereopatch_policy_server as s, stereopatch_policy_server.protocol, "
            "stereopatch_policy_server.adapter, stereopatch_policy_server.server, stereopatch_policy_server.client, "
            "stereopatch_policy_server.token, stereopatch_policy_server.cli, stereopatch_policy_server.torch_module as t\n"
            "t.example()\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('stereopatch', 'workbench'))\n"
            "print(len([m for m in sys.modules if m.startswith('stereopatch_policy_server')]), bad)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       cwd=str(PKG.parent), env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr
    n, bad = r.stdout.split(" ", 1)
    assert int(n) >= 8 and bad.strip() == "[]"
    # anywhere: nothing of stereopatch or workbench; at import time: the standard library, numpy,
    # msgpack, websockets; a framework (torch, lerobot, ...) only lazily, inside the functions that use it
    top_allowed = set(sys.stdlib_module_names) | {"numpy", "msgpack", "websockets"}
    files = sorted(PKG.glob("*.py"))
    assert len(files) >= 8
    for f in files:
        tree = ast.parse(f.read_text(), str(f))
        top_level = {id(n) for n in tree.body} | {id(n) for t in tree.body if isinstance(t, ast.Try)
                                                   for n in t.body}
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                tops = [a.name.split(".")[0] for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                tops = [(node.module or "").split(".")[0]]
            else:
                continue
            for top in tops:
                assert top not in ("stereopatch", "workbench"), f"{f.name}:{node.lineno} imports {top}"
                if id(node) in top_level:
                    assert top in top_allowed, f"{f.name}:{node.lineno} imports {top} at import time"
    toml = (PKG.parent / "pyproject.toml").read_text()
    assert 'dependencies = ["numpy>=1.24", "msgpack>=1.0", "websockets>=13"]' in toml


def test_a_connection_without_hello_is_closed_with_unauthorized():
    from websockets.sync.client import connect

    from stereopatch_policy_server.server import serve
    from policy_server_helpers import LinearAdapter

    with serve(LinearAdapter(), hello_timeout_s=0.5) as srv:
        ws = connect(srv.url)
        t0 = time.monotonic()
        r = P.unpack(ws.recv(timeout=10))
        assert (r["code"], r["fatal"]) == ("unauthorized", True) and "no hello within 0.5 s" in r["message"]
        assert time.monotonic() - t0 < 5
        ws.close()
