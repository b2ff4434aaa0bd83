"""Live vs recorded in a real browser, and no page asking any other host.

The server is reached under a name that is not loopback (``workbench.test``, mapped to 127.0.0.1
by Chromium's resolver and allowed with ``--allow-host``), so the gate's rule "only the host and port
that served the page" also catches a page that hard-codes 127.0.0.1 or another port."""

from __future__ import annotations

import shutil
import statistics
import time

import httpx
import pytest

from tests_e2e_helpers import CHROMIUM_ARGS, allowed, new_page

pytestmark = pytest.mark.e2e

NAME = "workbench.test"
HOSTS = (NAME, "127.0.0.1")
# the scene tree the browser holds (viser's client exposes it for end-to-end tests)
LIVE_NODES = """() => Object.entries(window.__viserSceneTree.getState())
    .filter(([k, v]) => k.startsWith('/live') && v.effectiveVisibility !== false).map(([k]) => k)"""
RECORDED_NODES = "() => Object.keys(window.__viserSceneTree.getState()).filter(k => k.startsWith('/world/'))"
# the recorded episode's nodes the browser draws now (hidden while a live layer is shown: one cloud, one gripper)
RECORDED_SHOWN = """() => Object.entries(window.__viserSceneTree.getState())
    .filter(([k, v]) => ['/world/points', '/world/gripper', '/world/camera'].includes(k) && v.effectiveVisibility !== false)
    .map(([k]) => k).sort()"""
# when the e-stop banner first is in the document, and when the first frame showing it is drawn
WATCH_BANNER = """() => {
  window.__banners = [];
  let shown = null;
  const look = () => {
    const b = document.getElementById('estop-banner');
    if (b && shown === null) {
      shown = {latched: parseFloat(b.dataset.latched), dom: performance.timeOrigin + performance.now()};
      requestAnimationFrame(() => { shown.painted = performance.timeOrigin + performance.now();
                                    window.__banners.push(shown); });
    } else if (!b && shown !== null && shown.painted !== undefined) { shown = null; }
  };
  new MutationObserver(look).observe(document.body, {childList: true, subtree: true, attributes: true});
}"""


def test_the_gate_admits_only_the_pages_own_host_and_port():
    page = "http://workbench.test:8123/docs"
    assert allowed("http://workbench.test:8123/openapi.json", page, False, HOSTS)
    assert allowed("ws://workbench.test:8123/", page, False, HOSTS)
    assert allowed("data:image/png;base64,AAAA", page, False, HOSTS)
    for url in ("https://fonts.googleapis.com/css", "http://127.0.0.1:8123/x", "http://workbench.test:8124/x",
                "http://127.0.0.1.evil.example/x", "wss://telemetry.example/x", "ftp://workbench.test/x"):
        assert not allowed(url, page, False, HOSTS), url
    assert allowed("http://workbench.test:8123/", None, True, HOSTS)  # the test's own navigation
    assert not allowed("https://example.com/", page, True, HOSTS)


@pytest.fixture(scope="module")
def named(e2e_data):
    from servers import Served

    s = Served(["--policy", str(e2e_data["policies"] / "tiny_sp"), "--episodes", str(e2e_data["stack"]),
                "--allow-host", NAME])
    try:
        yield s
    finally:
        s.stop()


@pytest.fixture(scope="module")
def named_browser(named):
    from playwright.sync_api import sync_playwright

    exe = shutil.which("chromium")
    if exe is None:
        pytest.fail("Debian's chromium is not installed (scripts/setup.sh dev installs it)")
    origins = ",".join(f"http://{NAME}:{p}" for p in (named.info["api_port"], named.info["viewer_port"]))
    args = [*CHROMIUM_ARGS, f"--host-resolver-rules=MAP {NAME} 127.0.0.1",
            f"--unsafely-treat-insecure-origin-as-secure={origins}"]  # as 127.0.0.1 is: a secure context
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, args=args)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture
def npage(named_browser):
    pg, ctx = new_page(named_browser, HOSTS)
    try:
        yield pg
    finally:
        ctx.close()


def _api(s) -> str:
    return f"http://{NAME}:{s.info['api_port']}"


def _viewer(s) -> str:
    return f"http://{NAME}:{s.info['viewer_port']}/"


def _post(s, path: str, **body) -> dict:
    r = httpx.post(s.api + path, json=body or None, timeout=30)
    assert r.status_code == 200, r.text
    return r.json()


