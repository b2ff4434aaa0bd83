"""Hover read-outs in a real browser: the mouse over the depth picture shows the pixel, its cell on
the policy's grid, the depth there in metres, the RGB and the highlighted attention weight of that
cell (numbers against the frame's own data); over the saliency overlay, the cell's saliency too;
the line follows the mouse."""

from __future__ import annotations

import re

import numpy as np
import pytest

from test_browser import READY

from workbench.viewer.images import DEPTH_LABEL, SCALE
from workbench.viewer.links import link
from workbench.viewer.saliency import OVERLAY_LABEL

pytestmark = pytest.mark.e2e

EP, FRAME, PATCH = "stack_extract:ep1", 2, (1, 2)
IMG_BOX = """(label) => {
  const t = [...document.querySelectorAll('p,div,span')].find(e => e.childElementCount === 0 && e.textContent.trim() === label);
  const img = t && t.parentElement.querySelector('img');
  if (!img || !img.complete || !img.naturalWidth || !img.offsetParent) return null;
  const r = img.getBoundingClientRect();
  return [r.x, r.y, r.width, r.height, img.naturalWidth, img.naturalHeight];
}"""
HOVER = "() => (document.body.innerText.match(/Hover \\(.*/) || [''])[0]"


def _hover(page, label: str, u: float, v: float, scale: float = SCALE) -> str:
    """Moves the mouse onto image pixel (u, v) of picture ``label`` and returns the read-out line (the
    move is repeated, from a pixel beside it, while the picture may still be the blank one drawn
    before the tab was shown)."""
    want = f"pixel ({u}, {v})"
    for _ in range(12):
        page.wait_for_function(f"() => ({IMG_BOX})({label!r}) !== null", timeout=60_000)
        x, y, w, h, nw, nh = page.evaluate(IMG_BOX, label)
        page.mouse.move(x + (u + 1.5) * scale * w / nw, y + (v + 0.5) * scale * h / nh)
        page.mouse.move(x + (u + 0.5) * scale * w / nw, y + (v + 0.5) * scale * h / nh)
        try:
            page.wait_for_function(f"(w) => ({HOVER})().includes(w)", arg=want, timeout=5_000)
            return page.evaluate(HOVER)
        except Exception:  # playwright's TimeoutError: move again
            continue
    raise AssertionError(f"no read-out of {want} on {label!r}; the line: {page.evaluate(HOVER)!r}")


def test_hovering_a_picture_reads_out_pixel_cell_depth_and_attention(page, server, e2e_data):
    from workbench.session import Session

    page.goto(link(server.info["viewer"], policy="tiny_sp", episode=EP, frame=FRAME, patch=PATCH))
    page.wait_for_selector("canvas", timeout=60_000)
    page.wait_for_function(READY.format(t=FRAME), timeout=120_000)
    s = Session([e2e_data["policies"] / "tiny_sp"], [e2e_data["stack"]])
    obs = s.observation(EP, FRAME)

    line = _hover(page, DEPTH_LABEL, 40, 20)
    assert line.startswith("Hover (Depth (m)): pixel (40, 20) · cell (1, 2) of 4x8 · "), line
    d = float(obs.depth[20, 40])
    assert f"depth {d:.3f} m" in line and "RGB ({}, {}, {})".format(*obs.rgb[20, 40, :3]) in line
    w = float(np.asarray(s.analysis("tiny_sp", EP, FRAME).attention.maps(*PATCH))[0].mean(0)[1, 2])
    got = re.search(r"attention (\S+) \(patch \(1, 2\), block 0, mean over heads\)", line)
    assert got and float(got.group(1)) == pytest.approx(w, rel=1e-3, abs=1e-6), line

    # the line follows the mouse: another pixel, another cell
    line = _hover(page, DEPTH_LABEL, 100, 50)
    assert "cell (3, 6) of 4x8" in line and f"depth {float(obs.depth[50, 100]):.3f} m" in line

    # over the saliency overlay: the cell's saliency over the map's max
    page.get_by_role("tab", name="Saliency", exact=True).click()
    line = _hover(page, OVERLAY_LABEL, 10, 5)
    m = np.asarray(s.analysis("tiny_sp", EP, FRAME).saliency.map, np.float64)
    got = re.search(r"saliency (\S+) of its max", line)
    assert line.startswith("Hover (Scene-token saliency over RGB): pixel (10, 5) · cell (0, 0) of 4x8"), line
    assert got and float(got.group(1)) == pytest.approx(m[0, 0] / m.max(), rel=2e-3), line
    assert not [e for e in page.errors if "pageerror" in e]
