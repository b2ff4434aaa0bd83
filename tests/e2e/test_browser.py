"""The workbench in a real browser (Playwright driving Debian's Chromium, software WebGL)."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

pytestmark = pytest.mark.e2e

READY = "() => document.body.innerText.includes('ready t={t}')"
# a cheap fingerprint of a GUI image's pixels (GUI images are <img> elements below their label)
IMG_FINGERPRINT = """(label) => {
  const t = [...document.querySelectorAll('p,div,span')].find(e => e.childElementCount === 0 && e.textContent.trim() === label);
  if (!t) return null;
  const img = t.parentElement.querySelector('img');
  if (!img || !img.complete || !img.naturalWidth) return null;
  const c = document.createElement('canvas'); c.width = img.naturalWidth; c.height = img.naturalHeight;
  const g = c.getContext('2d'); g.drawImage(img, 0, 0);
  const d = g.getImageData(0, 0, c.width, c.height).data;
  let h = 0; for (let i = 0; i < d.length; i += 3) { h = (h * 31 + d[i]) >>> 0; }
  return [c.width, c.height, h];
}"""


def _shot(page, path, clip=None) -> np.ndarray:
    data = page.screenshot(path=str(path), clip=clip)
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)


def _changed(a: np.ndarray, b: np.ndarray) -> float:
    """The fraction of pixels that differ visibly between two pictures of the scene."""
    return float((np.abs(a.astype(int) - b.astype(int)).sum(-1) > 30).mean())


def _settled_shot(page, path, clip, differ_from: np.ndarray | None = None, timeout: float = 30.0) -> np.ndarray:
    """A picture of ``clip`` once the scene has stopped moving (two pictures in a row agree) and, with
    ``differ_from``, once it differs from that picture (the change asked for was drawn). At the deadline
    the latest picture is returned, for the caller's assertion to judge."""
    end = time.monotonic() + timeout
    prev = None
    while True:
        img = _shot(page, path, clip)
        moved = differ_from is None or _changed(differ_from, img) > 0.001
        if moved and prev is not None and _changed(prev, img) < 0.0002:
            return img
        if time.monotonic() > end:
            return img
        prev = img if moved else None
        page.wait_for_timeout(100)


def _scene_clip(page) -> dict:
    box = page.locator("canvas").first.bounding_box()
    return {"x": box["x"], "y": box["y"], "width": box["width"] * 0.38, "height": box["height"]}  # left of the GUI


def _open_viewer(page, server, t: int = 0) -> None:
    page.goto(server.info["viewer"])
    page.wait_for_selector("canvas", timeout=60_000)
    page.wait_for_function(READY.format(t=t), timeout=120_000)


def test_landing_page(page, server, tmp_path):
    page.goto(server.info["url"])
    page.wait_for_function("() => document.getElementById('status').textContent.includes('policies')",
                           timeout=30_000)
    page.screenshot(path=str(tmp_path / "landing.png"), full_page=True)
    text = page.inner_text("body")
    assert "tiny_sp" in text and "stack_extract:ep0" in text
    assert page.get_attribute("#viewer-link", "href") == server.info["viewer"]
    assert page.errors == []
    assert page.gate.outside == []
    page.goto(server.api + "/docs")
    page.wait_for_selector(".swagger-ui .info", timeout=30_000)
    page.screenshot(path=str(tmp_path / "docs.png"))
    assert page.gate.outside == [] and page.errors == []


