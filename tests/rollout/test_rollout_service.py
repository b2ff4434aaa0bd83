"""Live rollouts from the workbench server: the HTTP API endpoints and the viewer's Rollout panel."""

from __future__ import annotations

import functools
import time
from types import SimpleNamespace

import numpy as np
import pytest
from rollout_helpers import wait_for as _wait_for

from workbench.rollout.service import service_for
from workbench.session import Session

wait_for = functools.partial(_wait_for, timeout=30.0)


@pytest.fixture
def api(tmp_path):
    from fastapi.testclient import TestClient

    from workbench.api import ApiConfig, create_app

    changed = []
    session = Session([], [], data_roots=[tmp_path])
    app = create_app(session, ApiConfig(extras={"on_change": lambda: changed.append(1)}))
    with TestClient(app) as client:
        yield client, session, changed
    service_for(session).close()


def test_api_start_estop_clear_resume_finish(api):
    c, session, changed = api
    assert c.get("/api/rollout/status").json()["state"] == "idle"
    assert c.post("/api/rollout/pause").status_code == 409  # nothing runs
    r = c.post("/api/rollout/start", json={"env": "sim:stack_extract", "policy": "expert", "seed": 3})
    assert r.status_code == 200, r.text
    assert c.post("/api/rollout/start", json={}).status_code == 409  # one at a time
    svc = service_for(session)
    assert wait_for(lambda: svc.runner.state == "running" and svc.runner.snapshot()["step"] >= 3)
    # e-stop through the API: request -> trigger -> hold command
    seen = []
    svc.on_estop("test", seen.append)  # told on the latching thread (the viewer's banner listens)
    t0, wall0 = time.perf_counter(), time.time() * 1e3
    r = c.post("/api/rollout/estop")
    assert r.status_code == 200 and r.json()["estop"]["latched"]
    at = r.json()["estop"]["latched_at_ms"]
    assert wall0 <= at <= time.time() * 1e3
    assert seen and seen[0]["latched"] and seen[0]["latched_at_ms"] == at and seen[0]["source"] == "api"
    assert wait_for(lambda: svc.runner.state == "estopped", timeout=5)
    latency_ms = (svc.runner.latch.t_trigger - t0) * 1e3 + svc.runner.run_stats.estop_latency_ms[-1]
    print(f"e-stop latency through the API: {latency_ms:.1f} ms")
    assert latency_ms < 500
    step = svc.runner.snapshot()["step"]
    time.sleep(0.2)
    assert svc.runner.snapshot()["step"] == step  # held
    assert c.post("/api/rollout/resume").status_code == 409  # the latch must be cleared first
    assert c.post("/api/rollout/clear_estop").status_code == 200
    assert wait_for(lambda: svc.runner.state == "paused", timeout=5)
    assert seen[-1]["latched"] is False and seen[-1]["latched_at_ms"] is None
    svc.on_estop("test", None)
    assert c.post("/api/rollout/resume").status_code == 200
    assert svc.wait(60)
    st = c.get("/api/rollout/status").json()
    assert st["state"] == "finished" and st["results"][0]["success"] and st["stats"]["interventions"] >= 1
    assert st["stats"]["interventions_by_rule"]["e-stop"] == 1
    # listed with policy, seed, outcome and failure class, under its <policy>_<task>_seed<S>_<outcome> name
    row = st["recordings"][0]
    assert row["id"] == st["recorded"][0] and row["name"] == "expert_stack_extract_seed3_success"
    assert (row["policy"], row["task"], row["seed"], row["outcome"], row["failure"]) == (
        "expert", "stack_extract", 3, "success", None)
    assert row["interventions_by_rule"]["e-stop"] == 1
    # the finished rollout is an episode now, for full inspection
    eid = st["recorded"][0]
    assert eid in [e["id"] for e in c.get("/api/episodes").json()["episodes"]] and changed
    f = c.get(f"/api/episodes/{eid}/frames/0").json()
    assert f["frame"] == 0
    events = session.episode(eid).events()
    assert [e["kind"] for e in events].count("estop") == 1


def test_api_validates_bodies(api):
    c, _, _ = api
    for body in ({"env": "file:///etc/passwd"}, {"episodes": 0}, {"bogus": 1}, {"rate": -1}, {"mode": "x"}):
        r = c.post("/api/rollout/start", json=body)
        assert r.status_code == 422 and "message" in r.json(), body
    r = c.post("/api/rollout/start", json={"policy": "nope"})
    assert r.status_code == 404 and "nope" in r.json()["detail"]
    r = c.post("/api/rollout/start", json={"env": "ws://127.0.0.1:9"})  # nothing listens there
    assert r.status_code == 400 and "cannot open" in r.json()["detail"]
    assert c.get("/api/rollout/status").json()["state"] == "idle"