def test_every_page_asks_only_its_own_host(npage, named):
    """Landing page, API docs, rerun's web viewer on a recording and the 3-D viewer, each served
    under a non-loopback name: not one request (or websocket) to another host or port."""
    pg = npage
    pg.goto(_api(named) + "/")
    pg.wait_for_function("() => document.getElementById('status').textContent.includes('policies')", timeout=30_000)
    pg.goto(_api(named) + "/docs")
    pg.wait_for_selector(".swagger-ui .info", timeout=30_000)
    rec = httpx.post(named.api + "/api/recordings", json={"policy": "tiny_sp", "episode": "stack_extract:ep0",
                                                           "stop": 1}, timeout=120).json()
    pg.goto(_api(named) + rec["viewer"])
    assert "/rerun/?url=" in pg.url
    pg.wait_for_function("() => document.querySelector('canvas') !== null", timeout=60_000)
    end = time.monotonic() + 30
    while time.monotonic() < end and not any(".rrd" in u for u in pg.gate.seen):
        pg.wait_for_timeout(250)
    assert any(u.startswith(_api(named) + "/api/recordings/") and ".rrd" in u for u in pg.gate.seen)
    pg.goto(_viewer(named))
    pg.wait_for_function("() => document.body.innerText.includes('ready t=0')", timeout=120_000)
    assert any(u.startswith(f"ws://{NAME}:") for u in pg.gate.seen)  # the viewer's websocket, same host
    assert pg.gate.outside == [], pg.gate.outside
    assert not [e for e in pg.errors if "pageerror" in e]


def test_live_run_has_its_own_layer_cleared_on_stop_and_an_estop_banner_within_200_ms(npage, named, tmp_path):
    pg = npage
    pg.goto(_viewer(named))
    pg.wait_for_function("() => document.body.innerText.includes('ready t=0')", timeout=120_000)
    recorded = pg.evaluate(RECORDED_NODES)
    assert "/world/points" in recorded and not pg.evaluate(LIVE_NODES)
    # a slow live run (1 Hz: still running at the first e-stop, which then holds it until the stop)
    _post(named, "/api/rollout/start", env="sim:stack_extract", policy="expert", rate=1)
    try:
        pg.wait_for_function(f"() => ({LIVE_NODES})().includes('/live/points')", timeout=60_000)
        pg.wait_for_function("() => document.body.innerText.includes('LIVE sim:stack_extract')", timeout=30_000)
        pg.wait_for_function(f"() => ({RECORDED_SHOWN})().length === 0", timeout=15_000)  # the recorded scene hides
        pg.screenshot(path=str(tmp_path / "live.png"))
        # five latches: latch time (server, epoch ms) -> first frame drawn with the banner (browser)
        pg.evaluate(WATCH_BANNER)
        delays = []
        for i in range(5):
            at = _post(named, "/api/rollout/estop")["estop"]["latched_at_ms"]
            pg.wait_for_function(f"() => window.__banners.length > {i}", timeout=10_000)
            b = pg.evaluate(f"() => window.__banners[{i}]")
            assert b["latched"] == pytest.approx(at, abs=0.2)
            delays.append(b["painted"] - at)
            if i == 0:
                pg.screenshot(path=str(tmp_path / "estop.png"))
            _post(named, "/api/rollout/clear_estop")
            pg.wait_for_function("() => document.getElementById('estop-banner') === null", timeout=10_000)
        print(f"e-stop banner after the latch (ms): {[round(d) for d in delays]}")
        assert statistics.median(delays) <= 200 and max(delays) <= 1000, delays
        # the run is paused after the clear, still live; stop it: its layer and status line go
        assert pg.evaluate(LIVE_NODES)
        _post(named, "/api/rollout/stop")
        end = time.monotonic() + 10
        while (left := pg.evaluate(LIVE_NODES)) and time.monotonic() < end:
            pg.wait_for_timeout(200)
        assert not left, f"live-run objects left in the recorded scene after stop: {left}"
        pg.wait_for_function("() => !document.body.innerText.includes('LIVE sim:')", timeout=10_000)
    finally:
        httpx.post(named.api + "/api/rollout/stop", timeout=30)
    assert pg.evaluate(RECORDED_NODES) == recorded  # the recorded scene is as it was
    pg.wait_for_function(f"() => ({RECORDED_SHOWN})().length === 3", timeout=15_000)  # and shown again
    pg.screenshot(path=str(tmp_path / "after_stop.png"))
    assert pg.gate.outside == []
    assert not [e for e in pg.errors if "pageerror" in e]
