"""The closed-loop probe routes: a probe started in the background (the scripted expert, two
start states), read back while and after it runs (both arms on the same seeds, the summary the
library computes from the arms' files), one at a time, and bad input as 4xx with the reason; chunk
reuse (``n_action_steps``) reaching both arms of the run of the bundled ``patch_mlp_act`` (chunk 10),
and its bad values refused."""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from stereopatch.evaluation.paired import arm_paths, paired_summary
from stereopatch.evaluation.results import read_results
from workbench.api import ApiConfig, create_app
from workbench.session import Session

ACT = Path(__file__).resolve().parents[2] / "sample_data" / "policies" / "patch_mlp_act"  # chunk 10


@pytest.fixture
def client(tmp_path):
    session = Session([], [], data_roots=[tmp_path], recordings_dir=tmp_path / "rec")
    with TestClient(create_app(session, ApiConfig(version="test"))) as c:
        yield c, session


@pytest.fixture
def act_client(tmp_path):
    session = Session([ACT], [], data_roots=[tmp_path], recordings_dir=tmp_path / "rec")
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
    # no n_action_steps: the policy's own execution, recorded as null
    assert r.json()["n_action_steps"] is None and d["settings"]["n_action_steps"] is None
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


def test_n_action_steps_reaches_both_arms_of_the_run(act_client, monkeypatch):
    """N=4: the policy's real inferences on the probe's thread are one per 4 steps in each arm (the
    queue execution ``stereopatch eval --n-action-steps`` runs), and N is in the answer, the
    settings, both arms' results headers and the summary."""
    from stereopatch.model.policy import Policy

    c, session = act_client
    calls, infer = [0], Policy.infer

    def counted(self, *a, **k):
        if threading.current_thread().name == "closed-loop-probe":
            calls[0] += 1
        return infer(self, *a, **k)

    monkeypatch.setattr(Policy, "infer", counted)
    r = c.post("/api/closed-loop", json={"policy": "patch_mlp_act", "intervention": "depth-edit", "episodes": 1,
                                         "n_action_steps": 4})
    assert r.status_code == 202, r.text
    assert r.json()["n_action_steps"] == 4
    pid = r.json()["id"]
    d = _wait(c, pid)
    assert d["state"] == "finished", d["error"]
    assert d["settings"]["n_action_steps"] == 4 and d["summary"]["n_action_steps"] == 4
    assert [p["settings"]["n_action_steps"] for p in c.get("/api/closed-loop").json()["probes"]] == [4]
    paths = arm_paths(session.recordings_path() / ".closed-loop" / pid / "probe.json")
    steps = 0
    for arm, path in paths.items():
        rf = read_results(path)
        assert rf.campaign["n_action_steps"] == 4 and rf.campaign["probe"]["arm"] == arm
        steps += math.ceil(rf.episodes[0].steps / 4)
    assert calls[0] == steps > 0


@pytest.mark.parametrize("policy, n, status, message", [
    ("patch_mlp_act", 11, 400, "n_action_steps must be in 1..10 (the policy's chunk length is 10), got 11"),
    ("expert", 2, 400, "n_action_steps is for a policy: the scripted expert predicts no chunks"),
    ("patch_mlp_act", 0, 422, "body.n_action_steps: Input should be greater than or equal to 1"),
    ("patch_mlp_act", -1, 422, "body.n_action_steps: Input should be greater than or equal to 1"),
    ("patch_mlp_act", "abc", 422, "body.n_action_steps: Input should be a valid integer"),
    ("patch_mlp_act", 2.5, 422, "body.n_action_steps: Input should be a valid integer"),
])
def test_a_bad_n_action_steps_is_refused_naming_it(act_client, policy, n, status, message):
    c, session = act_client
    r = c.post("/api/closed-loop", json={"policy": policy, "intervention": "depth-edit", "episodes": 1,
                                         "n_action_steps": n})
    assert r.status_code == status, r.text
    j = r.json()
    assert (j["detail"] if status == 400 else j["message"]) == message
    assert c.get("/api/closed-loop").json()["probes"] == []  # nothing started
    assert not (session.recordings_path() / ".closed-loop").exists()