def test_viewer_canvas_attention_click_and_frame_slider(page, server, tmp_path):
    _open_viewer(page, server)
    scene = _shot(page, tmp_path / "viewer.png", _scene_clip(page))
    assert scene.std() > 5 and len(np.unique(scene.reshape(-1, 3), axis=0)) > 50  # not blank

    # attention: look through the reference camera, click two different places of the image plane
    page.get_by_role("tab", name="Attention").click()
    page.wait_for_function(f"() => ({IMG_FINGERPRINT})('Attention maps') !== null", timeout=30_000)
    overview = _shot(page, tmp_path / "before_reference_view.png", _scene_clip(page))
    page.get_by_role("button", name="View through the reference camera").click()
    _settled_shot(page, tmp_path / "reference_view.png", _scene_clip(page), differ_from=overview)
    box = page.locator("canvas").first.bounding_box()
    clicks = [(0.10, 0.35), (0.30, 0.70)]  # left of the (wide) control column
    prints, patches = [], []
    for fx, fy in clicks:
        before = page.evaluate(IMG_FINGERPRINT, "Attention maps")
        page.mouse.click(box["x"] + box["width"] * fx, box["y"] + box["height"] * fy)
        page.wait_for_function(f"(b) => JSON.stringify(({IMG_FINGERPRINT})('Attention maps')) !== JSON.stringify(b)",
                               arg=before, timeout=30_000)
        prints.append(page.evaluate(IMG_FINGERPRINT, "Attention maps"))
        patches.append(page.locator("text=RGB patch").first.inner_text())
        page.screenshot(path=str(tmp_path / f"attention_click{len(prints)}.png"))
    assert prints[0] != prints[1]  # different patches, different attention pixels
    assert patches[0] != patches[1]

    # frame slider: the point cloud changes with the frame
    page.get_by_role("tab", name="Images").click()
    page.mouse.move(box["x"] + 5, box["y"] + 5)
    # back to a 3-D view: the overview is the camera the viewer opens with
    clip = _scene_clip(page)
    near = _shot(page, tmp_path / "before_overview.png", clip)
    page.get_by_role("button", name="Overview of the table").click()
    a = _settled_shot(page, tmp_path / "frame0.png", clip, differ_from=near)
    slider = page.get_by_role("slider").first
    slider.focus()
    page.keyboard.press("ArrowRight")
    page.keyboard.press("ArrowRight")
    page.wait_for_function(READY.format(t=2), timeout=60_000)
    b = _settled_shot(page, tmp_path / "frame2.png", clip, differ_from=a)
    changed = _changed(a, b)
    assert changed > 0.001, f"only {changed:.5f} of the scene's pixels changed"
    assert not [e for e in page.errors if "pageerror" in e]
    assert page.gate.outside == []


def test_token_protected_viewer_through_the_proxy(browser, e2e_data, tmp_path):
    """With a token the viewer is served by the API's proxy (/viewer/, websocket /viewer/ws) and works."""
    from servers import Served

    from tests_e2e_helpers import new_page

    with Served(["--policy", str(e2e_data["policies"] / "tiny_sp"), "--episodes", str(e2e_data["stack"]),
                 "--token", "e2e-token-1234"]) as s:
        pg, ctx = new_page(browser)
        try:
            pg.goto(s.api + "/viewer/")  # no token: refused
            assert "needs its token" in pg.inner_text("body")
            assert "e2e-token" not in s.info["viewer"]  # the printed URL never carries the token
            pg.goto(s.api + "/?token=e2e-token-1234")  # once: the token goes into a cookie, out of the URL
            assert "token" not in pg.url
            pg.goto(s.info["viewer"])
            pg.wait_for_selector("canvas", timeout=60_000)
            pg.wait_for_function(READY.format(t=0), timeout=120_000)
            pg.screenshot(path=str(tmp_path / "proxied_viewer.png"))
            # a deep link through the proxy: restored, and the URL keeps viser's websocket key
            from workbench.viewer.links import link

            pg.goto(link(s.info["viewer"], episode="stack_extract:ep1", frame=2))
            pg.wait_for_function(READY.format(t=2), timeout=120_000)
            pg.wait_for_function("() => { const q = new URLSearchParams(location.search); return q.get('frame') === '2'"
                                 " && q.get('episode') === 'stack_extract:ep1' && q.get('policy') === 'tiny_sp'; }",
                                 timeout=30_000)
            assert "websocket=ws://" in pg.url and "/viewer/ws" in pg.url
            assert pg.gate.outside == []
            assert not [e for e in pg.errors if "pageerror" in e]
        finally:
            ctx.close()


def test_rerun_web_viewer_loads_the_recording_and_nothing_from_outside(page, server, tmp_path):
    """rerun's web viewer is served by the API with a policy that keeps every request on this origin
    (the viewer's usage reporting, update check and web fonts are blocked by the browser)."""
    import httpx

    rec = httpx.post(server.api + "/api/recordings", json={"policy": "tiny_sp", "episode": "stack_extract:ep0",
                                                           "stop": 2}, timeout=120).json()
    rrd = []
    page.on("response", lambda r: rrd.append(r.status) if "/api/recordings/" in r.url and ".rrd" in r.url else None)
    page.goto(server.api + rec["viewer"])
    assert "/rerun/?url=" in page.url
    page.wait_for_function("() => document.querySelector('canvas') !== null", timeout=60_000)
    page.wait_for_timeout(3000)
    deadline = 60
    while not rrd and deadline > 0:
        page.wait_for_timeout(1000)
        deadline -= 1
    assert rrd == [200]  # the page fetched the recording from the API
    assert page.gate.outside == []
    blocked = [e for e in page.errors if "Content Security Policy" in e]
    assert blocked  # the viewer did try to reach outside, and the browser stopped it before the network
