"""Access checks of the API (workbench/access.py, workbench/api/auth.py): Host allow-list against DNS
rebinding, Origin / Sec-Fetch-Site checks, the token and its cookie, per-recording download keys, the
body cap for chunked bodies, slow bodies, log redaction."""

from __future__ import annotations

import asyncio

import pytest
from fastapi.testclient import TestClient

from workbench.access import AccessPolicy, redact, split_host, token_of
from workbench.api import ApiConfig, create_app
from workbench.api.auth import MAX_BODY, Guard

EP = "stack_extract:ep0"


def test_split_host():
    assert split_host("LocalHost.:8000") == ("localhost", 8000)
    assert split_host("127.0.0.1") == ("127.0.0.1", None)
    assert split_host("[::1]:80") == ("::1", 80)
    for bad in ("", "::1", "a:b", "x:99999", "[::1", "a b", "a/b:1"):
        with pytest.raises(ValueError):
            split_host(bad)


def test_host_allow_list():
    p = AccessPolicy.for_server(None, "127.0.0.1", allow_hosts=["lab.example"])
    for ok in ("127.0.0.1:8000", "10.1.2.3", "[::1]:8000", "localhost:8000", "LAB.example:1"):
        assert p.host_problem(ok) is None, ok
    d = p.host_problem("evil.example:8000")  # a rebinding name pointed at 127.0.0.1
    assert d.status == 400 and "DNS rebinding" in d.detail and "--allow-host evil.example" in d.detail
    assert p.host_problem("a:b:c").status == 400
    assert AccessPolicy().host_problem("evil.example") is None  # in-process apps: no allow-list unless given
    # binding a name allows that name
    assert AccessPolicy.for_server(None, "myhost.lan").host_problem("myhost.lan:8000") is None


def test_origin_rules():
    p = AccessPolicy()
    assert p.origin_problem(None, "127.0.0.1:8000") is None
    assert p.origin_problem("http://127.0.0.1:8000", "127.0.0.1:8000") is None
    assert p.origin_problem("http://localhost", "localhost:80") is None  # default port
    assert p.origin_problem("https://lab.example", "lab.example") is None  # behind a TLS proxy
    for bad in ("http://127.0.0.1:9999", "http://evil.example", "null", "file://", "ws://127.0.0.1:8000"):
        d = p.origin_problem(bad, "127.0.0.1:8000")
        assert d is not None and d.status == 403, bad


def test_token_sources_and_redaction():
    assert token_of({"authorization": "Bearer abc"}, "token=zzz") == "abc"
    assert token_of({"x-workbench-token": "h"}, "") == "h"
    assert token_of({}, "a=1&token=q") == "q"
    assert token_of({"cookie": 'other={"json": 1}; workbench_token=c'}, "") == "c"
    assert token_of({}, "") is None
    assert redact('"GET /api/health?token=s3cret&x=1 HTTP/1.1"') == '"GET /api/health?token=***&x=1 HTTP/1.1"'
    assert "abc" not in redact("/rerun/?url=http%3A%2F%2Fh%2Fa.rrd%3Fkey%3Dabc")


def test_recording_keys_open_one_file_only():
    p = AccessPolicy(token="tok-12345678")
    k = p.recording_key("rec_a")
    assert k != p.recording_key("rec_b") and k != AccessPolicy(token="tok-12345678").recording_key("rec_a")
    assert p.check({}, f"key={k}", recording="rec_a") is None
    assert p.check({}, f"key={k}", recording="rec_b").status == 401
    assert p.check({}, f"key={k}").status == 401  # not a key for anything else


@pytest.fixture(scope="module")
def guarded(session):
    access = AccessPolicy.for_server(None, "127.0.0.1")
    with TestClient(create_app(session, ApiConfig(access=access)), base_url="http://127.0.0.1:8000") as c:
        yield c


