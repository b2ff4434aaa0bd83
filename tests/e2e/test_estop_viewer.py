"""The viewer's E-STOP button in a real browser with nothing running: the banner shows at once and
names the viewer, in the same words as the API's state and the Rollout tab's status line; the
Clear e-stop button removes both (the latch belongs to the server, not to a run)."""

from __future__ import annotations

import httpx
import pytest

from test_browser import _open_viewer

pytestmark = pytest.mark.e2e

BANNER = "() => { const b = document.getElementById('estop-banner'); return b ? [b.dataset.source, b.innerText] : null; }"


def _estop(server) -> dict:
    r = httpx.get(server.api + "/api/rollout/status", timeout=30)
    assert r.status_code == 200, r.text
    return r.json()["estop"]


def test_the_viewers_estop_while_idle_shows_a_banner_naming_the_viewer_and_clears(page, server, tmp_path):
    assert not _estop(server)["latched"]
    _open_viewer(page, server)
    page.get_by_role("tab", name="Rollout", exact=True).click()
    try:
        page.get_by_role("button", name="E-STOP", exact=True).click()
        page.wait_for_function(f"() => ({BANNER})() !== null", timeout=15_000)
        est = _estop(server)
        assert est["latched"] and est["source"] == "viewer" and est["text"].startswith("E-STOP LATCHED (viewer)")
        source, shown = page.evaluate(BANNER)
        assert source == "viewer" and est["text"] in shown
        # the Rollout tab's status line says the same, and that a start is refused until it is cleared
        page.wait_for_function("(t) => document.body.innerText.includes(t + ' · ')", arg=est["text"], timeout=15_000)
        assert "is refused until the e-stop is cleared" in page.inner_text("body")
        page.screenshot(path=str(tmp_path / "estop_idle.png"))
        page.get_by_role("button", name="Clear e-stop", exact=True).click()
        page.wait_for_function(f"() => ({BANNER})() === null", timeout=15_000)
        page.wait_for_function("() => !document.body.innerText.includes('E-STOP LATCHED')", timeout=15_000)
        est = _estop(server)
        assert not est["latched"] and est["cleared_by"] == "viewer" and est["text"] == "e-stop clear"
    finally:
        httpx.post(server.api + "/api/rollout/clear_estop", timeout=30)  # the server is shared by the session
    assert not [e for e in page.errors if "pageerror" in e]
    assert page.gate.outside == []


def test_a_latch_pressed_during_a_run_stays_shown_after_the_stop_and_clears_with_no_run(page, server, tmp_path):
    """During a run the viewer's E-STOP latches; the run then stopped, the banner and the status line
    still show the latch (the API too) until *Clear e-stop* clears it, with no run active."""
    assert not _estop(server)["latched"]
    _open_viewer(page, server)
    page.get_by_role("tab", name="Rollout", exact=True).click()
    r = httpx.post(server.api + "/api/rollout/start", json={"env": "sim:stack_extract", "policy": "expert", "rate": 2},
                   timeout=60)
    assert r.status_code == 200, r.text
    try:
        page.wait_for_function("() => document.body.innerText.includes('LIVE sim:stack_extract')", timeout=60_000)
        page.get_by_role("button", name="E-STOP", exact=True).click()
        page.wait_for_function(f"() => ({BANNER})() !== null", timeout=15_000)
        est = _estop(server)
        assert est["latched"] and est["source"] == "viewer"
        r = httpx.post(server.api + "/api/rollout/stop", timeout=60)
        assert r.status_code == 200, r.text
        page.wait_for_function("() => !document.body.innerText.includes('LIVE sim:')", timeout=30_000)
        page.wait_for_timeout(1500)  # the panel's loop went round several times: the banner stays
        source, shown = page.evaluate(BANNER)
        assert source == "viewer" and est["text"] in shown
        assert est["text"] in page.inner_text("body").replace(shown, "")  # the status line says the same
        assert _estop(server)["latched"]
        page.screenshot(path=str(tmp_path / "estop_after_stop.png"))
        page.get_by_role("button", name="Clear e-stop", exact=True).click()  # no run is active: it clears
        page.wait_for_function(f"() => ({BANNER})() === null", timeout=15_000)
        page.wait_for_function("() => !document.body.innerText.includes('E-STOP LATCHED')", timeout=15_000)
        assert not _estop(server)["latched"]
    finally:
        httpx.post(server.api + "/api/rollout/stop", timeout=30)
        httpx.post(server.api + "/api/rollout/clear_estop", timeout=30)
    assert not [e for e in page.errors if "pageerror" in e]
