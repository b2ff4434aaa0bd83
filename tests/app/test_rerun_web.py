"""rerun's web viewer (workbench/rerun_web.py): copied out of the rerun binary once by one short-lived
process with analytics off, then served by the API under a same-origin-only policy."""

from __future__ import annotations

import json
import os
import subprocess

import pytest
from fastapi.testclient import TestClient

from workbench.access import AccessPolicy
from workbench.api import ApiConfig, create_app
from workbench.rerun_web import CSP, RerunWebViewer, quiet_env, rerun_cli

pytestmark = pytest.mark.slow
EP = "stack_extract:ep0"


def _rerun_children() -> list[int]:
    """Live processes whose parent is this test process and whose command is the rerun binary."""
    exe = rerun_cli()
    out = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            with open(f"/proc/{pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            if int(fields[1]) == os.getpid() and fields[0] != "Z" and os.readlink(f"/proc/{pid}/exe") == exe:
                out.append(int(pid))
        except OSError:
            continue
    return out


def test_analytics_off_and_no_token_in_rerun_env(tmp_path, monkeypatch):
    monkeypatch.setenv("WORKBENCH_TOKEN", "tok-should-not-leak")
    env = quiet_env(tmp_path)
    assert "WORKBENCH_TOKEN" not in env
    r = subprocess.run([rerun_cli(), "analytics", "config"], env=env, capture_output=True, text=True, timeout=60)
    cfg = json.loads(r.stdout[r.stdout.index("{"):r.stdout.rindex("}") + 1])
    assert cfg["analytics_enabled"] is False and cfg["config_file_path"].startswith(str(tmp_path))


def test_one_short_lived_process_serves_every_recording(session):
    """Many recordings, many viewer requests: one rerun process in all, and none left running."""
    app = create_app(session, ApiConfig(rerun_viewer=(v := RerunWebViewer())))
    try:
        with TestClient(app, base_url="http://127.0.0.1:8000") as c:
            ids = []
            for ep in (EP, "stack_extract:ep1"):
                r = c.post("/api/recordings", json={"policy": "tiny_sp", "episode": ep, "stop": 1})
                assert r.status_code == 201, r.text
                ids.append(r.json()["id"])
            urls = []
            for rid in ids * 2:
                r = c.get(f"/api/recordings/{rid}/viewer", params={"json": "true"})
                assert r.status_code == 200, r.text
                urls.append(r.json()["url"])
                assert _rerun_children() == [] and not v.running
            assert v.starts == 1
            assert urls[0].startswith("/rerun/?url=http%3A%2F%2F127.0.0.1%3A8000%2Fapi%2Frecordings%2F")
            assert urls[0] != urls[1] and "key" not in urls[0]  # no token: no key
            page = c.get("/rerun/")
            assert page.status_code == 200 and page.headers["content-security-policy"] == CSP
            assert "connect-src 'self'" in CSP and "re_viewer.js" in page.text
            wasm = c.get("/rerun/re_viewer_bg.wasm")
            assert wasm.headers["content-type"] == "application/wasm" and wasm.content[:4] == b"\0asm"
            assert c.get("/rerun/..%2Fetc%2Fpasswd").status_code == 404
            assert c.get("/rerun/other.js").status_code == 404
            folder = v.folder()
    finally:
        v.stop()
    assert not folder.exists()


def test_token_server_adds_the_download_key(session):
    access = AccessPolicy(token="tok-12345678")
    app = create_app(session, ApiConfig(access=access, rerun_viewer=(v := RerunWebViewer())))
    try:
        with TestClient(app, base_url="http://127.0.0.1:8000", headers={"Authorization": "Bearer tok-12345678"}) as c:
            rid = c.post("/api/recordings", json={"policy": "tiny_sp", "episode": EP, "stop": 1}).json()["id"]
            r = c.get(f"/api/recordings/{rid}/viewer", follow_redirects=False)
            assert r.status_code == 303
            assert r.headers["location"].endswith(f".rrd%3Fkey%3D{access.recording_key(rid)}")
    finally:
        v.stop()
