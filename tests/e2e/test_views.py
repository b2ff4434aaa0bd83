"""The viewer's readability in a real browser at 1600x1000: every diagnostic picture carries a colour
bar, no table is wider than its column, clicks on the Images tab's RGB picture select patches, the
selection label follows policy switches (never naming an old grid), and the play button shows
its state, and a click on the episode timeline goes to the clicked frame. One server and one page for the whole module (browser tests are slow)."""

from __future__ import annotations

import base64
import re

import cv2
import numpy as np
import pytest

from test_browser import READY, _open_viewer
from tests_e2e_helpers import colorbar_strips

from workbench.viewer.attention import OVER_LABEL
from workbench.viewer.images import DEPTH_LABEL, RGB_LABEL
from workbench.viewer.saliency import OVERLAY_LABEL

pytestmark = pytest.mark.e2e

PHOTOS = {RGB_LABEL, "Wrist view", "Right image"}  # pictures of the scene, not maps: no colour bar
MAPS = {
    "Images": [DEPTH_LABEL],
    "Attention": ["Attention maps", OVER_LABEL, "Relative-bias maps B[p, :]"],
    "Saliency": [OVERLAY_LABEL, "Wrist-token saliency over the wrist view"],
    "Support": ["Saliency response, target cells and hot cells"],
    "Compare": ["Saliency: primary | second", "Attention of the same pixel (block-mean): primary | second"],
    "Swaps": [],
}
# the GUI pictures shown in the active tab: (label, natural width, natural height)
SHOWN = """() => [...document.querySelectorAll('img')].filter(i => i.offsetParent !== null && i.naturalWidth > 8)
  .map(i => { const p = i.parentElement && i.parentElement.previousElementSibling;
              return [p ? p.textContent.trim() : '', i.naturalWidth, i.naturalHeight]; })"""
PIXELS = """(label) => {
  for (const p of document.querySelectorAll('p')) {
    if (p.textContent.trim() !== label || !p.nextElementSibling) continue;
    const i = p.nextElementSibling.querySelector('img');
    if (!i || i.offsetParent === null || i.naturalWidth <= 8) continue;
    const c = document.createElement('canvas'); c.width = i.naturalWidth; c.height = i.naturalHeight;
    c.getContext('2d').drawImage(i, 0, 0);
    return c.toDataURL('image/png');
  }
  return null;
}"""
RECT = """(label) => {
  for (const p of document.querySelectorAll('p')) {
    if (p.textContent.trim() !== label || !p.nextElementSibling) continue;
    const i = p.nextElementSibling.querySelector('img');
    if (!i || i.offsetParent === null) continue;
    const r = i.getBoundingClientRect(); return [r.x, r.y, r.width, r.height];
  }
  return null;
}"""
# every table shown: how far it reaches past its column (px) and past its own box (scrolling)
TABLES = """() => [...document.querySelectorAll('table')].filter(t => t.offsetParent !== null).map(t => {
  const col = t.closest('.mantine-Tabs-panel') || t.parentElement;
  const r = t.getBoundingClientRect(), c = col.getBoundingClientRect();
  const lines = (e) => { const lh = parseFloat(getComputedStyle(e).lineHeight) || 20;
                         return Math.round((e.getBoundingClientRect().height - 1) / lh); };
  const cells = [...t.querySelectorAll('td')].filter(d => /:|ep/.test(d.innerText));
  return {over: r.right - c.right, scroll: t.scrollWidth - t.parentElement.clientWidth,
          id_lines: Math.max(0, ...cells.map(lines)), text: t.innerText.slice(0, 60)}; })"""
# where frame t of the timeline's first curve (the demonstration) is drawn, in page pixels
TIMELINE_POINT = """(t) => { for (const gd of document.querySelectorAll('.js-plotly-plot')) {
  if (!gd.offsetParent || !gd.layout || gd.layout.meta !== 'timeline') continue;
  const L = gd._fullLayout, r = gd.getBoundingClientRect(), tr = gd.data[0];
  return [r.x + L.xaxis.l2p(t) + L.xaxis._offset, r.y + L.yaxis.l2p(tr.y[t]) + L.yaxis._offset]; }
  return null; }"""
SELECTION = """() => { const s = [...document.querySelectorAll('p')].find(p => p.textContent.startsWith('Selected patch'));
  return s ? s.textContent : ''; }"""


def _picture(page, label: str) -> np.ndarray:
    url = page.evaluate(PIXELS, label)
    assert url, f"no picture {label!r} shown"
    raw = base64.b64decode(url.split(",", 1)[1])
    return cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]


def _tab(page, name: str) -> None:
    page.get_by_role("tab", name=name, exact=True).click()
    page.wait_for_timeout(300)


def _wait_maps(page, labels: list[str], timeout: int = 60_000) -> None:
    page.wait_for_function("(want) => { const have = new Set((" + SHOWN + ")().map(x => x[0]));"
                           " return want.every(w => have.has(w)); }", arg=labels, timeout=timeout)


def _check_tab(page, tab: str) -> list[dict]:
    """Every map picture of the tab has a colour bar; no table is wider than its column, no episode id
    in a table wraps onto three lines. Returns the tables seen."""
    _tab(page, tab)
    _wait_maps(page, MAPS[tab])
    page.wait_for_timeout(500)
    for label, w, h in page.evaluate(SHOWN):
        if label in PHOTOS or not label:
            continue
        img = _picture(page, label)
        assert colorbar_strips(img), f"{tab}: the picture {label!r} ({w}x{h}) has no colour bar"
    tables = page.evaluate(TABLES)
    for t in tables:
        assert t["over"] <= 1 and t["scroll"] <= 1, f"{tab}: a table is wider than its column: {t}"
        assert t["id_lines"] <= 2, f"{tab}: an episode id wraps onto {t['id_lines']} lines: {t}"
    return tables


