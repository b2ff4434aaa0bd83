"""The Gallery tab in a real browser, on two tiny recorded campaigns of two policies over the same
seeds (tests/app/gallery_toys.py, each policy's ``eval.results.jsonl``): filtering, a click on a
thumbnail, opening a failed episode at its failure frame (the URL names it), two rollouts side by
side on one synced timeline with the divergence frame marked, the table downloaded as CSV."""

from __future__ import annotations

import csv
import io
from urllib.parse import parse_qs, urlsplit

import pytest

from app_toys import save_tiny_policy
from gallery_toys import close_at, write_campaign
from servers import Served
from test_browser import IMG_FINGERPRINT, READY
from test_views import RECT, _choose
from workbench.deeplinks import link
from workbench.viewer.gallery import CSV, OPEN, OPEN_SIDE, SIDE, THUMBS

pytestmark = pytest.mark.e2e

A_LABEL = "campaign gA (stack_extract, 8 episodes): 4 failed"
B_LABEL = "campaign gB (stack_extract, 8 episodes): 4 failed"
PLOT = """(meta) => { const g = [...document.querySelectorAll('.js-plotly-plot')].find(g => g.layout && g.layout.meta === meta
  && g.offsetParent); return g ? {shapes: (g.layout.shapes || []).map(s => [s.x0, s.line.color]), n: g.data.length} : null; }"""


@pytest.fixture(scope="module")
def gallery_server(e2e_data, tmp_path_factory):
    root = tmp_path_factory.mktemp("gallery")
    a, b = save_tiny_policy(root / "gA", (4, 8)), save_tiny_policy(root / "gB", (2, 4), seed=1)
    write_campaign(a, a, n=8, name="eval")
    write_campaign(b, b, n=8, name="eval", shift=0.05, diverge_at=3)
    s = Served(["--policy", str(a), str(b), "--episodes", str(e2e_data["stack"]), "--recordings", str(root / "rec")])
    try:
        yield s
    finally:
        s.stop()


def _query(page) -> dict:
    return {k: v[0] for k, v in parse_qs(urlsplit(page.url).query).items()}


def _has(page, text: str, timeout: int = 60_000) -> None:
    page.wait_for_function("(t) => document.body.innerText.includes(t)", arg=text, timeout=timeout)


def test_filter_pick_and_open_a_failed_episode_at_its_failure_frame(page, gallery_server, tmp_path):
    page.set_viewport_size({"width": 1600, "height": 1000})
    page.goto(link(gallery_server.info["viewer"], tab="Gallery"))
    page.wait_for_selector("canvas", timeout=60_000)
    page.wait_for_function(READY.format(t=0), timeout=120_000)
    _has(page, "4 of 8 episodes shown")  # the failed ones, first source
    body = page.inner_text("body")
    assert "gA (stack_extract, 8 episodes)" in body and "empty" in body and "multi" in body
    _choose(page, "Failure class", "empty")
    _has(page, "2 of 8 episodes shown")
    page.wait_for_function(f"() => ({IMG_FINGERPRINT})({THUMBS!r}) !== null", timeout=60_000)
    # the thumbnails: 6 columns; the second tile is episode 5 (empty: 1, 5)
    x, y, w, h = page.evaluate(RECT, THUMBS)
    page.mouse.click(x + w * 1.5 / 6, y + h * 0.5)
    _has(page, "picked episode 5")
    page.get_by_role("button", name=OPEN, exact=True).click()
    _has(page, "opened ", timeout=120_000)
    t = close_at(5, 6)
    page.wait_for_function(READY.format(t=t), timeout=120_000)
    body = page.inner_text("body")
    assert f"eval_record:eval_000505 frame {t} · gA" in body
    assert "grasp missed: the first close command" in body
    page.wait_for_function("() => new URLSearchParams(location.search).get('frame') === '%d'" % t, timeout=30_000)
    q = _query(page)
    assert q["episode"] == "eval_record:eval_000505" and q["tab"] == "Gallery" and q["policy"] == "gA"
    page.screenshot(path=str(tmp_path / "gallery.png"), full_page=True)
    assert not [e for e in page.errors if "pageerror" in e]
    assert page.gate.outside == []


def test_side_by_side_on_one_synced_timeline_and_csv(page, gallery_server, tmp_path):
    page.set_viewport_size({"width": 1600, "height": 1000})
    page.goto(link(gallery_server.info["viewer"], tab="Gallery"))
    page.wait_for_selector("canvas", timeout=60_000)
    page.wait_for_function(READY.format(t=0), timeout=120_000)
    _has(page, "4 of 8 episodes shown")
    _choose(page, "Compare with (the same seed)", B_LABEL)
    page.get_by_role("button", name=OPEN_SIDE, exact=True).click()  # episode 1 (the first row)
    _has(page, "opened ", timeout=120_000)
    page.wait_for_function(READY.format(t=5), timeout=120_000)  # x differs more every frame from 3 on: the last
    assert "diverge most" in page.inner_text("body")
    page.wait_for_function(f"() => ({IMG_FINGERPRINT})({SIDE!r}) !== null", timeout=60_000)
    page.wait_for_function(f"() => ({PLOT})('divergence') !== null", timeout=60_000)
    shapes = page.evaluate(PLOT, "divergence")["shapes"]
    assert [5.0, "rgb(214,39,40)"] in shapes and [5.0, "magenta"] in shapes
    assert _query(page).get("compare") == "gB"
    before = page.evaluate(IMG_FINGERPRINT, SIDE)
    # the main timeline drives both rollouts
    page.locator("body").click(position={"x": 5, "y": 5})
    page.keyboard.press("ArrowLeft")
    page.wait_for_function(READY.format(t=4), timeout=60_000)
    page.wait_for_function(f"() => ({PLOT})('divergence') && ({PLOT})('divergence').shapes.some(s => s[0] === 4 && s[1] === 'magenta')",
                           timeout=60_000)
    page.wait_for_function(f"(b) => JSON.stringify(({IMG_FINGERPRINT})({SIDE!r})) !== JSON.stringify(b)", arg=before,
                           timeout=60_000)
    page.screenshot(path=str(tmp_path / "gallery_side.png"), full_page=True)
    # the table as CSV: a download whose rows are the filtered rows
    with page.expect_download(timeout=60_000) as dl:
        page.get_by_role("button", name=CSV, exact=True).click()
    text = open(dl.value.path(), encoding="utf-8").read()
    rows = list(csv.DictReader(io.StringIO(text)))
    assert [int(r["index"]) for r in rows] == [1, 3, 5, 7] and {r["failure"] for r in rows} == {"empty", "multi"}
    assert dl.value.suggested_filename == "campaign_gA.csv"
    # sorted by failure class: the empty grasps first (1, 5), then the multi-object ones (3, 7); the table follows
    _choose(page, "Sort by", "failure")
    page.wait_for_function("""() => { const t = [...document.querySelectorAll('table')].find(t => t.innerText.includes('first close'));
        return t && [...t.querySelectorAll('tbody tr')].map(r => r.cells[0].innerText.trim()).join(',') === '1,5,3,7'; }""",
                           timeout=60_000)
    with page.expect_download(timeout=60_000) as dl:
        page.get_by_role("button", name=CSV, exact=True).click()
    rows = list(csv.DictReader(io.StringIO(open(dl.value.path(), encoding="utf-8").read())))
    assert [int(r["index"]) for r in rows] == [1, 5, 3, 7]
    assert not [e for e in page.errors if "pageerror" in e]
    assert page.gate.outside == []
