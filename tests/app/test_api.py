"""The HTTP API through FastAPI's TestClient: endpoints, JSON shapes, PNGs, validation, confinement,
recordings, offline docs, the token guard."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from workbench.api import ApiConfig, create_app

EP = "stack_extract:ep0"


@pytest.fixture(scope="module")
def client(session):
    with TestClient(create_app(session, ApiConfig(version="test", viewer_url="http://127.0.0.1:1/"))) as c:
        yield c


def test_health_lists_and_frames(client):
    h = client.get("/api/health").json()
    assert h["status"] == "ok" and h["policies"] == 3 and h["episodes"] == 3 and not h["token_required"]
    pols = client.get("/api/policies").json()["policies"]
    assert {p["name"] for p in pols} == {"tiny_sp", "tiny_sp_g2", "tiny_mlp"}
    eps = client.get("/api/episodes").json()["episodes"]
    assert [e["id"] for e in eps] == ["stack_extract:ep0", "stack_extract:ep1", "stack_extract:ep2"]
    assert eps[0]["frames"] == 4 and eps[0]["calibrated"]
    f = client.get(f"/api/episodes/{EP}/frames/2", params={"policy": "tiny_sp"}).json()
    assert f["frame"] == 2 and len(f["state"]) == 4 and f["image_hw"] == [64, 128]
    assert np.asarray(f["prediction"]["actions"]).shape == (6, 4)
    assert np.asarray(f["camera"]["K"]).shape == (3, 3)
    rgb = cv2.imdecode(np.frombuffer(client.get(f["images"]["rgb"]).content, np.uint8), cv2.IMREAD_UNCHANGED)
    assert rgb.shape == (64, 128, 3)
    dep = cv2.imdecode(np.frombuffer(client.get(f["images"]["depth"]).content, np.uint8), cv2.IMREAD_UNCHANGED)
    assert dep.dtype == np.uint16 and dep[5, 5] == 1000 and dep[0, 0] == 0
    r = client.get(f"/api/episodes/{EP}/frames/2/right.png")
    assert r.status_code == 404 and "right image" in r.json()["detail"]


def test_not_found_and_out_of_range(client):
    assert client.get("/api/episodes/nope/frames/0").status_code == 404
    r = client.get(f"/api/episodes/{EP}/frames/99")
    assert r.status_code == 400 and "out of range" in r.json()["detail"]
    assert client.get(f"/api/episodes/{EP}/frames/abc").status_code == 422
    assert client.get(f"/api/episodes/{EP}/frames/0/evil.png").status_code == 422


def test_attention(client):
    body = {"policy": "tiny_sp", "episode": EP, "frame": 1, "row": 1, "col": 2, "maps": True, "points": True}
    d = client.post("/api/diagnostics/attention", json=body).json()
    assert d["patch"] == [1, 2] and d["blocks"] == 2 and len(d["heads"]) == 4
    maps = np.asarray(d["maps"])
    assert maps.shape == (2, 2, 4, 8) and np.allclose(maps.sum((-1, -2)), 1, atol=1e-4)
    assert len(d["points"]["points"]) == 32
    d2 = client.post("/api/diagnostics/attention", json={"policy": "tiny_sp", "episode": EP, "u": 40, "v": 30}).json()
    assert d2["patch"] == [1, 2]  # pixel (40, 30) on a 4x8 grid over 128x64 pixels
    r = client.post("/api/diagnostics/attention", json={"policy": "tiny_sp", "episode": EP, "row": 9, "col": 0})
    assert r.status_code == 400 and "outside the 4x8" in r.json()["detail"]
    r = client.post("/api/diagnostics/attention", json={"policy": "tiny_mlp", "episode": EP})
    assert r.status_code == 422 and r.json()["detail"].startswith("policy 'tiny_mlp' lacks attention capture: ")
    assert "no cross-attention" in r.json()["detail"]


def test_saliency_swap_support_profile(client):
    s = client.post("/api/diagnostics/saliency", json={"policy": "tiny_sp", "episode": EP, "frame": 0,
                                                         "maps": True}).json()
    assert np.asarray(s["perception"]).shape == (1, 4, 8) and 0 <= s["wrist_fraction"] <= 1
    w = client.post("/api/diagnostics/swap", json={"policy": "tiny_sp", "base": {"episode": EP, "frame": 1},
                                                     "donor": {"episode": "stack_extract:ep1", "frame": 1}}).json()
    assert w["mode"] == "single" and w["d_rgb"] > 0 and np.asarray(w["chunks"]["base"]).shape == (6, 4)
    a = client.post("/api/diagnostics/swap", json={"policy": "tiny_sp", "auto": True, "max_pairs": 4}).json()
    assert a["mode"] == "auto" and a["pairs"] == 4 and len(a["planned"]) == 4
    r = client.post("/api/diagnostics/swap", json={"policy": "tiny_sp", "auto": True,
                                                     "base": {"episode": EP, "frame": 0}})
    assert r.status_code == 422 and "auto=true takes no base or donor frame" in r.json()["message"]
    sp = client.post("/api/diagnostics/support", json={"policies": ["tiny_sp", "tiny_sp_g2"], "episode": EP,
                                                         "frame": 0, "box": [19.5, 19.5, 39.5, 39.5]}).json()
    assert [x["grid"] for x in sp["results"]] == [[4, 8], [2, 4]]
    assert sp["results"][0]["rho"] == pytest.approx(400 * 32 / 8192)
    p = client.post("/api/diagnostics/profile", json={"policy": "tiny_sp", "episode": EP, "reps": 2,
                                                        "warmup": 0}).json()
    assert p["budgets"][0]["label"] == "act" and p["budgets"][0]["serial_p95_ms"] > 0


@pytest.mark.parametrize("body", [
    {"policy": "tiny_sp", "episode": EP, "frame": -1},
    {"policy": "tiny_sp", "episode": EP, "frame": "zero"},
    {"policy": "tiny_sp", "episode": EP, "unknown_field": 1},
    {"episode": EP},
    [],
])
def test_malformed_bodies_get_422(client, body):
    r = client.post("/api/diagnostics/saliency", json=body)
    assert r.status_code == 422 and r.json()["message"]


def test_bad_support_box_and_non_json(client):
    r = client.post("/api/diagnostics/support", json={"policies": ["tiny_sp"], "episode": EP, "box": [5, 5, 1, 1]})
    assert r.status_code == 422 and "u1 > u0" in r.json()["message"]
    r = client.post("/api/diagnostics/support", json={"policies": ["tiny_sp"], "episode": EP, "box": [1, 2, 3]})
    assert r.status_code == 422
    r = client.post("/api/diagnostics/saliency", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422
    r = client.post("/api/diagnostics/saliency", content=b"x" * (2 << 20), headers={"content-type": "application/json"})
    assert r.status_code == 413


def test_paths_confined(client, app_data):
    for bad in ("../../../etc", "/etc/passwd", "episodes/../../.."):
        r = client.post("/api/episodes", json={"path": bad})
        assert r.status_code == 403 and "outside the data roots" in r.json()["detail"]
    r = client.post("/api/policies", json={"path": "policies/does_not_exist"})
    assert r.status_code == 404
    r = client.post("/api/episodes", json={"path": "episodes/stack_extract"})
    assert r.status_code == 201 and len(r.json()["ids"]) == 3  # already known: same ids
    assert client.get("/static/..%2Fpyproject.toml").status_code == 404
    assert client.get("/static/../pyproject.toml").status_code == 404
    assert client.get("/api/recordings/..%2F..%2Fetc%2Fpasswd.rrd").status_code in (400, 404)


def test_recording_round_trip(client, tmp_path):
    from workbench.record import read_back

    r = client.post("/api/recordings", json={"policy": "tiny_sp", "episode": EP, "patch": [1, 2], "stop": 3})
    assert r.status_code == 201, r.text
    rec = r.json()
    assert rec["frames"] == 3
    data = client.get(rec["url"]).content
    p = tmp_path / "x.rrd"
    p.write_bytes(data)
    back = read_back(p)
    assert back["frames"] == [0, 1, 2] and back["blueprints"] == 1
    for e in ("world/camera", "world/camera/rgb", "world/camera/depth", "world/points",
              "world/actions/predicted", "world/actions/demo", "attention/block0/head0", "saliency/overlay"):
        assert e in back["entities"]
    listed = client.get("/api/recordings").json()["recordings"]
    assert rec["id"] in [x["id"] for x in listed]
    r = client.post("/api/recordings", json={"policy": "tiny_sp", "episode": EP, "start": 3, "stop": 3})
    assert r.status_code == 422 or r.status_code == 400


def test_docs_and_landing_are_offline(client):
    html = client.get("/docs").text
    assert "/_swagger/swagger-ui-bundle.js" in html
    assert "cdn" not in html.lower() and "https://" not in html and "http://" not in html
    assert client.get("/_swagger/swagger-ui-bundle.js").status_code == 200
    assert client.get("/openapi.json").json()["info"]["title"] == "StereoPatch Workbench API"
    page = client.get("/").text
    assert "StereoPatch Workbench" in page and "https://" not in page and "http://" not in page
    js = client.get("/static/app.js").text
    assert "https://" not in js and "http://" not in js


def test_token_guard(session):
    app = create_app(session, ApiConfig(token="s3cret-token"))
    with TestClient(app) as c:
        assert c.get("/api/health").status_code == 401
        assert c.get("/api/health", headers={"Authorization": "Bearer wrong-token"}).status_code == 401
        assert c.get("/api/health", headers={"Authorization": "Bearer s3cret-token"}).status_code == 200
        assert c.get("/api/health", headers={"X-Workbench-Token": "s3cret-token"}).status_code == 200
        # a page opened with ?token= gets the cookie and is sent to the same address without the token
        r = c.get("/", params={"token": "s3cret-token", "x": "1"}, follow_redirects=False)
        assert r.status_code == 303 and r.headers["location"] == "/?x=1"
        assert "workbench_token=s3cret-token" in r.headers["set-cookie"] and "HttpOnly" in r.headers["set-cookie"]
        assert c.get("/static/app.js").status_code == 200  # the cookie now carries the token
        c.cookies.clear()
        assert c.get("/docs").status_code == 401
        with pytest.raises(Exception):
            with c.websocket_connect("/viewer/ws"):
                pass