def test_host_and_origin_checks_on_the_api(guarded):
    assert guarded.get("/api/health").status_code == 200
    r = guarded.get("/api/health", headers={"Host": "evil.example:8000"})
    assert r.status_code == 400 and "DNS rebinding" in r.json()["detail"]
    r = guarded.post("/api/episodes", json={"path": "episodes"}, headers={"Origin": "http://evil.example"})
    assert r.status_code == 403 and "cross-origin" in r.json()["detail"]
    assert guarded.get("/api/health", headers={"Origin": "http://127.0.0.1:8000"}).status_code == 200
    # a cross-site subresource (e.g. <img src> on another site) is refused; following a link is not
    assert guarded.get("/api/health", headers={"Sec-Fetch-Site": "cross-site", "Sec-Fetch-Mode": "no-cors"}
                       ).status_code == 403
    assert guarded.get("/", headers={"Sec-Fetch-Site": "cross-site", "Sec-Fetch-Mode": "navigate"}).status_code == 200
    with pytest.raises(Exception):
        with guarded.websocket_connect("/viewer/ws", headers={"Origin": "http://evil.example"}):
            pass
    r = guarded.get("/api/health")
    assert r.headers["x-frame-options"] == "DENY" and r.headers["referrer-policy"] == "no-referrer"


def test_chunked_body_over_the_cap_gets_413(client_plain):
    def chunks():
        for _ in range(40):
            yield b" " * 65536  # 2.5 MiB in all, no Content-Length (Transfer-Encoding: chunked)

    r = client_plain.post("/api/diagnostics/saliency", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413 and str(MAX_BODY) in r.json()["detail"]
    ok = client_plain.post("/api/diagnostics/saliency", headers={"content-type": "application/json"},
                           content=iter([b'{"policy": "tiny_sp", ', b'"episode": "stack_extract:ep0"}']))
    assert ok.status_code == 200, ok.text  # small chunked bodies still work


@pytest.fixture(scope="module")
def client_plain(session):
    with TestClient(create_app(session, ApiConfig())) as c:
        yield c


def _asgi_call(app, scope: dict, messages: list[dict]) -> list[dict]:
    """Run one ASGI request against ``app``; ``messages`` are handed out by receive() (then it blocks)."""
    sent: list[dict] = []

    async def run() -> None:
        q: asyncio.Queue = asyncio.Queue()
        for m in messages:
            q.put_nowait(m)

        async def receive() -> dict:
            return await q.get()

        async def send(m: dict) -> None:
            sent.append(m)

        await asyncio.wait_for(app(scope, receive, send), 10)

    asyncio.run(run())
    return sent


def test_slow_body_gets_408_and_the_app_never_runs():
    called = []

    async def app(scope, receive, send):
        called.append(scope["path"])

    g = Guard(app, AccessPolicy(), body_timeout=0.2)
    scope = {"type": "http", "method": "POST", "path": "/api/x", "headers": [(b"host", b"127.0.0.1")],
             "query_string": b""}
    sent = _asgi_call(g, scope, [{"type": "http.request", "body": b"{", "more_body": True}])  # then nothing
    assert sent[0]["status"] == 408 and not called
    sent = _asgi_call(g, {**scope, "headers": [(b"content-length", b"-5")]}, [])
    assert sent[0]["status"] == 400 and not called


def test_token_cookie_redirect_and_download_key(session, tmp_path):
    access = AccessPolicy.for_server("tok-12345678", "127.0.0.1")
    app = create_app(session, ApiConfig(access=access))
    with TestClient(app, base_url="http://127.0.0.1:8000") as c:
        r = c.get("/docs", params={"token": "tok-12345678"}, follow_redirects=False)
        assert r.status_code == 303 and r.headers["location"] == "/docs"
        assert "SameSite=Strict" in r.headers["set-cookie"]
        c.cookies.clear()
        r = c.post("/api/recordings", json={"policy": "tiny_sp", "episode": EP, "stop": 1},
                   headers={"Authorization": "Bearer tok-12345678"})
        assert r.status_code == 201, r.text
        rid = r.json()["id"]
        assert c.get(f"/api/recordings/{rid}.rrd").status_code == 401
        key = access.recording_key(rid)
        got = c.get(f"/api/recordings/{rid}.rrd", params={"key": key})
        assert got.status_code == 200 and len(got.content) == r.json()["bytes"]
        assert c.get("/api/recordings", params={"key": key}).status_code == 401
