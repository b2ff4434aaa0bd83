"""Damaged data and bad paths through the HTTP API (FastAPI's TestClient): invalid checkpoints and
episodes give 422, missing things 404, paths leading out 403, each with a message naming the file,
the field and the problem; a Session started with a broken policy lists it as unloadable with its
reason and serves the others."""

from __future__ import annotations

import json
import os
import shutil

import pytest
from app_toys import make_data
from fastapi.testclient import TestClient

from workbench.api import ApiConfig, create_app
from workbench.session import Session


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """A private copy of the app data (these tests damage it)."""
    import torch

    torch.set_num_threads(1)
    return make_data(tmp_path_factory.mktemp("api_errors"))


def _client(session):
    return TestClient(create_app(session, ApiConfig(version="test")), raise_server_exceptions=False)


def _broken_policy(data, name, edit, file="config.json"):
    d = data["root"] / "broken" / name
    if not d.exists():
        shutil.copytree(data["policies"] / "tiny_sp", d)
        m = json.loads((d / file).read_text())
        edit(m)
        (d / file).write_text(json.dumps(m))
    return d


BROKEN = {
    "weights_x": (lambda m: m.update(weights="x"), "config.json",
                  "config.json: weights: expected an object, got 'x' (a string)"),
    "encoders_list": (lambda m: m.update(encoders=["rgb"]), "config.json",
                      "config.json: encoders: expected an object, got ['rgb'] (a list)"),
    "n_samples_inf": (lambda m: m.update(n_samples=float("inf")), "stats.json",
                      "stats.json: n_samples: expected an integer, got inf"),
    "d_model_text": (lambda m: m["policy"]["act"].update(d_model="128"), "config.json",
                     "config.json: policy.act.d_model: expected an integer, got '128' (a string)"),
    "stats_width": (lambda m: m["state"].update(mean=[0.0] * 7, std=[1.0] * 7, min=[-1.0] * 7, max=[1.0] * 7),
                    "stats.json", "stats.json: state: statistics of 7 dimensions, but the policy config's state_dim is 4"),
    "std_zero": (lambda m: m["action"]["std"].__setitem__(0, 0.0), "stats.json",
                 "stats.json: action.std[0]: std is 0 but min -1.0 < max 1.0"),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_registering_an_invalid_checkpoint_is_422_and_registers_nothing(data, case):
    edit, file, msg = BROKEN[case]
    d = _broken_policy(data, case, edit, file)
    session = Session([], [], data_roots=[data["root"]])
    with _client(session) as c:
        r = c.post("/api/policies", json={"path": str(d)})
        assert r.status_code == 422, r.text
        assert f"{d}/{msg}" in r.json()["detail"]
        assert c.get("/api/policies").json()["policies"] == []


def test_a_session_lists_broken_policies_as_unloadable_and_serves_the_others(data):
    bad = {case: _broken_policy(data, case, *BROKEN[case][:2]) for case in ("weights_x", "stats_width")}
    session = Session([bad["weights_x"], data["policies"] / "tiny_sp", bad["stats_width"]], [data["stack"]],
                      data_roots=[data["root"]])
    assert session.loadable_policy_names() == ["tiny_sp"]
    with _client(session) as c:
        pols = {p["name"]: p for p in c.get("/api/policies").json()["policies"]}
        assert list(pols) == ["weights_x", "tiny_sp", "stats_width"]
        assert pols["tiny_sp"]["loadable"] and pols["tiny_sp"]["error"] is None
        for case in bad:
            assert not pols[case]["loadable"]
            assert f"{bad[case]}/{BROKEN[case][2]}" in pols[case]["error"]
        health = c.get("/api/health").json()
        assert health["policies"] == 3
        assert any("'weights_x' cannot be loaded" in m and "weights: expected an object" in m
                   for m in health["messages"])
        r = c.get("/api/episodes/stack_extract:ep0/frames/1", params={"policy": "weights_x"})
        assert r.status_code == 422 and "policy 'weights_x' cannot be loaded" in r.json()["detail"]
        r = c.post("/api/diagnostics/saliency", json={"policy": "stats_width", "episode": "stack_extract:ep0"})
        assert r.status_code == 422 and "state_dim is 4" in r.json()["detail"]
        r = c.get("/api/episodes/stack_extract:ep0/frames/1", params={"policy": "tiny_sp"})
        assert r.status_code == 200 and len(r.json()["prediction"]["actions"]) == 6


def test_tilde_paths(data):
    session = Session([], [], data_roots=[data["root"]])
    with _client(session) as c:
        for route in ("/api/policies", "/api/episodes"):
            r = c.post(route, json={"path": "~nosuchuser"})
            assert r.status_code == 404, r.text
            assert r.json()["detail"] == ("cannot expand '~nosuchuser': user 'nosuchuser' has no home folder on this "
                                          "machine")
            r = c.post(route, json={"path": "~nosuchuser/policies/tiny_sp"})
            assert r.status_code == 404 and "'~nosuchuser'" in r.json()["detail"]
    s = Session(["~nosuchuser/p"], ["~nosuchuser/e"], data_roots=None)  # at start-up: a note, no crash
    assert s.policy_names() == [] and len(s.messages) == 2 and all("nosuchuser" in m for m in s.messages)


def _episode_copy(data, name):
    src = data["stack"] / "ep0"
    dst = data["root"] / "damaged" / name
    shutil.copytree(src, dst)
    return dst


def _damage(kind, ep):
    chunk = ep / "data" / "rgb" / "c.0.0.0.0"  # frames 0-3 (8 frames per image chunk)
    if kind == "deleted":
        chunk.unlink()
    elif kind == "truncated":
        chunk.write_bytes(chunk.read_bytes()[:40])
    elif kind == "bit_flipped":
        raw = bytearray(chunk.read_bytes())
        raw[len(raw) // 2] ^= 0x10
        chunk.write_bytes(bytes(raw))
    elif kind == "chunk_frames_0":
        m = json.loads((ep / "manifest.json").read_text())
        m["arrays"]["state"]["chunk_frames"] = 0
        (ep / "manifest.json").write_text(json.dumps(m))
    elif kind == "symlinked_array":
        out = ep.parent.parent / "outside" / ep.name
        out.parent.mkdir(exist_ok=True)
        shutil.move(str(ep / "data" / "rgb"), out)
        os.symlink(out, ep / "data" / "rgb")


DAMAGE = {  # kind -> (status, part of the message)
    "deleted": (422, "chunk 0 of 'rgb' (frames 0-3) is missing"),
    "truncated": (422, "chunk 0 of 'rgb' (frames 0-3) is corrupt"),
    "bit_flipped": (422, "chunk 0 of 'rgb' (frames 0-3) is corrupt"),
    "chunk_frames_0": (422, "manifest.json is malformed: arrays.state.chunk_frames: must be >= 1, got 0"),
    "symlinked_array": (403, "data/rgb/zarr.json resolves to"),
}


@pytest.mark.parametrize("kind", sorted(DAMAGE))
def test_damaged_episodes_are_4xx_with_the_reason(data, kind):
    ep = _episode_copy(data, kind)
    _damage(kind, ep)
    status, msg = DAMAGE[kind]
    session = Session([data["policies"] / "tiny_sp"], [], data_roots=[data["root"]])
    with _client(session) as c:
        r = c.post("/api/episodes", json={"path": str(ep)})
        assert r.status_code == 201, r.text
        (eid,) = r.json()["ids"]
        for url in (f"/api/episodes/{eid}/frames/1", f"/api/episodes/{eid}/frames/1/rgb.png",
                    f"/api/episodes/{eid}/frames/1?policy=tiny_sp"):
            r = c.get(url)
            assert r.status_code == status, (url, r.status_code, r.text)
            assert msg in r.json()["detail"] and str(ep) in r.json()["detail"]
        r = c.post("/api/diagnostics/attention", json={"policy": "tiny_sp", "episode": eid, "frame": 1})
        assert r.status_code == status and msg in r.json()["detail"]
        listed = c.get("/api/episodes").json()["episodes"]  # the listing itself never fails
        assert [e["id"] for e in listed] == [eid]


def test_a_path_over_the_file_system_limits_is_400_naming_it(data):
    """A name longer than the file system allows (ENAMETOOLONG) inside a data root: 400 with the
    path and the reason, for both registering routes, never a server error."""
    session = Session([], [], data_roots=[data["root"]])
    with _client(session) as c:
        for route in ("/api/policies", "/api/episodes"):
            r = c.post(route, json={"path": "n" * 300})
            assert r.status_code == 400, r.text
            assert r.json()["detail"] == f"path {'n' * 200!r} cannot be used: File name too long"
