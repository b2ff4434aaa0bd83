"""Shadow mode from the Rollout tab in a real browser, over a robot bridge (127.0.0.1, the
built-in sim driver, a token): the bundled Patch MLP policy watches a few observations; the scene
the browser holds gets one polyline per predicted chunk (its points the chunk's x, y, z as the
downloaded report has them, red exactly where the report flags the tick; the last KEEP kept, the
newest thicker) and the workspace box; the status line gives the report's verdict; a second run
with a deadline no inference meets is all red, REVIEW, and replaces the first run's chunks; and the
robot took no step (the bridge's and the simulator's step counters, no stop)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from servers import Served
from test_closed_loop_panel import _set
from test_views import _choose
from workbench.deeplinks import link
from workbench.rollout.bridge import BridgeEnv, BridgeServer
from workbench.rollout.drivers import SimDriver
from workbench.rollout.shadow import tick_flags
from workbench.viewer.shadow_panel import (CLEAN, DOWNLOAD, FLAGGED, KEEP, START, STOP, THICK, THIN, WORKSPACE,
                                           box_segments, segments)

pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parents[2]
POLICY = ROOT / "sample_data" / "policies" / "patch_mlp_act"
EPISODES = ROOT / "sample_data" / "episodes" / "stack_extract"
TOKEN = "shadow-e2e-token-7"
TICKS = KEEP + 2  # the first two chunks are gone from the scene by the end
READY = "() => document.body.innerText.includes(' ready t=')"  # the bundled episode opens at its chosen frame
# the shadow layer as the browser holds it: node -> type, points, first colour, shown
SHADOW_NODES = """() => Object.fromEntries(Object.entries(window.__viserSceneTree.getState())
  .filter(([k]) => k.startsWith('/shadow/'))
  .map(([k, v]) => { const p = (v.message || {}).props || {};
    return [k, {type: v.message.type, points: p.points ? Array.from(p.points) : null, thickness: p.thickness,
                colors: p.colors ? Array.from(p.colors) : null, shown: v.effectiveVisibility !== false}]; }))"""


@pytest.fixture(scope="module")
def robot():
    drv = SimDriver("stack_extract")
    try:
        with BridgeServer(drv, token=TOKEN, deadman_s=5.0) as srv:
            with BridgeEnv(srv.url, TOKEN) as ctl:  # the robot's controller resets it once, then leaves
                ctl.reset(seed=3)
            yield srv, drv
    finally:
        drv.close()  # its renderer now, on this thread (not whenever the collector gets to it)


@pytest.fixture(scope="module")
def shadow_server():
    s = Served(["--policy", str(POLICY), "--episodes", str(EPISODES), "--no-warm"])
    try:
        yield s
    finally:
        s.stop()


def _colour(node: dict) -> tuple[int, ...]:
    c = np.asarray(node["colors"], np.int64).reshape(-1, 3)
    assert (c == c[0]).all(), "one colour per chunk"
    return tuple(int(x) for x in c[0])


def _has(page, text: str, timeout: int = 60_000) -> None:
    page.wait_for_function("(t) => document.body.innerText.includes(t)", arg=text, timeout=timeout, polling=250)


def _running(page, ticks: int = 2) -> None:
    """Wait until a run's status line shows at least ``ticks`` ticks (it moves on every tick)."""
    page.wait_for_function("(n) => { const m = document.body.innerText.match(/shadow running · tick (\\d+)\\//); "
                           "return m !== null && parseInt(m[1]) >= n; }", arg=ticks, timeout=60_000, polling=250)


def _download(page) -> dict:
    with page.expect_download(timeout=60_000) as dl:
        page.get_by_role("button", name=DOWNLOAD, exact=True).click()
    return json.loads(Path(dl.value.path()).read_text())


def _check_scene(page, report: dict) -> None:
    """The browser's /shadow layer is this report's last KEEP chunks (points, colour, thickness) and
    its workspace box, nothing else of a chunk."""
    names = report["action_names"]
    pos = [names.index(n) for n in ("x", "y", "z")]
    last = report["ticks"][-1]["tick"]
    kept = [t for t in report["ticks"] if t["tick"] > last - KEEP]
    want = sorted({f"/shadow/chunk_{t['tick']}" for t in kept} | {"/shadow/workspace"})
    page.wait_for_function(f"() => {{ const all = window.__viserSceneTree.getState(); "
                           f"const n = Object.keys(all).filter(k => /^[/]shadow[/]chunk_[0-9]+$/.test(k)); "
                           f"return {json.dumps(want)}.every(k => k in all) && n.length === {len(kept)}; }}",
                           timeout=30_000, polling=250)
    nodes = page.evaluate(SHADOW_NODES)
    assert sorted(k for k in nodes if k.rsplit("/", 1)[-1].startswith("chunk_")) == \
        sorted(f"/shadow/chunk_{t['tick']}" for t in kept)
    for t in kept:
        k = t["tick"]
        line, steps = nodes[f"/shadow/chunk_{k}"], nodes[f"/shadow/chunk_{k}/steps"]
        p = np.asarray(t["chunk"], np.float64)[:, pos]
        assert line["type"] == "LineSegmentsMessage" and line["shown"]
        np.testing.assert_allclose(np.reshape(line["points"], (-1, 2, 3)), segments(p), atol=1e-5)
        assert steps["type"] == "PointCloudMessage" and len(steps["points"]) == p.size  # a point at each step
        assert _colour(line) == (FLAGGED if tick_flags(t) else CLEAN), (k, tick_flags(t))
        assert line["thickness"] == (THICK if k == last else THIN)
    box = nodes["/shadow/workspace"]
    np.testing.assert_allclose(np.reshape(box["points"], (-1, 2, 3)),
                               box_segments(report["workspace"]["low"], report["workspace"]["high"]), atol=1e-6)
    assert _colour(box) == WORKSPACE and box["shown"]


