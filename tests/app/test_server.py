"""``workbench serve`` as a real subprocess on ephemeral 127.0.0.1 ports."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from servers import Served

pytestmark = pytest.mark.slow


def test_serve_api_and_viewer(app_data):
    t0 = time.monotonic()
    with Served(["--policy", str(app_data["policies"] / "tiny_sp"), "--episodes", str(app_data["stack"]),
                 "--no-warm"]) as s:
        started = time.monotonic() - t0
        assert s.info["api"].startswith("http://127.0.0.1:") and s.info["viewer"].startswith("http://127.0.0.1:")
        h = httpx.get(s.api + "/api/health", timeout=30).json()
        assert h["status"] == "ok" and h["episodes"] == 3 and h["policies"] == 1
        r = httpx.post(s.api + "/api/diagnostics/saliency", json={"policy": "tiny_sp", "episode": "stack_extract:ep0"},
                       timeout=60)
        assert r.status_code == 200 and r.json()["grid"] == [4, 8]
        assert httpx.post(s.api + "/api/episodes", json={"path": "/etc"}, timeout=10).status_code == 403
        v = httpx.get(s.info["viewer"], timeout=10)
        assert v.status_code == 200 and "<html" in v.text.lower()
        assert httpx.get(s.api + "/docs", timeout=10).status_code == 200
    assert started < 60  # seconds, on a loaded 2-core machine; typically ~5
    assert s.proc.returncode is not None


def test_non_loopback_without_token_refuses():
    exe = Path(sys.executable).parent / "workbench"
    r = subprocess.run([str(exe), "serve", "--host", "0.0.0.0", "--port", "0"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "--token" in r.stderr
    r = subprocess.run([str(exe), "serve", "--host", "127.0.0.1", "--port", "0", "--token", "short"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2


def test_token_serving_and_empty_state(app_data, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with Served(["--episodes", str(empty), "--policy", str(tmp_path / "nope"), "--token", "tok-12345678",
                 "--data-root", str(tmp_path)]) as s:
        assert s.info["token_required"] and "tok-12345678" not in s.info["viewer"]  # never in a printed URL
        assert httpx.get(s.api + "/api/health", timeout=10).status_code == 401
        h = httpx.get(s.api + "/api/health", headers={"Authorization": "Bearer tok-12345678"}, timeout=10).json()
        assert h["episodes"] == 0 and h["policies"] == 0 and len(h["messages"]) == 2
        with httpx.Client(timeout=10) as c:  # ?token= -> cookie, and the same page without the token
            page = c.get(s.api + "/viewer/", params={"token": "tok-12345678"}, follow_redirects=True)
            assert page.status_code == 200 and "<html" in page.text.lower() and "token=" not in str(page.url)
        assert httpx.get(s.api + "/viewer/", timeout=10).status_code == 401
