"""/api/gallery on tiny recorded campaigns (tests/app/gallery_toys.py) and the bundled RQ2 study:
sources, filters and sorts against the results file, the failure frame by its definition, the
divergence of two policies on the same seeds, CSV round trip, thumbnails, bad input as 4xx."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import numpy as np
import pytest
from fastapi.testclient import TestClient

from gallery_toys import close_at, outcome, write_campaign
from workbench import triage
from workbench.api import ApiConfig, create_app
from workbench.session import Session
from workbench.studies import StudyLibrary

ROOT = Path(__file__).resolve().parents[2]
RQ2 = ROOT / "sample_data" / "studies" / "rq2"


@pytest.fixture(scope="module")
def camps(app_data, tmp_path_factory):
    root = tmp_path_factory.mktemp("camps")
    a = write_campaign(root, app_data["policies"] / "tiny_sp", n=8, name="a")
    b = write_campaign(root, app_data["policies"] / "tiny_sp_g2", n=8, name="b", shift=0.05, diverge_at=3)
    return root, a, b


@pytest.fixture
def client(app_data, camps, tmp_path):
    root, _, _ = camps
    session = Session([app_data["policies"] / "tiny_sp"], [app_data["stack"]], data_roots=[root, app_data["root"]],
                      recordings_dir=tmp_path / "rec")
    lib = StudyLibrary([RQ2])
    app = create_app(session, ApiConfig(version="test", viewer_url="http://127.0.0.1:9/", extras={"studies": lib}))
    with TestClient(app) as c:
        c.session = session
        yield c


def _add(client, path) -> str:
    r = client.post("/api/gallery/sources", json={"path": str(path)})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def test_sources_list_campaigns_study_cells_and_recordings(client, camps):
    _, a, _ = camps
    sid = _add(client, a)
    assert sid == "campaign:a"
    ids = [s["id"] for s in client.get("/api/gallery").json()["sources"]]
    assert "campaign:a" in ids and "recordings" in ids
    assert sum(i.startswith("study:rq2_pick_place/") for i in ids) == len(json.loads((RQ2 / "study.json").read_text())["cells"])
    s = next(s for s in client.get("/api/gallery").json()["sources"] if s["id"] == "campaign:a")
    assert s["episodes"] == 8 and s["failures"] == 4 and s["recorded"] == 8 and s["policy"] == "tiny_sp"


def test_filter_and_sort_follow_the_results_file(client, camps):
    _, a, _ = camps
    _add(client, a)
    r = client.get("/api/gallery/episodes", params={"source": "campaign:a", "outcome": "failed"}).json()
    assert r["total"] == 4 and [x["index"] for x in r["rows"]] == [1, 3, 5, 7]
    assert all(not x["success"] and x["failure"] == outcome(x["index"])["failure"] for x in r["rows"])
    assert r["facets"]["failure"] == ["empty", "multi"]
    r = client.get("/api/gallery/episodes", params={"source": "campaign:a", "failure": "empty"}).json()
    assert [x["index"] for x in r["rows"]] == [1, 5] and all(x["first_missed"] == "grasp" for x in r["rows"])
    r = client.get("/api/gallery/episodes", params={"source": "campaign:a", "sort": "seed", "descending": True,
                                                    "limit": 3, "offset": 1}).json()
    assert [x["seed"] for x in r["rows"]] == [506, 505, 504] and r["total"] == 8


def test_the_bundled_study_cell_sorted_by_first_close_distance(client):
    rep = json.loads((RQ2 / "analysis" / "positions_stereopatch-act-9x2-s0_heldout.json").read_text())
    key = next(c for c in json.loads((RQ2 / "study.json").read_text())["cells"]
               if json.loads((RQ2 / "cells" / c / "cell.json").read_text())["name"] == "stereopatch-act-9x2-s0")
    r = client.get("/api/gallery/episodes", params={"source": f"study:rq2_pick_place/{key}", "outcome": "failed",
                                                    "split": "heldout", "sort": "first_close_m"}).json()
    want = sorted(((e["err_object_m"], e["index"]) for e in rep["episodes"]
                   if not e["recorded_success"] and e["err_object_m"] is not None))
    got = [(x["first_close_m"], x["index"]) for x in r["rows"] if x["first_close_m"] is not None]
    assert [i for _, i in got] == [i for _, i in want] and np.allclose([d for d, _ in got], [d for d, _ in want])
    assert all(x["split"] == "heldout" and not x["success"] for x in r["rows"])
    # the shipped cell has no policy: opening says so (409), nothing registered
    n_eps = len(client.session.episode_ids())
    o = client.post("/api/gallery/open", json={"source": f"study:rq2_pick_place/{key}", "index": r["rows"][0]["index"]})
    assert o.status_code == 409 and "not bundled" in o.json()["detail"]
    assert len(client.session.episode_ids()) == n_eps


def test_open_a_failed_episode_at_its_failure_frame(client, camps):
    _, a, _ = camps
    _add(client, a)
    o = client.post("/api/gallery/open", json={"source": "campaign:a", "index": 1})
    assert o.status_code == 200, o.text
    j = o.json()
    assert j["frame"] == close_at(1, 6) and "grasp missed: the first close command" == j["why"]
    assert j["policy"] == "tiny_sp" and j["episode"] in client.session.episode_ids() and not j["rerun"]
    q = parse_qs(urlsplit(j["link"]).query)
    assert q["episode"] == [j["episode"]] and q["frame"] == [str(j["frame"])] and q["tab"] == ["Gallery"]
    # every milestone reached and still failed: the release after the first close
    j = client.post("/api/gallery/open", json={"source": "campaign:a", "index": 3}).json()
    assert j["frame"] == close_at(3, 6) + 2 and j["why"].endswith("the release after the first close")


def test_two_policies_on_the_same_start_state_diverge_where_the_actions_do(client, camps):
    _, a, b = camps
    _add(client, a)
    _add(client, b)
    j = client.post("/api/gallery/open", json={"source": "campaign:a", "index": 2, "compare": "campaign:b"}).json()
    d = j["divergence"]
    # x differs by 0.05 * (t - 2) from frame 3 on, over a 1.0 m range: the last frame differs most
    assert d["frames"] == 6 and d["frame"] == 5 and d["max"] == pytest.approx(0.05 * 3, abs=1e-6)
    assert d["distance"][:3] == [0.0, 0.0, 0.0]
    assert j["frame"] == 5 and j["compare"]["index"] == 2 and j["compare"]["policy"] == "tiny_sp_g2"
    assert parse_qs(urlsplit(j["link"]).query)["compare"] == ["tiny_sp_g2"]


def test_csv_round_trip(client, camps):
    _, a, _ = camps
    _add(client, a)
    r = client.get("/api/gallery/episodes.csv", params={"source": "campaign:a", "outcome": "failed", "sort": "index"})
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert [int(x["index"]) for x in rows] == [1, 3, 5, 7]
    assert [x["failure"] for x in rows] == ["empty", "multi", "empty", "multi"]
    assert rows[0]["milestones"] == "reach=1 grasp=0 lift=0" and rows[0]["recorded"] == "1"


def test_thumbnail_is_the_recorded_frame(client, camps):
    import cv2

    _, a, _ = camps
    _add(client, a)
    r = client.get("/api/gallery/thumb.png", params={"source": "campaign:a", "index": 2, "frame": 0, "width": 64})
    assert r.status_code == 200
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    assert img.shape == (32, 64, 3)
    assert np.allclose(img[1, 1], (20, 200, 30), atol=12)  # the 8x8 mark of episode 2, shrunk by 2


@pytest.mark.parametrize("method,url,body,status,text", [
    ("get", "/api/gallery/episodes?source=campaign:nope", None, 404, "no campaign 'nope'"),
    ("get", "/api/gallery/episodes?source=bogus", None, 422, "should match pattern"),
    ("get", "/api/gallery/episodes?source=campaign:a&sort=height", None, 422, "should match pattern"),
    ("get", "/api/gallery/episodes?source=campaign:a&outcome=maybe", None, 422, "should match pattern"),
    ("get", "/api/gallery/episodes?source=campaign:a&limit=0", None, 422, "greater than or equal to 1"),
    ("get", "/api/gallery/thumb.png?source=campaign:a&index=99", None, 404, "has no episode 99"),
    ("post", "/api/gallery/open", {"source": "campaign:a", "index": 99}, 404, "has no episode 99"),
    ("post", "/api/gallery/open", {"source": "campaign:a", "index": -1}, 422, "greater than or equal to 0"),
    ("post", "/api/gallery/open", {"source": "campaign:a", "index": 1, "extra": 1}, 422, "Extra inputs"),
    ("post", "/api/gallery/sources", {"path": "/etc"}, 403, "outside the data roots"),
    ("post", "/api/gallery/sources", {"path": "nowhere.jsonl"}, 404, "does not exist"),
])
def test_bad_input_is_a_4xx_with_a_reason(client, camps, method, url, body, status, text):
    _, a, _ = camps
    _add(client, a)
    r = client.get(url) if method == "get" else client.post(url, json=body)
    assert r.status_code == status, r.text
    j = r.json()
    assert text in (j.get("message") or "") + json.dumps(j.get("detail")), j


def test_a_file_that_is_no_results_file_is_a_400(client, camps, tmp_path):
    root, _, _ = camps
    bad = root / "bad.results.jsonl"
    bad.write_text('{"type": "something"}\n')
    r = client.post("/api/gallery/sources", json={"path": str(bad)})
    assert r.status_code == 400 and "is not an evaluation results file" in r.json()["detail"]


def test_failure_frame_and_divergence_definitions():
    a = np.array([[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1], [0, 0, 0, 1], [0, 0, 0, 0]], float)
    s = np.array([[0, 0, 0.3, 0], [0, 0, 0.1, 0], [0, 0, 0.2, 0], [0, 0, 0.2, 0], [0, 0, 0.2, 0]], float)
    assert triage.failure_frame(a, s, "grasp", False) == (2, "grasp missed: the first close command")
    assert triage.failure_frame(a, s, "place", False)[0] == 4
    assert triage.failure_frame(a * 0, s, "reach", False) == (1, "reach missed, the gripper never closed: its lowest point")
    assert triage.failure_frame(a, s, None, True)[0] == 2
    d = triage.divergence([[0, 0], [1, 0], [0, 3]], [[0, 0], [0, 0], [0, 0], [5, 5]], low=[0, 0], high=[2, 4])
    assert d["frames"] == 3 and d["frame"] == 2 and d["max"] == pytest.approx(0.75)
    assert d["distance"] == pytest.approx([0.0, 0.5, 0.75])
    with pytest.raises(triage.TriageError, match="do not match"):
        triage.divergence([[0, 0]], [[0, 0, 0]])
    with pytest.raises(triage.TriageError, match="unknown sort key"):
        triage.select([], sort="height")
