"""Playback in a real browser reports the rate the page draws: the status line's `fps drawn by the
browser` is the rate of the RGB picture's redraws in the page (checked against the test's own count
of new images over the same seconds), beside what the server sent and the rate asked for."""

from __future__ import annotations

import re
import time

import pytest

from test_browser import READY, _open_viewer

from workbench.viewer.controls import PAUSE, PLAY
from workbench.viewer.images import RGB_LABEL

pytestmark = pytest.mark.e2e

COUNT = """(label) => {
  const t = [...document.querySelectorAll('p,div,span')].find(e => e.childElementCount === 0 && e.textContent.trim() === label);
  const img = t && t.parentElement.querySelector('img');
  window.__srcs = [];
  if (!img) return false;
  // a redraw is a new picture decoded (its load event), as the page counts it: a src replaced before its
  // picture loaded is never drawn, and a starved browser skips such pictures
  img.addEventListener('load', () => window.__srcs.push(performance.now()));
  return true;
}"""
RATE = r"playing t=\d+ at ([\d.]+) fps drawn by the browser \(sent ([\d.]+), asked 4\)"


def test_playback_shows_the_rate_the_browser_draws(page, server):
    _open_viewer(page, server)
    fps = page.get_by_label("Play fps")
    fps.fill("4")
    fps.press("Enter")
    page.locator("body").click(position={"x": 5, "y": 5})
    page.get_by_role("button", name=PLAY, exact=True).click()
    try:
        page.wait_for_function(f"() => new RegExp({RATE!r}).test(document.body.innerText)", timeout=60_000)
        # the page's own count of new RGB images over 4 s, against the rate the status line reports then
        page.wait_for_timeout(2000)
        assert page.evaluate(COUNT, RGB_LABEL)
        t0 = time.monotonic()
        page.wait_for_timeout(4000)
        n = page.evaluate("() => window.__srcs.length")
        span = time.monotonic() - t0
        m = re.search(RATE, page.inner_text("body"))
        assert m, page.inner_text("body")[:400]
        drawn, sent = float(m.group(1)), float(m.group(2))
        ours = n / span
        print(f"playback: drawn by the browser {drawn} fps, sent {sent}, counted by the test {ours:.2f} ({n} images)")
        assert 0 < drawn <= 4 * 1.5 and 0 < sent <= 4 * 1.5, (drawn, sent)
        assert drawn == pytest.approx(ours, abs=max(1.5, 0.4 * ours)), (drawn, ours, n)
    finally:
        page.get_by_role("button", name=PAUSE, exact=True).click()
    page.wait_for_function("() => /ready t=\\d/.test(document.body.innerText) && "
                           "!document.body.innerText.includes('playing t=')", timeout=60_000)
    assert not [e for e in page.errors if "pageerror" in e]
