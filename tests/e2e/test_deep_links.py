"""Deep links and keys in a real browser: a link restores policy, episode, frame, patch and tab and the
page's URL follows the view; a bad link opens at the defaults and names what it ignored; the right
arrow steps the frame, ``e`` latches the e-stop (banner naming the viewer), keys typed into a field
do nothing. One page per test (browser tests are slow)."""

from __future__ import annotations

from urllib.parse import parse_qs, urlsplit

import httpx
import pytest

from test_browser import READY
from test_estop_viewer import BANNER

from workbench.viewer.controls import PAUSE, PLAY
from workbench.viewer.links import link

pytestmark = pytest.mark.e2e

FRAME_SLIDER = """() => {
  const lab = [...document.querySelectorAll('label')].find(l => l.textContent.trim() === 'Frame');
  const row = lab && lab.closest('.mantine-Flex-root');
  const s = row && row.querySelector('[role="slider"]');
  return s ? Number(s.getAttribute('aria-valuenow')) : null;
}"""
SELECTED_TAB = "() => [...document.querySelectorAll('[role=\"tab\"][aria-selected=\"true\"]')].map(t => t.textContent.trim())"


def _query(page) -> dict:
    return {k: v[0] for k, v in parse_qs(urlsplit(page.url).query).items()}


def _wait_query(page, **want) -> None:
    page.wait_for_function("(w) => { const q = new URLSearchParams(location.search);"
                           " return Object.entries(w).every(([k, v]) => q.get(k) === v); }",
                           arg={k: str(v) for k, v in want.items()}, timeout=30_000)


def test_a_link_restores_the_view_the_url_follows_it_and_keys_step_and_estop(page, server, tmp_path):
    url = link(server.info["viewer"], policy="tiny_sp_g2", episode="stack_extract:ep1", frame=2, patch=(1, 0),
               tab="Attention")
    page.goto(url)
    page.wait_for_selector("canvas", timeout=60_000)
    page.wait_for_function(READY.format(t=2), timeout=120_000)
    page.wait_for_function("() => document.body.innerText.includes('Selected patch (1, 0)')", timeout=30_000)
    body = page.inner_text("body")
    assert "stack_extract:ep1 frame 2 · tiny_sp_g2" in body
    assert page.evaluate(FRAME_SLIDER) == 2
    page.wait_for_function(f"() => ({SELECTED_TAB})().includes('Attention')", timeout=30_000)
    _wait_query(page, policy="tiny_sp_g2", episode="stack_extract:ep1", frame=2, patch="1,0", tab="Attention")
    assert "link: ignored" not in body
    assert "Keys:" in body and "E-STOP" in body  # the keys' hint

    # the right arrow steps the frame; the URL follows
    page.locator("body").click(position={"x": 5, "y": 5})  # focus on the page, not on a field
    page.keyboard.press("ArrowRight")
    page.wait_for_function(READY.format(t=3), timeout=60_000)
    _wait_query(page, frame=3, episode="stack_extract:ep1")
    assert page.evaluate(FRAME_SLIDER) == 3

    # keys typed into a field do nothing
    fps = page.get_by_label("Play fps")
    fps.click()
    page.keyboard.press("[")
    page.keyboard.press("ArrowLeft")
    page.wait_for_timeout(1500)
    assert _query(page)["episode"] == "stack_extract:ep1" and _query(page)["frame"] == "3"
    assert "ready t=3" in page.inner_text("body")

    # ] opens the next episode at its frame 0; [ goes back
    page.locator("body").click(position={"x": 5, "y": 5})
    page.keyboard.press("]")
    _wait_query(page, episode="stack_extract:ep2", frame=0)
    page.wait_for_function("() => document.body.innerText.includes('stack_extract:ep2 frame 0 ·')", timeout=60_000)
    page.keyboard.press("[")
    _wait_query(page, episode="stack_extract:ep1", frame=0)
    # space plays and pauses
    page.keyboard.press(" ")
    page.wait_for_function("() => document.body.innerText.includes('playing t=')", timeout=60_000)
    page.get_by_role("button", name=PAUSE, exact=True).wait_for(timeout=15_000)  # the play button reads pause
    page.keyboard.press(" ")
    page.wait_for_function("() => /ready t=\\d/.test(document.body.innerText) && "
                           "!document.body.innerText.includes('playing t=')", timeout=60_000)
    page.get_by_role("button", name=PLAY, exact=True).wait_for(timeout=15_000)

    # e latches the e-stop, named "viewer"
    try:
        page.keyboard.press("e")
        page.wait_for_function(f"() => ({BANNER})() !== null", timeout=15_000)
        source, shown = page.evaluate(BANNER)
        assert source == "viewer" and "E-STOP LATCHED (viewer)" in shown
        est = httpx.get(server.api + "/api/rollout/status", timeout=30).json()["estop"]
        assert est["latched"] and est["source"] == "viewer"
    finally:
        httpx.post(server.api + "/api/rollout/clear_estop", timeout=30)  # the server is shared by the session
    page.wait_for_function(f"() => ({BANNER})() === null", timeout=15_000)
    page.screenshot(path=str(tmp_path / "deep_link.png"))

    # the link to rerun's web viewer (Data tab's export) opens in a new tab
    page.get_by_role("tab", name="Data", exact=True).click()
    page.get_by_role("button", name="Export this episode to rerun (.rrd)").click()
    rr = page.get_by_role("link", name="open in rerun's web viewer")
    rr.wait_for(timeout=120_000)
    page.wait_for_function("() => [...document.querySelectorAll('a')].some(a => a.textContent.includes(\"open in rerun's\")"
                           " && a.target === '_blank' && a.rel === 'noopener')", timeout=15_000)
    assert "/api/recordings/" in rr.get_attribute("href") and rr.get_attribute("href").split("?")[0].endswith("/viewer")
    _wait_query(page, tab="Data")
    assert not [e for e in page.errors if "pageerror" in e]
    assert page.gate.outside == []


def test_a_bad_link_opens_at_the_defaults_and_names_what_it_ignored(page, server):
    page.goto(link(server.info["viewer"], policy="no_such_policy", frame=999, patch=(99, 99), tab="Nope"))
    page.wait_for_selector("canvas", timeout=60_000)
    page.wait_for_function("() => document.body.innerText.includes('link: ignored')", timeout=120_000)
    body = page.inner_text("body")
    line = next(ln for ln in body.splitlines() if "link: ignored" in ln)
    for part in ("policy='no_such_policy' (no such policy)", "frame='999' (out of range 0..3)",
                 "patch='99,99' (outside the", "tab='Nope' (no such tab)"):
        assert part in line, line
    assert "ready t=" in body and "error" not in body.lower().split("link: ignored")[0][-200:]
    # the URL now names the view shown (the defaults), not the bad values
    page.wait_for_function("() => new URLSearchParams(location.search).get('frame') !== '999'", timeout=30_000)
    q = _query(page)
    assert q["policy"] != "no_such_policy" and q.get("tab") != "Nope" and int(q["frame"]) < 4
    assert not [e for e in page.errors if "pageerror" in e]
