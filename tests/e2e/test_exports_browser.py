"""Saving what the viewer shows, in a real browser: the Images tab's depth map and the Attention tab's
highlighted map as PNG / SVG with their colour bar and as CSV, the head table as CSV (links that
name the view on screen, files read back against the frame's own numbers), a table on screen through
its own CSV button, and a plot through its toolbar's PNG button and the SVG button beside it (real
downloads)."""

from __future__ import annotations

import csv
import io
import xml.etree.ElementTree as ET
from urllib.parse import parse_qs, urlsplit

import cv2
import numpy as np
import pytest

from test_browser import READY
from tests_e2e_helpers import colorbar_strips

from workbench import imaging
from workbench.viewer.links import link

pytestmark = pytest.mark.e2e

EP, FRAME = "stack_extract:ep1", 2
HREFS = """(what) => [...document.querySelectorAll('a')].filter(a => a.offsetParent && a.href.includes('/api/export/' + what))
  .map(a => [a.textContent.trim(), a.href])"""


def _links(page, what: str, n: int = 3) -> dict[str, str]:
    page.wait_for_function(f"() => ({HREFS})({what!r}).length >= {n}", timeout=60_000)
    return dict(page.evaluate(HREFS, what))


def _q(url: str) -> dict[str, str]:
    return {k: v[0] for k, v in parse_qs(urlsplit(url).query).items()}


def _png(b: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]


def _local_depth(e2e_data) -> np.ndarray:
    from workbench.session import Session

    s = Session([], [e2e_data["stack"]])
    d = np.asarray(s.observation(EP, FRAME).depth, np.float64)
    return np.where(np.isfinite(d) & (d > 0), d, np.nan)


def test_maps_and_tables_save_as_png_svg_csv_and_plots_download(page, server, e2e_data, tmp_path):
    page.goto(link(server.info["viewer"], policy="tiny_sp", episode=EP, frame=FRAME, patch=(1, 2)))
    page.wait_for_selector("canvas", timeout=60_000)
    page.wait_for_function(READY.format(t=FRAME), timeout=120_000)
    assert "Save the depth map:" in page.inner_text("body")

    # the depth map: the links name the shown episode and frame; the files are that frame's depth
    depth = _links(page, "depth")
    assert set(depth) == {"PNG", "SVG", "CSV"}
    assert _q(depth["PNG"]) == {"episode": EP, "frame": str(FRAME)}
    d = _local_depth(e2e_data)
    lo, hi = np.nanpercentile(d, 1), np.nanpercentile(d, 99)
    r = page.request.get(depth["PNG"])
    assert r.ok and r.headers["content-type"] == "image/png"
    img = _png(r.body())
    assert np.array_equal(img[:d.shape[0], :d.shape[1]], imaging.colormap(d, lo, hi, "turbo"))
    assert [b[3] for b in colorbar_strips(img[:, d.shape[1]:], cmaps=("turbo",))] == ["turbo"]
    svg = ET.fromstring(page.request.get(depth["SVG"]).text())
    assert svg.tag.endswith("svg") and [t.text for t in svg.iter("{http://www.w3.org/2000/svg}text")][-1] == "depth (m)"
    rows = list(csv.reader(io.StringIO(page.request.get(depth["CSV"]).text())))
    back = np.array([[float(x) if x else np.nan for x in row[1:]] for row in rows[1:]])
    assert np.allclose(back, d, equal_nan=True, rtol=1e-5)

    # the Attention tab: the highlight on screen (patch, block, head mean, colour scale) and the head table
    page.get_by_role("tab", name="Attention", exact=True).click()
    page.wait_for_function("() => document.body.innerText.includes('Save the highlight (block 0, mean over heads)')",
                           timeout=60_000)
    att = _links(page, "attention", n=4)
    q = _q(att["PNG"])
    assert {k: q[k] for k in ("policy", "episode", "frame", "row", "col", "block")} == \
        {"policy": "tiny_sp", "episode": EP, "frame": str(FRAME), "row": "1", "col": "2", "block": "0"}
    assert "head" not in q and float(q["vmax"]) > float(q["vmin"]) >= 0
    img = _png(page.request.get(att["PNG"]).body())
    assert colorbar_strips(img, cmaps=("viridis",))
    table = list(csv.DictReader(io.StringIO(page.request.get(att["head table CSV"]).text())))
    assert [(int(t["block"]), int(t["head"])) for t in table][:2] == [(0, 0), (0, 1)]
    # the table on screen: its own CSV button under it (the cells as shown, 4 significant digits)
    tb = page.locator("table.mantine-Table-table", has_text="entropy").first
    with page.expect_download(timeout=60_000) as dl:
        tb.locator("xpath=following-sibling::button[1]").click()
    shown = list(csv.reader(open(dl.value.path(), encoding="utf-8")))
    assert shown[0] == ["block", "head", "entropy", "dist", "self", "3x3", "peak", "w"]
    assert len(shown) == 1 + len(table) and shown[1][:2] == ["0", "0"]
    assert float(shown[1][2]) == pytest.approx(float(table[0]["entropy"]), rel=1e-3)
        # another highlight: the links follow it
    page.get_by_label("Highlight").click()
    page.get_by_role("option", name="block 1, head 0", exact=True).click()
    page.wait_for_function("() => document.body.innerText.includes('Save the highlight (block 1, head 0)')",
                           timeout=60_000)
    q = _q(_links(page, "attention", n=4)["CSV"])
    assert (q["block"], q["head"]) == ("1", "0")
    maps = list(csv.reader(io.StringIO(page.request.get(_links(page, "attention", n=4)["CSV"]).text())))
    assert len(maps) == 1 + 4 and len(maps[1]) == 1 + 8  # the 4x8 grid of tiny_sp

    # a plot: the toolbar's PNG button and the SVG button beside it download the figure
    page.get_by_role("tab", name="Timeline", exact=True).click()
    page.wait_for_function("() => [...document.querySelectorAll('.js-plotly-plot')].some(g => g.offsetParent && "
                           "g.layout && g.layout.meta === 'timeline' && g.data.length > 0 && "
                           "g.querySelector('.wb-save-svg'))", timeout=90_000)
    gd = page.locator(".js-plotly-plot:visible").filter(has=page.locator(".wb-save-svg")).first
    gd.hover()
    with page.expect_download(timeout=60_000) as dl:
        gd.locator('[data-title^="Download plot as a"]').click()
    dl.value.save_as(tmp_path / "plot.png")
    png = _png((tmp_path / "plot.png").read_bytes())
    assert png.shape[0] > 200 and png.shape[1] > 300
    with page.expect_download(timeout=60_000) as dl:
        gd.locator(".wb-save-svg").click()
    assert dl.value.suggested_filename == "timeline.svg"
    dl.value.save_as(tmp_path / "plot.svg")
    text = (tmp_path / "plot.svg").read_text()
    assert text.lstrip().startswith("<svg") and "frame" in text
    assert not [e for e in page.errors if "pageerror" in e]