def test_viewer_panel_drives_a_rollout(tmp_path):
    import viser

    from workbench.viewer.rollout_panel import RolloutPanel

    session = Session([], [], data_roots=[tmp_path])
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    refreshed = []
    v = SimpleNamespace(session=session, gui=server.gui, scene=server.scene, client=SimpleNamespace(client_id=0),
                        app=SimpleNamespace(refresh_all=lambda: refreshed.append(1)), state=SimpleNamespace(episode="a"))
    panel = RolloutPanel(v)
    try:
        panel.env.value = "sim:pick_place"
        panel.seed.value = 1
        panel._command("start")
        svc = service_for(session)
        assert wait_for(lambda: svc.runner is not None and svc.runner.snapshot()["step"] >= 5)
        assert wait_for(lambda: panel.rgb.image is not None and panel.rgb.image.shape[:2] == (160, 320), timeout=10)
        assert wait_for(lambda: panel.cloud is not None and panel.cloud.visible and panel.trail.visible, timeout=10)
        assert panel.layer.name == "/live" and panel.cloud.name.startswith("/live/")  # its own scene layer
        assert wait_for(lambda: panel.bar.line.content.startswith("**LIVE** sim:pick_place"), timeout=5)
        assert wait_for(lambda: np.isfinite(panel.trail.points).all() and len(panel._path) > 1, timeout=5)
        panel._command("pause")
        assert wait_for(lambda: svc.runner.state == "paused", timeout=5)
        n = svc.runner.snapshot()["step"]
        panel._command("step")
        assert wait_for(lambda: svc.runner.snapshot()["step"] == n + 1, timeout=5)
        panel._command("estop")
        # the banner is set on the latching thread, carrying the latch's wall-clock time
        at = svc.runner.estop_state()["latched_at_ms"]
        assert f'data-latched="{at}"' in panel.bar.banner.content and 'id="estop-banner"' in panel.bar.banner.content
        assert wait_for(lambda: "E-STOP LATCHED" in panel.status.content, timeout=5)
        panel._command("start")  # refused while latched
        assert "clear it first" in panel.status.content
        panel._command("clear_estop")
        assert wait_for(lambda: svc.runner.state == "paused", timeout=5)
        assert panel.bar.banner.content == ""
        panel._command("start")  # resumes
        assert svc.wait(60) and refreshed
        assert svc.runner.results[0]["success"]
        assert wait_for(lambda: "in the episode list" in panel.status.content, timeout=5)
        assert svc.recorded[0] in session.episode_ids()
        # the run ended: its scene layer and status line are gone; the recording is listed
        assert wait_for(lambda: panel.layer is None and panel.bar.line.content == "", timeout=5)
        assert "expert_pick_place_seed1_success" in panel.recordings.content
        assert "| expert | 1 | success | - |" in panel.recordings.content
    finally:
        panel.close()
        svc.close()
        server.stop()


def test_viewer_panel_shows_the_pinned_patch_attention_of_a_policy(tmp_path, compact_policy):
    import viser

    from workbench.viewer.rollout_panel import RolloutPanel

    session = Session([], [], data_roots=[tmp_path])
    name = session.add_policy(compact_policy, confine=False)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    v = SimpleNamespace(session=session, gui=server.gui, scene=server.scene, client=SimpleNamespace(client_id=1),
                        app=SimpleNamespace(refresh_all=lambda: None), state=SimpleNamespace(episode="a"))
    panel = RolloutPanel(v)
    svc = service_for(session)
    try:
        assert name in panel.policy.options
        panel.policy.value = name
        panel.show_attn.value = True
        panel.row.value, panel.col.value = 4, 7
        panel.episodes.value = 1
        panel._command("start")
        assert svc.config["inference"] == "async" and svc.policy is not None
        assert wait_for(lambda: panel._heat is not None, timeout=30)
        heat = panel._heat
        assert heat.shape == (160, 320) and np.isfinite(heat).all() and heat.max() == pytest.approx(1.0)
        assert wait_for(lambda: panel.chunk is not None and panel.chunk.visible, timeout=10)
        v.state.episode = "b"  # the viewer switches episode: the live layer and status line go
        assert wait_for(lambda: panel.layer is None and panel.bar.line.content == "", timeout=5)
        assert not panel.follow.value
        time.sleep(0.3)
        assert panel.layer is None  # and stay away while the run goes on
        svc.command("stop")
        assert svc.wait(30) and svc.runner.state == "stopped"
    finally:
        panel.close()
        svc.close()
        server.stop()


