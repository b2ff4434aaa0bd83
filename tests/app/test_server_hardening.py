"""A real ``workbench serve`` under attack and shutdown: the token stays out of URLs, logs and the
command line; viser admits only the token or the API's proxy and only its own origin; Host headers
are checked; a chunked body over the cap is cut off early; SIGTERM and SIGINT both clean up."""

from __future__ import annotations

import asyncio
from json import dumps as json_dumps
import os
import signal
import threading
import time

import httpx
import pytest
import viser
from servers import Served, chunked_upload
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidStatus

from workbench.viewer.wsclient import HeadlessViewer

pytestmark = pytest.mark.slow
TOKEN = "tok-hardening-1"


def _args(app_data, *more: str) -> list[str]:
    return ["--policy", str(app_data["policies"] / "tiny_sp"), "--episodes", str(app_data["stack"]), "--no-warm",
            *more]


async def _viewer_ws(url: str, headers: dict | None = None) -> str:
    """'open' when viser sends its first message, else how the connection ended."""
    try:
        async with connect(url, subprotocols=[f"viser-v{viser.__version__}"], additional_headers=headers or {},
                           open_timeout=20) as ws:
            await asyncio.wait_for(ws.recv(), 20)
            return "open"
    except ConnectionClosed as e:
        return f"closed {e.rcvd.code if e.rcvd else None}"
    except InvalidStatus as e:
        return f"http {e.response.status_code}"


def test_token_from_a_file_stays_out_of_urls_logs_and_command_line(app_data, tmp_path):
    tf = tmp_path / "token"
    tf.write_text(TOKEN + "\n")
    tf.chmod(0o600)
    with Served(_args(app_data, "--token-file", str(tf)), quiet=False) as s:  # with the access log
        assert s.info["token_required"]
        with open(f"/proc/{s.info['pid']}/cmdline", "rb") as f:
            assert TOKEN.encode() not in f.read()
        h = {"Authorization": f"Bearer {TOKEN}"}
        assert httpx.get(s.api + "/api/health", timeout=10).status_code == 401
        assert httpx.get(s.api + "/api/health", params={"token": TOKEN}, timeout=10).status_code == 200
        assert httpx.get(s.api + "/api/health", headers=h, timeout=10).json()["token_required"] is True
        # viser: nothing without the token or the proxy; the proxy works with the cookie
        vws = f"ws://127.0.0.1:{s.info['viewer_port']}"
        assert asyncio.run(_viewer_ws(vws)) == "closed 4403"
        assert asyncio.run(_viewer_ws(vws, h)) == "open"
        assert asyncio.run(_viewer_ws(vws, {**h, "Origin": "http://evil.example"})) == "closed 4403"
        proxy = s.api.replace("http://", "ws://") + "/viewer/ws"
        assert asyncio.run(_viewer_ws(proxy)) == "http 403"
        assert asyncio.run(_viewer_ws(proxy, {"Cookie": f"workbench_token={TOKEN}"})) == "open"
        time.sleep(0.5)
    out = "".join(s.lines)
    assert TOKEN not in out and "GET /api/health?token=*** HTTP/1.1" in out


def test_token_from_the_environment_and_a_warning_for_the_argument(app_data):
    with Served(_args(app_data), env={"WORKBENCH_TOKEN": TOKEN}) as s:
        assert s.info["token_required"]
        assert httpx.get(s.api + "/api/health", headers={"X-Workbench-Token": TOKEN}, timeout=10).status_code == 200


