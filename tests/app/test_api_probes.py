"""The probe routes (depth edit, deletion curves) through FastAPI's TestClient: 200 with the
documented keys, clear 4xx for a bad region, an unknown episode, NaN, too much work."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from workbench.api import ApiConfig, create_app

EPS = ["stack_extract:ep0", "stack_extract:ep1"]


@pytest.fixture(scope="module")
def client(session):
    with TestClient(create_app(session, ApiConfig(version="test", viewer_url="http://127.0.0.1:1/"))) as c:
        yield c


def test_depth_edit_route(client):
    body = {"policy": "tiny_sp", "episodes": EPS, "frames": [1, 2], "h_mm": [-20, 0, 20], "n_boot": 100}
    r = client.post("/api/diagnostics/depth-edit", json=body)
    assert r.status_code == 200, r.text
    d = r.json()
    for key in ("slope", "slope_ci95", "control_slope", "control_slope_ci95", "frames", "h_mm", "geometric_slope"):
        assert key in d
    assert d["h_mm"] == [-20.0, 0.0, 20.0] and len(d["frames"]) == 4
    f = d["frames"][0]
    # the raised block of frame 0 (rows 20..39, cols 20..39 of 64x128 on a 4x8 grid), found in the depth
    assert f["region"] == {"r0": 1, "c0": 1, "r1": 2, "c1": 2, "cells": 4, "source": "depth"}
    assert f["control_region"]["cells"] == 4 and len(f["y"]) == 3
    assert d["slope_ci95"][0] <= d["slope"] <= d["slope_ci95"][1]
    given = client.post("/api/diagnostics/depth-edit", json={**body, "region": "0,0,1,1"}).json()
    assert given["frames"][0]["region"]["source"] == "given"


@pytest.mark.parametrize("patch, status, msg", [
    ({"region": "0,0,9,9"}, 400, "outside the 4x8 patch grid"),
    ({"region": "left"}, 422, "should match pattern"),
    ({"episodes": ["nope"]}, 404, "nope"),
    ({"frames": [99]}, 400, "out of range"),
    ({"h_mm": [5, 5]}, 422, "h_mm values must be different"),
    ({"h_mm": [0, 5, 2000]}, 422, "less than or equal to 1000"),
    ({"h_mm": list(range(41)), "frames": [0, 1, 2, 3], "episodes": EPS}, 400, "at most 200 per request"),
])
def test_depth_edit_bad_input(client, session, monkeypatch, patch, status, msg):
    monkeypatch.setattr(session, "MAX_PROBE_VARIANTS", 200)
    body = {"policy": "tiny_sp", "episodes": EPS[:1], "frames": [1], "h_mm": [-10, 0, 10], **patch}
    r = client.post("/api/diagnostics/depth-edit", json=body)
    assert r.status_code == status, r.text
    assert msg in str(r.json()["message" if status == 422 else "detail"])


def test_depth_edit_refuses_nan(client):
    raw = '{"policy": "tiny_sp", "episodes": ["stack_extract:ep0"], "h_mm": [NaN, 0, 10]}'
    r = client.post("/api/diagnostics/depth-edit", content=raw, headers={"content-type": "application/json"})
    assert r.status_code == 422 and "finite" in r.json()["message"]


def test_deletion_route(client):
    body = {"policy": "tiny_sp", "episodes": EPS[:1], "frames": [1], "k_max": 3, "block": 1, "n_random": 2}
    r = client.post("/api/diagnostics/deletion", json=body)
    assert r.status_code == 200, r.text
    d = r.json()
    for key in ("auc_attention", "auc_random", "auc_saliency", "k", "rgb_auc_attention", "curves", "rgb_curves"):
        assert key in d
    assert d["k"] == [1, 2, 3] and set(d["curves"]) == {"attention", "saliency", "random"}
    assert d["auc_attention"] == pytest.approx(sum(d["curves"]["attention"]) / 3)
    assert d["frames"][0]["query"] == [2, 2]  # the centre of the region (1, 1)..(2, 2), rounded half up
    m = client.post("/api/diagnostics/deletion", json={**body, "policy": "tiny_mlp", "block": 0}).json()
    assert m["auc_attention"] is None and "attention" not in m["curves"]  # no cross-attention
    for patch, status, msg in (({"block": 5}, 400, "fusion blocks 0..1"), ({"k_max": 40}, 400, "k_max must be in 1..32"),
                               ({"query": [9, 0]}, 400, "outside the 4x8 patch grid"),
                               ({"fill": "donor"}, 422, "needs a donor frame"),
                               ({"episodes": ["nope"]}, 404, "nope")):
        r = client.post("/api/diagnostics/deletion", json={**body, **patch})
        assert r.status_code == status, (patch, r.text)
        assert msg in r.json()["message" if status == 422 else "detail"], (patch, r.text)
    dn = client.post("/api/diagnostics/deletion", json={**body, "fill": "donor",
                                                       "donor": {"episode": EPS[1], "frame": 0}})
    assert dn.status_code == 200 and dn.json()["fill"] == "donor"


def test_probe_panel_figures_and_text(session):
    """The Probes panel's plotly figures and text, from real results."""
    import json

    from workbench.viewer.probes import deletion_figure, deletion_markdown, depth_edit_figure, depth_edit_markdown

    d = session.depth_edit("tiny_sp", EPS[:1], frames=[1], h_mm=(-10, 0, 10), n_boot=50).to_dict()
    fig = json.loads(depth_edit_figure(d).to_json())
    names = [t["name"] for t in fig["data"]]
    assert len(names) == 3 and names[0].startswith("target region") and names[2].startswith("geometric (-1.000)")
    assert fig["data"][0]["x"] == [-10.0, 0.0, 10.0] and fig["data"][0]["y"] == pytest.approx(d["y_mean"])
    # the geometric line passes through the target's h = 0 value with slope -1
    assert fig["data"][2]["y"][0] - fig["data"][2]["y"][1] == pytest.approx(10.0)
    assert "slope" in depth_edit_markdown(d) and "(depth)" in depth_edit_markdown(d)
    x = session.deletion("tiny_sp", EPS[:1], frames=[1], k_max=3, n_random=1).to_dict()
    fx = json.loads(deletion_figure(x).to_json())
    assert {t["name"] for t in fx["data"]} == {f"{m} {r}" for m in ("depth", "RGB")
                                              for r in ("attention", "saliency", "random")}
    assert all(t["x"] == [1.0, 2.0, 3.0] for t in fx["data"])
    md = deletion_markdown(x)
    assert "| depth |" in md and "| RGB |" in md and f"{x['auc_attention']:.4g}" in md