def _pick(page, label: str, fx: float, fy: float) -> None:
    x, y, w, h = page.evaluate(RECT, label)
    page.mouse.click(x + w * fx, y + h * fy)


def _choose(page, label: str, option: str) -> None:
    page.locator("label").filter(has_text=re.compile(f"^{re.escape(label)}$")).first.click()
    page.get_by_role("option", name=option, exact=True).first.click()


def test_colour_bars_tables_picking_selection_label_and_play_state(page, server, tmp_path):
    page.set_viewport_size({"width": 1600, "height": 1000})
    _open_viewer(page, server)
    assert "on the 4x8 grid of tiny_sp" in page.evaluate(SELECTION)

    # a click on the RGB picture of the Images tab (image 64x128 shown at scale 2) selects its patch
    _tab(page, "Images")
    _wait_maps(page, [RGB_LABEL, DEPTH_LABEL])
    _pick(page, RGB_LABEL, 0.80, 0.20)  # image pixel (101.9, 12.3) -> cell (0, 6) of 4x8
    page.wait_for_function("() => (" + SELECTION + ")().startsWith('Selected patch (0, 6) at pixel (102, 12) "
                           "on the 4x8 grid of tiny_sp')", timeout=30_000)
    page.screenshot(path=str(tmp_path / "picked.png"))

    # another grid over the same image: the label names the new grid and its cell under the same pixel
    _choose(page, "Policy", "tiny_sp_g2")
    page.wait_for_function("() => (" + SELECTION + ")().includes('2x4 grid of tiny_sp_g2')", timeout=30_000)
    label = page.evaluate(SELECTION)
    assert label.startswith("Selected patch (0, 3) at pixel (102, 12) on the 2x4 grid of tiny_sp_g2"), label
    assert "carried over from the 4x8 grid" in label
    page.wait_for_function(READY.format(t=0), timeout=60_000)
    _tab(page, "Attention")
    page.wait_for_function("() => document.body.innerText.includes('RGB patch (0, 3) at pixel (102, 12) on the "
                           "2x4 grid')", timeout=60_000)
    assert "4x8 grid of tiny_sp_g2" not in page.inner_text("body")  # never a stale selection label

    # colour bars and table widths, tab by tab
    for tab in ("Images", "Attention", "Saliency"):
        _check_tab(page, tab)
    _tab(page, "Compare")
    _choose(page, "Second policy", "tiny_sp")
    page.wait_for_function("() => document.body.innerText.includes('RMS difference')", timeout=60_000)
    _check_tab(page, "Compare")
    _tab(page, "Support")
    page.get_by_role("button", name="Draw a target box (click two corners on the RGB image)").click()
    # each click is answered before the next (the server may handle a pick before the button's message
    # on a loaded machine; a hidden tab's text is in textContent, not in innerText)
    page.wait_for_function("() => document.body.textContent.includes('Click the first corner')", timeout=60_000)
    _tab(page, "Images")
    _pick(page, RGB_LABEL, 0.30, 0.30)
    page.wait_for_function("() => document.body.textContent.includes('First corner at')", timeout=60_000)
    _pick(page, RGB_LABEL, 0.55, 0.70)
    _tab(page, "Support")
    page.wait_for_function("() => document.body.innerText.includes('N_eff')", timeout=60_000)
    _check_tab(page, "Support")
    page.screenshot(path=str(tmp_path / "support.png"))

    # the automatic swap pairs: a table of episode ids, none wrapping onto three lines
    _tab(page, "Swaps")
    page.get_by_role("button", name="Automatic pairs (stack_extract, all stack_extract episodes)").click()
    page.wait_for_function("() => /\\d+ automatic pairs/.test(document.body.innerText)", timeout=60_000)
    seen = _check_tab(page, "Swaps")
    assert any("ep0@" in t["text"] for t in seen), seen  # the pairs' table, ids without their folder

    # a click on the timeline's demonstrated curve at frame 2 goes to frame 2
    _tab(page, "Timeline")
    page.wait_for_function("() => [...document.querySelectorAll('.js-plotly-plot')].some(g => g.offsetParent && "
                           "g.layout && g.layout.meta === 'timeline' && g.data && g.data.length)", timeout=30_000)
    page.wait_for_timeout(500)
    x, y = page.evaluate(TIMELINE_POINT, 2)
    page.mouse.move(x, y)
    page.wait_for_timeout(200)
    page.mouse.click(x, y)
    page.wait_for_function(READY.format(t=2), timeout=30_000)

    # the play button shows that it plays, and playback hands back a fully drawn frame on pause
    page.get_by_role("button", name="▶ play").click()
    page.get_by_role("button", name="❚❚ pause").wait_for(timeout=15_000)
    page.wait_for_function("() => document.body.innerText.includes('playing t=')", timeout=15_000)
    page.get_by_role("button", name="❚❚ pause").click()
    page.get_by_role("button", name="▶ play").wait_for(timeout=15_000)
    page.wait_for_function("() => /ready t=\\d+/.test(document.body.innerText)", timeout=60_000)
    assert not [e for e in page.errors if "pageerror" in e]
    assert page.gate.outside == []
