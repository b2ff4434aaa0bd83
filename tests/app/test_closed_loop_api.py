"""The closed-loop probe routes: a probe started in the background (the scripted expert, two
start states), read back while and after it runs (both arms on the same seeds, the summary the
library computes from the arms' files), one at a time, and bad input as 4xx with the reason."""

from __future__ import annotations

import time

import pytest
from fastapi.testclient import TestClient

from stereopatch.evaluation.paired import arm_paths, paired_summary
from stereopatch.evaluation.results import read_results
from workbench.api import ApiConfig, create_app
from workbench.session import Session


@pytest.fixture
def client(tmp_path):
    session = Session([], [], data_roots=[tmp_path], recordings_dir=tmp_path / "rec")
    with TestClient(create_app(session, ApiConfig(version="test"))) as c:
        yield c, session


def _wait(c, pid, timeout=300.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        d = c.get(f"/api/closed-loop/{pid}").json()
        if d["state"] in ("finished", "error"):
            return d
        time.sleep(0.2)
    raise AssertionError(f"probe {pid} did not finish in {timeout} s: {d}")


def test_a_probe_runs_in_the_background_and_reads_back(client):
    c, session = client
    body = {"policy": "expert", "intervention": "occlude", "cells": "1,4,8,15", "episodes": 2, "seed": 100000}
    r = c.post("/api/closed-loop", json=body)
    assert r.status_code == 202, r.text
    pid = r.json()["id"]
    again = c.post("/api/closed-loop", json=body)
    if again.status_code != 202:  # still running: one probe at a time
        assert again.status_code == 409 and "running already" in again.json()["detail"]
    d = _wait(c, pid)
    assert d["state"] == "finished" and d["error"] is None and d["done"] == {"control": 2, "intervention": 2}
    assert d["settings"]["intervention"]["cells"] == [1, 4, 8, 15]
    folder = session.recordings_path() / ".closed-loop" / pid
    paths = arm_paths(folder / "probe.json")
    rc, ri = read_results(paths["control"]), read_results(paths["intervention"])
    assert [e.seed for e in rc.episodes] == [e.seed for e in ri.episodes] == [100000, 100001]
    want = paired_summary(paths["control"], paths["intervention"])
    assert d["summary"]["splits"] == want["splits"] and d["summary"]["pairs"] == want["pairs"]
    assert d["summary"]["splits"]["all"]["pairs"] == 2
    listed = c.get("/api/closed-loop").json()["probes"]
    assert pid in [p["id"] for p in listed]


@pytest.mark.parametrize("body, status, message", [
    ({"policy": "nope", "intervention": "occlude", "cells": "0,0,1,1"}, 404, "no policy 'nope' is loaded"),
    ({"policy": "expert", "intervention": "occlude"}, 400, "occlude needs a patch set"),
    ({"policy": "expert", "intervention": "occlude", "cells": "0,0,10,1"}, 400, "outside the 10x20 patch grid"),
    ({"policy": "expert", "intervention": "blur"}, 422, "intervention"),
    ({"policy": "expert", "intervention": "occlude", "cells": "a,b"}, 422, "cells"),
])
def test_bad_input_is_4xx_with_the_reason(client, body, status, message):
    c, _ = client
    r = c.post("/api/closed-loop", json=body)
    assert r.status_code == status
    j = r.json()
    assert message in (j.get("detail") if isinstance(j.get("detail"), str) else j.get("message"))
    assert c.get("/api/closed-loop").json()["probes"] == []  # nothing started
    assert c.get("/api/closed-loop/no-such-probe").status_code == 404


def test_an_unfinished_probe_resumes_running_only_what_it_lacks(client):
    """A server stopped mid-probe leaves its settings and the episodes its arms finished; resume
    runs only the rest (on the same seeds) and the summary covers every pair."""
    import json

    from stereopatch.evaluation.evaluate import SerialExecutor, run_campaign
    from stereopatch.evaluation.paired import ProbeRunner, build_paired

    c, session = client
    folder = session.recordings_path() / ".closed-loop" / "stopped-probe"
    folder.mkdir(parents=True)
    paired = build_paired("expert", "stack_extract", "occlude", 2, 100000, cells="1,4,8,15")
    (folder / "settings.json").write_text(json.dumps({"policy": "expert", "task": "stack_extract", "episodes": 2,
                                                      "seed": 100000, "intervention": paired.intervention.to_dict()}))
    paths = arm_paths(folder / "probe.json")
    run_campaign(paired.arm("control"), paths["control"], executor=SerialExecutor(ProbeRunner), progress=False,
                 fsync=False)
    lines = paths["control"].read_text().splitlines()
    paths["control"].write_text("\n".join(lines[:2]) + "\n")  # the header and episode 0: stopped there
    d = c.get("/api/closed-loop/stopped-probe").json()
    assert d["state"] == "unfinished" and d["done"] == {"control": 1, "intervention": 0} and d["summary"] is None
    r = c.post("/api/closed-loop/stopped-probe/resume")
    assert r.status_code == 202, r.text
    d = _wait(c, "stopped-probe")
    assert d["state"] == "finished" and d["done"] == {"control": 2, "intervention": 2}
    runs = json.loads((folder / "probe.json").read_text())["runs"]
    assert runs["control"]["episodes_resumed"] == 1 and runs["control"]["episodes_run"] == 1
    assert runs["intervention"]["episodes_run"] == 2
    rc, ri = read_results(paths["control"]), read_results(paths["intervention"])
    assert [e.seed for e in rc.episodes] == [e.seed for e in ri.episodes] == [100000, 100001]
    assert d["summary"]["splits"] == paired_summary(paths["control"], paths["intervention"])["splits"]
    again = c.post("/api/closed-loop/stopped-probe/resume")
    assert again.status_code == 409 and "has finished already" in again.json()["detail"]
    assert c.post("/api/closed-loop/no-such-probe/resume").status_code == 404
