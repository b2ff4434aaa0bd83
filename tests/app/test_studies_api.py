"""/api/studies on a real (tiny) study folder: its report and plot, a cell's episodes with outcome
and failure class, opening one (the cell's policy + the episode recorded again, same outcome),
errors as 4xx. The study's stages run in-process (no Ray): collect 2 stack_extract demonstrations,
train 4 steps, evaluate 2 episodes."""

from __future__ import annotations

import shutil

import pytest
from fastapi.testclient import TestClient

from stereopatch.study import cells as C
from study_toys import make_study
from workbench.api import ApiConfig, create_app
from workbench.session import Session
from workbench.studies import StudyLibrary



@pytest.fixture(scope="module")
def study_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("study") / "tiny"
    return root, make_study(root)


@pytest.fixture
def client(study_dir, tmp_path):
    root, _ = study_dir
    session = Session([], [], data_roots=[tmp_path])
    lib = StudyLibrary([root])
    with TestClient(create_app(session, ApiConfig(version="test", extras={"studies": lib}))) as c:
        c.session = session
        yield c


def test_study_list_report_and_plot(client, study_dir):
    root, cells = study_dir
    r = client.get("/api/studies")
    assert r.status_code == 200
    assert r.json()["studies"] == [{"name": "tiny", "task": "stack_extract", "cells": 2, "finished": 1,
                                    "folder": str(root.resolve())}]
    rep = client.get("/api/studies/tiny").json()
    assert [c["key"] for c in rep["cells"]] == [cells[0]["key"]]
    assert rep["cells"][0]["splits"]["all"]["episodes"] == 2
    assert rep["unfinished"][0]["name"] == "appearance-act-2-s0"
    png = client.get("/api/studies/tiny/plot.png")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert png.content[:8] == b"\x89PNG\r\n\x1a\n"


def test_cell_episodes_and_opening_one(client, study_dir):
    root, cells = study_dir
    key = cells[0]["key"]
    d = client.get(f"/api/studies/tiny/cells/{key}/episodes").json()
    assert d["policy_available"] is True and d["variant"] == "stereopatch"
    assert [e["index"] for e in d["episodes"]] == [0, 1]
    assert [e["seed"] for e in d["episodes"]] == [90000, 90001]
    for e in d["episodes"]:
        assert (e["failure"] is None) == e["success"]
    shutil.rmtree(C.cell_dir(root, cells[0]) / "episodes", ignore_errors=True)
    r = client.post(f"/api/studies/tiny/cells/{key}/episodes/1/open")
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["rerun"] is True and out["outcome_matches"] is True
    assert out["policy"] in client.session.policy_names()
    assert out["episode"] in client.session.episode_ids()
    assert client.session.episode_entry(out["episode"]).to_dict()["outcome"]["seed"] == 90001
    again = client.get(f"/api/studies/tiny/cells/{key}/episodes").json()["episodes"][1]
    assert again["recorded"] is True
    r2 = client.post(f"/api/studies/tiny/cells/{key}/episodes/1/open").json()
    assert r2["rerun"] is False and r2["policy"] == out["policy"] and r2["episode"] == out["episode"]


def test_errors_are_4xx(client, study_dir):
    root, cells = study_dir
    key = cells[0]["key"]
    assert client.get("/api/studies/nope").status_code == 404
    assert "no study 'nope'" in client.get("/api/studies/nope").json()["detail"]
    assert client.get("/api/studies/tiny/cells/NOT-A-KEY/episodes").status_code == 422
    assert client.get("/api/studies/tiny/cells/abcdef123456/episodes").status_code == 404
    r = client.post(f"/api/studies/tiny/cells/{key}/episodes/7/open")
    assert r.status_code == 404 and "no evaluation episode 7" in r.json()["detail"]
    assert client.post(f"/api/studies/tiny/cells/{key}/episodes/-1/open").status_code == 422
    unfinished = cells[1]["key"]
    r = client.post(f"/api/studies/tiny/cells/{unfinished}/episodes/0/open")
    assert r.status_code == 404


def test_library_refuses_a_folder_without_a_study(tmp_path):
    from workbench.errors import InvalidData

    with pytest.raises(InvalidData, match="holds no study"):
        StudyLibrary([tmp_path])
