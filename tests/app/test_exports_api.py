"""/api/export: maps as PNG / SVG with their colour bar and as CSV, the head statistics as CSV; the
files read back against the frame's own numbers; bad input as 4xx."""

from __future__ import annotations

import base64
import csv
import io
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from workbench import imaging
from workbench.api import ApiConfig, create_app

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "e2e"))
from tests_e2e_helpers import colorbar_strips  # noqa: E402

EP = "stack_extract:ep1"
SVG = "{http://www.w3.org/2000/svg}"


@pytest.fixture(scope="module")
def client(session):
    with TestClient(create_app(session, ApiConfig(version="test"))) as c:
        c.session = session
        yield c


def _png(content: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(content, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]


def _depth(client) -> tuple[np.ndarray, float, float]:
    d = np.asarray(client.session.observation(EP, 2).depth, np.float64)
    ok = np.isfinite(d) & (d > 0)
    return np.where(ok, d, np.nan), float(np.percentile(d[ok], 1)), float(np.percentile(d[ok], 99))


def test_depth_png_is_the_map_and_its_colour_bar(client):
    r = client.get("/api/export/depth.png", params={"episode": EP, "frame": 2})
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert r.headers["content-disposition"] == 'attachment; filename="depth_2.png"'
    img = _png(r.content)
    d, lo, hi = _depth(client)
    want = imaging.colormap(d, lo, hi, "turbo")
    assert np.array_equal(img[:d.shape[0], :d.shape[1]], want)
    bars = colorbar_strips(img[:, d.shape[1]:], cmaps=("turbo",))
    assert bars and bars[0][3] == "turbo"


def test_depth_svg_embeds_the_map_and_draws_the_bar_in_vector_form(client):
    r = client.get("/api/export/depth.svg", params={"episode": EP, "frame": 2})
    assert r.status_code == 200 and r.headers["content-type"].startswith("image/svg+xml")
    root = ET.fromstring(r.text)
    img = root.find(f"{SVG}image")
    href = img.get("{http://www.w3.org/1999/xlink}href")
    assert href.startswith("data:image/png;base64,")
    d, lo, hi = _depth(client)
    assert np.array_equal(_png(base64.b64decode(href.split(",", 1)[1])), imaging.colormap(d, lo, hi, "turbo"))
    stops = root.findall(f"{SVG}defs/{SVG}linearGradient/{SVG}stop")
    lut = imaging.colormap(np.linspace(hi, lo, 256)[:, None], lo, hi, "turbo")[:, 0]
    assert stops[0].get("stop-color") == "rgb({},{},{})".format(*lut[0]) and stops[-1].get("stop-color") == \
        "rgb({},{},{})".format(*lut[-1])
    texts = [t.text for t in root.iter(f"{SVG}text")]
    assert texts[0] == f"{hi:.3g}" and texts[-2] == f"{lo:.3g}" and texts[-1] == "depth (m)"


def test_depth_csv_round_trip(client):
    r = client.get("/api/export/depth.csv", params={"episode": EP, "frame": 2})
    rows = list(csv.reader(io.StringIO(r.text)))
    d, _, _ = _depth(client)
    assert rows[0][0] == "row\\col (m)" and len(rows) == d.shape[0] + 1 and len(rows[1]) == d.shape[1] + 1
    back = np.array([[float(x) if x else np.nan for x in row[1:]] for row in rows[1:]])
    assert np.allclose(back, d, equal_nan=True, rtol=1e-5)


def test_attention_map_and_head_table(client):
    b = client.session.analysis("tiny_sp", EP, 1).attention
    m = np.asarray(b.patch(1, 2).maps, np.float64)
    r = client.get("/api/export/attention.csv", params={"policy": "tiny_sp", "episode": EP, "frame": 1, "row": 1,
                                                         "col": 2, "block": 1, "head": 0})
    back = np.array([[float(x) for x in row[1:]] for row in list(csv.reader(io.StringIO(r.text)))[1:]])
    assert np.allclose(back, m[1, 0], rtol=1e-5)
    r = client.get("/api/export/attention.png", params={"policy": "tiny_sp", "episode": EP, "frame": 1, "row": 1,
                                                         "col": 2})
    img = _png(r.content)
    mean = m[0].mean(0)
    k = 320 // mean.shape[1]
    want = imaging.upscale(imaging.colormap(mean, 0.0, float(mean.max()), "viridis"), k)
    assert np.array_equal(img[:want.shape[0], :want.shape[1]], want)
    assert colorbar_strips(img[:, want.shape[1]:], cmaps=("viridis",))
    # on the viewer's colour scale: vmin..vmax as asked
    r = client.get("/api/export/attention.png", params={"policy": "tiny_sp", "episode": EP, "frame": 1, "row": 1,
                                                         "col": 2, "block": 1, "head": 0, "vmin": 0, "vmax": 1})
    want = imaging.upscale(imaging.colormap(m[1, 0], 0.0, 1.0, "viridis"), k)
    assert np.array_equal(_png(r.content)[:want.shape[0], :want.shape[1]], want)
    r = client.get("/api/export/attention_heads.csv", params={"policy": "tiny_sp", "episode": EP, "frame": 1,
                                                               "row": 1, "col": 2})
    rows = list(csv.DictReader(io.StringIO(r.text)))
    stats = b.patch(1, 2).stats
    assert len(rows) == len(stats) and int(rows[0]["block"]) == stats[0].block
    assert float(rows[0]["entropy"]) == pytest.approx(stats[0].entropy, rel=1e-5)


@pytest.mark.parametrize("url,params,status,text", [
    ("/api/export/depth.gif", {"episode": EP, "frame": 0}, 422, "should match pattern"),
    ("/api/export/depth.png", {"episode": EP, "frame": 99}, 400, "frame 99"),
    ("/api/export/depth.png", {"episode": "nope:ep", "frame": 0}, 404, "nope:ep"),
    ("/api/export/attention.png", {"policy": "tiny_sp", "episode": EP, "frame": 0, "row": 9, "col": 0}, 400,
     "outside the 4x8 grid"),
    ("/api/export/attention.png", {"policy": "tiny_sp", "episode": EP, "frame": 0, "row": 0, "col": 0, "block": 7},
     400, "block 7 does not exist"),
    ("/api/export/attention.png", {"policy": "tiny_sp", "episode": EP, "frame": 0, "row": 0, "col": 0, "vmin": 0.5,
                                   "vmax": 0.5}, 400, "not a finite range with vmax > vmin"),
    ("/api/export/attention.png", {"policy": "tiny_mlp", "episode": EP, "frame": 0, "row": 0, "col": 0}, 4, ""),
])
def test_bad_export_requests_are_4xx(client, url, params, status, text):
    r = client.get(url, params=params)
    if status == 4:
        assert 400 <= r.status_code < 500, r.text
        return
    assert r.status_code == status, r.text
    j = r.json()
    assert text in str(j.get("message") or "") + str(j.get("detail")), j