def test_an_idle_estop_latches_refuses_start_until_cleared_and_names_its_source(api):
    c, session, _ = api
    svc = service_for(session)
    st = c.get("/api/rollout/status").json()
    assert st["state"] == "idle" and st["estop"]["state"] == "clear" and st["estop"]["text"] == "e-stop clear"
    seen = []
    svc.on_estop("test", seen.append)  # the viewer's banner listens the same way, run or no run
    r = c.post("/api/rollout/estop", json={"source": "script", "reason": "gripper cable caught"})
    assert r.status_code == 200, r.text
    est = r.json()["estop"]
    assert (est["state"], est["latched"], est["source"], est["reason"], est["count"]) == (
        "latched", True, "script", "gripper cable caught", 1)
    assert est["text"].startswith("E-STOP LATCHED (script) at ") and est["text"].endswith(": gripper cable caught")
    assert seen[-1] == est and c.get("/api/rollout/status").json()["estop"] == est
    r = c.post("/api/rollout/start", json={"env": "sim:pick_place", "max_steps": 3, "rate": 0})
    assert r.status_code == 409 and r.json()["detail"] == f"{est['text']}: clear it first (clear_estop), then start"
    assert svc.runner is None  # nothing was opened
    assert c.post("/api/rollout/estop").json()["estop"] == est  # latched already: the first press stays
    for body in ({"source": "Viewer!"}, {"source": ""}, {"bogus": 1}, {"reason": "x" * 201}):
        r = c.post("/api/rollout/estop", json=body)
        assert r.status_code == 422 and "message" in r.json(), body
    r = c.post("/api/rollout/clear_estop", json={"source": "cli"})  # no run: the latch clears all the same
    assert r.status_code == 200, r.text
    est = r.json()["estop"]
    assert (est["latched"], est["source"], est["cleared_by"], est["text"]) == (False, None, "cli", "e-stop clear")
    assert seen[-1]["latched"] is False
    r = c.post("/api/rollout/clear_estop")  # nothing latched: nothing changes
    assert r.status_code == 200 and r.json()["estop"]["cleared_by"] == "cli" and r.json()["estop"]["count"] == 1
    svc.on_estop("test", None)
    r = c.post("/api/rollout/start", json={"env": "sim:pick_place", "max_steps": 3, "rate": 0})
    assert r.status_code == 200, r.text
    assert svc.wait(60) and c.get("/api/rollout/status").json()["state"] == "finished"


def test_viewer_estop_idle_and_after_stop_or_finish_is_one_latch_everywhere(api):
    """The banner, the panel's status line and the API's state show the same latch: pressed in the
    viewer while idle (source viewer), latched through the API during a run that is then stopped,
    pressed again after a run finished; each cleared with no run active."""
    import viser

    from workbench.viewer.rollout_panel import RolloutPanel

    c, session, _ = api
    svc = service_for(session)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    v = SimpleNamespace(session=session, gui=server.gui, scene=server.scene, client=SimpleNamespace(client_id=2),
                        app=SimpleNamespace(refresh_all=lambda: None), state=SimpleNamespace(episode="a"))
    panel = RolloutPanel(v)

    def shown_everywhere(text: str) -> bool:
        return (c.get("/api/rollout/status").json()["estop"]["text"] == text and text in panel.bar.banner.content
                and text in panel.status.content)

    def cleared() -> bool:
        return (not c.get("/api/rollout/status").json()["estop"]["latched"] and panel.bar.banner.content == ""
                and "E-STOP" not in panel.status.content)

    try:
        # idle: the viewer's button latches, names the viewer, shows at once; start is refused
        panel._command("estop")
        est = c.get("/api/rollout/status").json()["estop"]
        assert est["source"] == "viewer" and 'data-source="viewer"' in panel.bar.banner.content
        assert est["text"] in panel.bar.banner.content  # set on the pressing thread, no wait
        assert wait_for(lambda: shown_everywhere(est["text"]), timeout=5)
        assert "start** is refused until the e-stop is cleared" in panel.status.content
        panel._command("start")
        assert svc.runner is None and "clear it first" in panel.status.content
        panel._command("clear_estop")
        assert panel.bar.banner.content == "" and svc.latch.state()["cleared_by"] == "viewer"
        assert wait_for(cleared, timeout=5)

        # a run latched through the API, then stopped: still latched, shown the same everywhere
        assert c.post("/api/rollout/start", json={"env": "sim:stack_extract", "seed": 1}).status_code == 200
        assert wait_for(lambda: svc.runner.snapshot()["step"] >= 3)
        est = c.post("/api/rollout/estop").json()["estop"]
        assert est["source"] == "api"
        assert wait_for(lambda: svc.runner.state == "estopped", timeout=5)
        assert c.post("/api/rollout/stop").status_code == 200
        assert svc.wait(30) and svc.runner.state == "stopped"
        assert wait_for(lambda: shown_everywhere(est["text"]) and "**stopped**" in panel.status.content, timeout=5)
        time.sleep(0.3)  # the panel's loop went round: the banner stays while the latch does
        assert shown_everywhere(est["text"])
        assert c.post("/api/rollout/clear_estop").status_code == 200  # no run active: it clears
        assert wait_for(cleared, timeout=5)

        # after a finished run: the viewer's button latches (named viewer) and clears again
        r = c.post("/api/rollout/start", json={"env": "sim:pick_place", "max_steps": 4, "rate": 0})
        assert r.status_code == 200 and svc.wait(60) and svc.runner.state == "finished"
        panel._command("estop")
        est = svc.latch.state()
        assert est["source"] == "viewer" and est["count"] == 3
        assert wait_for(lambda: shown_everywhere(est["text"]), timeout=5)
        panel._command("clear_estop")
        assert wait_for(cleared, timeout=5)
        assert wait_for(lambda: "| minor clips |" in panel.recordings.content, timeout=5)
    finally:
        panel.close()
        svc.close()
        server.stop()
