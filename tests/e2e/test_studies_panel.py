"""The Studies panel in a real browser: the study's table and plot, a cell's episodes with outcome,
and opening one loads the cell's policy and that episode in the viewer (then its attention maps)."""

from __future__ import annotations

from urllib.parse import parse_qs, urlsplit

import pytest

from test_browser import IMG_FINGERPRINT, READY, _open_viewer

pytestmark = pytest.mark.e2e


def test_studies_panel_table_episodes_and_open(page, study_server, tmp_path):
    _open_viewer(page, study_server)
    page.get_by_role("tab", name="Studies").click()
    page.wait_for_function("() => document.body.innerText.includes('1 finished, 1 unfinished')", timeout=60_000)
    text = page.inner_text("body")
    assert "stereopatch-act-2-s0" in text
    page.wait_for_function("() => [...document.querySelectorAll('.js-plotly-plot')].some(g => g.offsetParent && "
                           "g.layout && g.layout.meta === 'study' && g.data.length > 0)", timeout=60_000)
    # the finished cell is selected: its two evaluation episodes are listed with their outcome
    page.wait_for_function("() => document.body.innerText.includes('recorded')", timeout=30_000)
    listing = page.inner_text("body")
    assert "90000" in listing and "90001" in listing
    page.screenshot(path=str(tmp_path / "studies.png"), full_page=True)
    # open episode 0 with the cell's policy: recorded again now, then shown in the viewer
    page.get_by_role("button", name="Open this episode with the cell's policy").click()
    page.wait_for_function("() => document.body.innerText.includes('opened ')", timeout=180_000)
    assert "cannot open" not in page.inner_text("body")
    page.wait_for_function("() => document.body.innerText.includes('stereopatch-act-2-s0 · ') && "
                           + READY.format(t=0)[6:], timeout=180_000)
    page.get_by_role("tab", name="Attention").click()
    page.wait_for_function(f"() => ({IMG_FINGERPRINT})('Attention maps') !== null", timeout=60_000)
    page.screenshot(path=str(tmp_path / "studies_opened.png"), full_page=True)
    # the message's deep link restores the opened view in a new page (policy, episode, frame)
    page.get_by_role("tab", name="Studies").click()
    href = page.get_by_role("link", name="link to this view").first.get_attribute("href")
    q = {k: v[0] for k, v in parse_qs(urlsplit(href).query).items()}
    assert q["policy"] == "stereopatch-act-2-s0" and q["frame"] == "0"
    other = page.context.new_page()
    try:
        other.goto(href)
        # (the page may be ready at frame 0 of the default view before the link's policy and episode load)
        want = f"{q['episode']} frame 0 · stereopatch-act-2-s0"
        other.wait_for_function("(w) => document.body.innerText.includes(w) && " + READY.format(t=0)[6:], arg=want,
                                timeout=180_000)
        assert "link: ignored" not in other.inner_text("body")
    finally:
        other.close()
    assert not [e for e in page.errors if "pageerror" in e]
    assert page.gate.outside == []
