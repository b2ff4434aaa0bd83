"""Episodes the API must still reach or refuse clearly: ids with ``/`` (a folder of folders) and
``#`` (a second root of the same name), a stored frame with a NaN state (422 naming frame and
field, never 200 with nulls), and recordings that are never silently replaced."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app_toys import write_episode
from workbench.api import ApiConfig, create_app


@pytest.fixture(scope="module")
def nested(app_data, tmp_path_factory):
    """Episodes two folders deep under two roots of the same name, plus one with a NaN state."""
    from workbench.session import Session

    base = tmp_path_factory.mktemp("nested")
    write_episode(base / "one" / "runs" / "day1" / "ep0", frames=3, seed=4)
    write_episode(base / "two" / "runs" / "day1" / "ep0", frames=3, seed=5)
    bad = write_episode(base / "one" / "runs" / "broken" / "ep0", frames=4, seed=6)
    import zarr

    st = zarr.open_array(str(bad / "data" / "state"), mode="r+")
    row = np.asarray(st[2]).copy()
    row[1] = np.nan
    st[2] = row  # written behind the episode writer's back (it refuses non-finite state)
    rec = base / "recordings"
    s = Session(sorted(app_data["policies"].iterdir()), [base / "one" / "runs", base / "two" / "runs"],
                data_roots=[app_data["root"], base], recordings_dir=rec)
    app = create_app(s, ApiConfig(version="test"))
    with TestClient(app) as c:
        yield {"client": c, "session": s, "recordings": rec}


def test_ids_with_slashes_and_hashes_reach_every_get_route(nested):
    c = nested["client"]
    ids = [e["id"] for e in c.get("/api/episodes").json()["episodes"]]
    assert {"runs:day1/ep0", "runs:day1/ep0#2", "runs:broken/ep0"} == set(ids)
    for eid in ("runs:day1/ep0", "runs:day1/ep0#2"):
        enc = eid.replace("#", "%23")
        r = c.get(f"/api/episodes/{enc}")
        assert r.status_code == 200, r.text
        assert r.json()["id"] == eid and r.json()["frames"] == 3
        # a percent-encoded slash reaches it as well
        assert c.get(f"/api/episodes/{enc.replace('/', '%2F')}").json()["id"] == eid
        f = c.get(f"/api/episodes/{enc}/frames/1", params={"policy": "tiny_sp"})
        assert f.status_code == 200, f.text
        f = f.json()
        assert f["episode"] == eid and f["frame"] == 1 and np.asarray(f["prediction"]["actions"]).shape == (6, 4)
        assert np.allclose(f["state"], [0.01, 0.0, 0.2, 0.04])
        for name in ("rgb", "wrist", "depth", "depth_color"):
            link = f["images"][name]
            assert "#" not in link  # the links are percent-encoded: a browser would cut '#...' off
            img = c.get(link)
            assert img.status_code == 200 and img.content[:8] == b"\x89PNG\r\n\x1a\n", (link, img.text[:200])
    # the two same-named episodes are told apart (different random images)
    a = c.get("/api/episodes/runs:day1/ep0/frames/0/rgb.png").content
    b = c.get("/api/episodes/runs:day1/ep0%232/frames/0/rgb.png").content
    assert a != b
    r = c.get("/api/episodes/runs:day1/nope/frames/0")
    assert r.status_code == 404 and "unknown episode 'runs:day1/nope'" in r.json()["detail"]
    r = c.get("/api/episodes/runs:day1/ep0/frames/7")
    assert r.status_code == 400 and "out of range" in r.json()["detail"]
    assert c.get("/api/episodes/runs:day1/ep0/frames/0/evil.png").status_code == 422


def test_diagnostics_reach_nested_ids(nested):
    c = nested["client"]
    r = c.post("/api/diagnostics/attention",
               json={"policy": "tiny_sp", "episode": "runs:day1/ep0#2", "frame": 2, "row": 1, "col": 1})
    assert r.status_code == 200, r.text
    assert r.json()["patch"] == [1, 1]


def test_nan_state_is_refused_naming_frame_and_field(nested):
    c = nested["client"]
    eid = "runs:broken/ep0"
    ok = c.get(f"/api/episodes/{eid}/frames/1", params={"policy": "tiny_sp"})
    assert ok.status_code == 200  # the finite frames of the episode stay readable
    want = f"episode {eid!r} frame 2: field 'state' holds non-finite values (NaN/inf) at index 1"
    for r in (c.get(f"/api/episodes/{eid}/frames/2"),
              c.get(f"/api/episodes/{eid}/frames/2", params={"policy": "tiny_sp"}),
              c.get(f"/api/episodes/{eid}/frames/2/rgb.png"),
              c.post("/api/diagnostics/saliency", json={"policy": "tiny_sp", "episode": eid, "frame": 2}),
              c.post("/api/diagnostics/attention", json={"policy": "tiny_sp", "episode": eid, "frame": 2,
                                                         "row": 0, "col": 0})):
        assert r.status_code == 422, (r.request.url, r.text)
        assert r.json()["detail"].startswith(want), r.json()
        assert "Traceback" not in r.text
    # probes choose their frames themselves: the whole episode is checked first
    r = c.post("/api/diagnostics/depth-edit", json={"policy": "tiny_sp", "episodes": [eid], "n_boot": 10,
                                                    "h_mm": [0, 10]})
    assert r.status_code == 422 and r.json()["detail"].startswith(want), r.text
    r = c.post("/api/recordings", json={"policy": "tiny_sp", "episode": eid})
    assert r.status_code == 422 and r.json()["detail"].startswith(want), r.text
    assert not list(nested["recordings"].glob(f"*broken*"))  # nothing half-written left behind


def test_nan_action_is_refused_too(nested, tmp_path):
    from workbench.errors import InvalidData
    from workbench.session import Session
    import zarr

    ep = write_episode(tmp_path / "eps" / "ep0", frames=3)
    act = zarr.open_array(str(ep / "data" / "action"), mode="r+")
    row = np.asarray(act[0]).copy()
    row[[0, 3]] = np.inf
    act[0] = row
    s = Session([], [tmp_path / "eps"], data_roots=[tmp_path])
    (eid,) = s.episode_ids()
    with pytest.raises(InvalidData, match=r"frame 0: field 'action' holds non-finite values \(NaN/inf\) at indices 0, 3"):
        s.observation(eid, 0)
    with pytest.raises(InvalidData, match="frame 0: field 'action'"):
        s.check_vectors(eid)
    assert s.observation(eid, 1).state.shape == (4,)


def _sha(p) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def test_recordings_are_never_silently_replaced(nested):
    from workbench.record import read_back

    c, rec = nested["client"], nested["recordings"]
    eid = "runs:day1/ep0"
    first = c.post("/api/recordings", json={"policy": "tiny_sp", "episode": eid})
    assert first.status_code == 201, first.text
    first = first.json()
    assert first["id"] == "tiny_sp__runs_day1_ep0" and first["frames"] == 3
    p1 = rec / f"{first['id']}.rrd"
    size1, sha1 = p1.stat().st_size, _sha(p1)
    assert size1 == first["bytes"]
    # the same policy and episode again, a shorter range: a new id, the first file byte for byte intact
    second = c.post("/api/recordings", json={"policy": "tiny_sp", "episode": eid, "stop": 1}).json()
    assert second["id"] == "tiny_sp__runs_day1_ep0-2" and second["frames"] == 1
    assert second["url"] == "/api/recordings/tiny_sp__runs_day1_ep0-2.rrd"
    assert p1.stat().st_size == size1 and _sha(p1) == sha1
    assert c.get(first["url"]).content == p1.read_bytes()
    assert read_back(p1)["frames"] == [0, 1, 2]
    assert read_back(rec / "tiny_sp__runs_day1_ep0-2.rrd")["frames"] == [0]
    third = c.post("/api/recordings", json={"policy": "tiny_sp", "episode": eid, "stop": 2}).json()
    assert third["id"] == "tiny_sp__runs_day1_ep0-3"
    listed = {x["id"]: x["bytes"] for x in c.get("/api/recordings").json()["recordings"]}
    assert listed[first["id"]] == size1 and {second["id"], third["id"]} <= set(listed)
    # replacing is asked for explicitly, and replaces the base id only
    sha2 = _sha(rec / f"{second['id']}.rrd")
    over = c.post("/api/recordings", json={"policy": "tiny_sp", "episode": eid, "stop": 2, "overwrite": True})
    assert over.status_code == 201 and over.json()["id"] == first["id"] and over.json()["frames"] == 2
    assert read_back(p1)["frames"] == [0, 1] and _sha(rec / f"{second['id']}.rrd") == sha2
    assert not list(rec.glob("*.part*"))
    r = c.post("/api/recordings", json={"policy": "tiny_sp", "episode": eid, "overwrite": "yes please"})
    assert r.status_code == 422


def test_export_episode_takes_the_next_free_name(session, tmp_path):
    from workbench.record import export_episode

    target = tmp_path / "r.rrd"
    target.write_bytes(b"an earlier recording")
    out = export_episode(session, None, "stack_extract:ep0", target, frames=[0])
    assert out["path"] == str(tmp_path / "r-2.rrd") and target.read_bytes() == b"an earlier recording"
    out = export_episode(session, None, "stack_extract:ep0", target, frames=[0], overwrite=True)
    assert out["path"] == str(target) and target.stat().st_size == out["bytes"] > 100
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r-2.rrd", "r.rrd"]