def _open_on_the_bridge(page, shadow_server, srv) -> None:
    page.set_viewport_size({"width": 1600, "height": 1000})
    page.goto(link(shadow_server.info["viewer"], tab="Rollout"))
    page.wait_for_selector("canvas", timeout=60_000)
    page.wait_for_function(READY, timeout=120_000)
    _choose(page, "Environment", "bridge")
    _set(page, "Bridge URL", srv.url)
    _set(page, "Bridge token", TOKEN)
    _choose(page, "Controller", "patch_mlp_act")


def _clients_become(srv, n: int, timeout_s: float = 30.0) -> int:
    import time

    end = time.monotonic() + timeout_s
    while (got := srv.status()["clients"]) != n and time.monotonic() < end:
        time.sleep(0.1)
    return got


def test_shadow_draws_each_chunk_in_3d_and_executes_nothing(page, shadow_server, robot, tmp_path):
    srv, drv = robot
    steps0, sim0, stops0 = srv.status()["steps"], drv.env.info.step, srv.stop_count
    _open_on_the_bridge(page, shadow_server, srv)
    _set(page, "Shadow ticks", str(TICKS))
    assert not page.evaluate(SHADOW_NODES)
    page.get_by_role("button", name=START, exact=True).click()
    _has(page, "shadow finished", timeout=120_000)
    body = page.inner_text("body")
    assert f"{TICKS}/{TICKS} ticks" in body and "no action executed" in body

    report = _download(page)
    assert report["format"] == "workbench-shadow-report" and report["source"] == srv.url
    assert report["summary"]["ticks"] == TICKS and report["executed_actions"] == 0
    assert f"verdict {report['summary']['verdict'].upper()}" in page.inner_text("body")
    assert "shadow: patch_mlp_act on " in page.inner_text("body")  # the report's summary is shown
    _check_scene(page, report)

    # a deadline no inference meets: every tick an overrun, red; the first run's chunks are gone
    _set(page, "Deadline (ms)", "0.01")
    _set(page, "Shadow ticks", "3")
    page.get_by_role("button", name=START, exact=True).click()
    _has(page, "shadow finished · 3/3 ticks · flagged 3 (", timeout=120_000)
    _has(page, "verdict REVIEW")
    assert "overrun 3" in page.inner_text("body")
    second = _download(page)
    assert second["summary"]["overruns"] == 3 and second["summary"]["verdict"] == "review"
    assert all("overrun" in tick_flags(t) for t in second["ticks"])
    _check_scene(page, second)

    # nothing was executed: the report, the bridge's and the simulator's own counters, no stop
    assert report["robot_steps"] == {"before": steps0, "after": steps0}
    assert srv.status()["steps"] == steps0 and drv.env.info.step == sim0 and srv.stop_count == stops0

    shot = tmp_path / "shadow_3d.png"
    page.screenshot(path=str(shot))
    if os.environ.get("WORKBENCH_SHADOW_SCREENSHOT"):  # refresh the docs' picture: the variable names the file
        shutil.copy(shot, os.environ["WORKBENCH_SHADOW_SCREENSHOT"])
    assert not [e for e in page.errors if "pageerror" in e]
    assert page.gate.outside == []


def test_stop_and_closing_the_tab_end_the_shadow(page, shadow_server, robot):
    """A wrong bridge token is refused with the bridge's reason; Stop ends a long run after its
    current tick (a report with the ticks so far); a tab closed during a run ends it too: the
    shadow's observer connection leaves the bridge."""
    srv, drv = robot
    assert _clients_become(srv, 0) == 0
    _open_on_the_bridge(page, shadow_server, srv)
    _set(page, "Bridge token", "not-the-token-1")  # refused by the bridge: said in the status line, nothing runs
    page.get_by_role("button", name=START, exact=True).click()
    _has(page, "shadow failed · ")
    assert "wrong token" in page.inner_text("body") and page.get_by_role("button", name=START, exact=True).count()
    _set(page, "Bridge token", TOKEN)
    _set(page, "Shadow ticks", "10000")
    page.get_by_role("button", name=START, exact=True).click()
    _running(page)
    assert srv.status()["clients"] == 1  # the shadow's observer
    page.get_by_role("button", name=STOP, exact=True).click()
    _has(page, "shadow finished · ")
    report = _download(page)
    assert 2 <= report["summary"]["ticks"] < 10000 and f"{report['summary']['ticks']}/10000 ticks" in \
        page.inner_text("body")
    assert _clients_become(srv, 0) == 0
    page.get_by_role("button", name=START, exact=True).click()
    _running(page)
    assert srv.status()["clients"] == 1
    page.close()  # the browser tab goes: the viewer closes its panels, the run ends after its tick
    assert _clients_become(srv, 0) == 0
    assert srv.status()["steps"] == 0 and drv.env.info.step == 0