def test_with_token_viser_is_closed_and_the_token_stays_out_of_logs_and_urls(app_data):
    """The same with ``--token`` (the flag older setups use): it warns, and nothing leaks either."""
    with Served(_args(app_data, "--token", TOKEN), quiet=False) as s:
        vws = f"ws://127.0.0.1:{s.info['viewer_port']}"
        assert asyncio.run(_viewer_ws(vws)) == "closed 4403"  # no GUI for a client without the token
        assert httpx.get(s.api + "/api/health", params={"token": TOKEN}, timeout=10).status_code == 200
        links = httpx.get(s.api + "/api/links", headers={"X-Workbench-Token": TOKEN}, timeout=10).json()

        async def data_tab() -> list[str]:  # what the viewer's Data tab shows (its links)
            async with HeadlessViewer(f"{vws}/?token={TOKEN}") as v:
                await v.wait_markdown("landing page", timeout=120)
                return [c for c in v.markdown.values() if "landing page" in c]

        tab = asyncio.run(data_tab())
        assert tab and all(TOKEN not in c for c in tab), tab
        time.sleep(0.5)
    out = "".join(s.lines)
    assert "warning: --token puts the token on the command line" in out
    assert TOKEN not in out and TOKEN not in json_dumps(s.info)
    assert TOKEN not in json_dumps(links)


def test_host_and_origin_checks_on_both_servers(app_data):
    with Served(_args(app_data)) as s:
        r = httpx.get(s.api + "/api/health", headers={"Host": "rebound.example"}, timeout=10)
        assert r.status_code == 400 and "DNS rebinding" in r.json()["detail"]
        assert httpx.get(s.api + "/api/health", headers={"Origin": "http://evil.example"}, timeout=10).status_code == 403
        assert httpx.get(s.api + "/api/health", headers={"Origin": s.api}, timeout=10).status_code == 200
        vws = f"ws://127.0.0.1:{s.info['viewer_port']}"
        own = f"http://127.0.0.1:{s.info['viewer_port']}"
        assert asyncio.run(_viewer_ws(vws, {"Origin": own})) == "open"  # the viewer page's own origin
        assert asyncio.run(_viewer_ws(vws, {"Origin": "http://evil.example"})) == "closed 4403"
        assert asyncio.run(_viewer_ws(vws, {"Host": f"rebound.example:{s.info['viewer_port']}"})) == "closed 4403"


def test_allow_host_names_a_host(app_data):
    with Served(_args(app_data, "--allow-host", "lab.example")) as s:
        assert httpx.get(s.api + "/api/health", headers={"Host": "lab.example:1"}, timeout=10).status_code == 200
        assert httpx.get(s.api + "/api/health", headers={"Host": "other.example"}, timeout=10).status_code == 400


def test_a_chunked_body_over_the_cap_is_answered_before_it_is_read(app_data):
    with Served(_args(app_data)) as s:
        sent, answer = chunked_upload(s.info["api_port"], 64 << 20)
        assert answer.startswith(b"HTTP/1.1 413"), answer[:200]
        assert sent <= 16 << 20  # the server stopped reading at the cap (plus socket buffers)
        assert httpx.get(s.api + "/api/health", timeout=10).status_code == 200


def _children(pid: int) -> list[int]:
    out = []
    for p in os.listdir("/proc"):
        if p.isdigit():
            try:
                with open(f"/proc/{p}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        out.append(int(p))
            except OSError:
                pass
    return out


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_runs_the_clean_up_and_leaves_no_child(app_data, tmp_path, sig):
    """The signal arrives while the server has a child process (rerun, copying its web viewer): the
    server stops it, removes its temporary files, and exits 0."""
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    s = Served(_args(app_data), env={"TMPDIR": str(tmp)})
    try:
        pid = s.proc.pid  # the server process itself (the console script runs in it)
        rid = httpx.post(s.api + "/api/recordings", json={"policy": "tiny_sp", "episode": "stack_extract:ep0",
                                                          "stop": 1}, timeout=120).json()["id"]
        threading.Thread(target=lambda: httpx.get(f"{s.api}/api/recordings/{rid}/viewer", timeout=60),
                         daemon=True).start()
        end = time.monotonic() + 60
        kids: list[int] = []
        while not kids and time.monotonic() < end:
            kids = _children(pid)
            time.sleep(0.02)
        assert kids, "the server never started rerun"
        os.kill(pid, sig)
        assert s.proc.wait(timeout=60) == 0
    finally:
        s.stop()
    assert not any(_alive(k) for k in kids)
    assert not list(tmp.glob("workbench-rerun-web-*"))  # the clean-up ran
