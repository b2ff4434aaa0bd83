"""The live runner: embedded vs bridged rollouts, a dying bridge, controls, watchdog, safety, viewers."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

from stereopatch.data.store import open_episode
from workbench.rollout.bridge import BridgeEnv
from workbench.rollout.controllers import ExpertController, make_controller
from workbench.rollout.drivers import make_sim_env
from workbench.rollout.recorder import RolloutRecorder
from workbench.rollout.runner import RunConfig, Runner
from workbench.rollout.safety import SafetyConfig
from rollout_helpers import BridgeProcess, FakeEnv, ScriptController, wait_for


def run(env, ctrl, cfg, rec=None, **kw) -> Runner:
    r = Runner(env, ctrl, cfg, recorder=rec, **kw)
    r.start()
    assert r.wait(120), "the run did not end"
    if rec is not None:
        rec.close()
    return r


@pytest.fixture(scope="module")
def sim_bridge(tmp_path_factory):
    # a generous dead-man: these tests compare rollouts, and a loaded machine can starve the client's
    # heartbeat thread past the default 0.5 s (the dead-man itself is tested in test_rollout_bridge)
    with BridgeProcess("--driver", "sim:stack_extract", "--deadman-ms", "5000",
                       log=tmp_path_factory.mktemp("bridge") / "bridge.log") as bp:
        yield bp


@pytest.mark.parametrize("which", ["expert", "compact_act"])
def test_embedded_and_bridged_rollouts_agree(which, compact_policy, sim_bridge, tmp_path):
    cfg = RunConfig(episodes=1, seed=11, realtime=False, max_steps=None if which == "expert" else 12)
    policy = "expert" if which == "expert" else str(compact_policy)
    env = make_sim_env("stack_extract")
    try:
        a = run(env, make_controller(policy, env), cfg, RolloutRecorder(tmp_path / "embedded", fsync=False))
    finally:
        env.close()
    benv = BridgeEnv(sim_bridge.url, sim_bridge.token, timeout_s=30)
    try:
        b = run(benv, make_controller(policy, benv), cfg, RolloutRecorder(tmp_path / "bridged", fsync=False))
    finally:
        benv.close()
    assert a.error is None and b.error is None and a.state == b.state == "finished"
    ra, rb = a.results[0], b.results[0]
    for k in ("success", "failure", "milestones", "steps", "interventions"):
        assert ra[k] == rb[k], k
    if which == "expert":
        assert ra["success"]  # the scripted expert solves it, both ways
    ea, eb = open_episode(ra["path"]), open_episode(rb["path"])
    assert len(ea) == len(eb) == ra["steps"] and ea.complete and eb.complete
    for key in ("action", "policy_action", "state", "rgb", "depth"):
        assert np.array_equal(ea.array(key), eb.array(key)), key
    if which != "expert":
        assert np.array_equal(ea.array("predicted_actions"), eb.array("predicted_actions"))
    assert ea.outcome["success"] == eb.outcome["success"] == ra["success"]


def test_killing_the_bridge_stops_the_runner_and_keeps_the_recording(tmp_path):
    bp = BridgeProcess("--driver", "sim:stack_extract", log=tmp_path / "bridge.log")
    try:
        env = BridgeEnv(bp.url, bp.token, timeout_s=10)
        rec = RolloutRecorder(tmp_path / "rec", flush_every=2, fsync=False)
        r = Runner(env, ExpertController(env), RunConfig(episodes=3, seed=4, realtime=True), recorder=rec)
        r.start()
        assert wait_for(lambda: r.snapshot()["step"] >= 10, timeout=30)
        bp.kill()  # SIGKILL mid-episode
        assert r.wait(30)
        rec.close()
        env.close()
    finally:
        bp.stop()
    assert r.state == "error" and "step failed" in r.error and "bridge" in r.error.lower()
    assert len(r.results) == 1  # the run ended: no further episodes against a dead robot
    res = r.results[0]
    ep = open_episode(res["path"])
    assert not ep.complete and "interrupted" in ep.manifest
    # every executed step is on disk, nothing after the last one
    assert len(ep) == res["steps"] >= 10
    acts = ep.array("action")
    assert acts.shape == (len(ep), 4) and np.isfinite(acts).all()
    assert ep.frame(len(ep) - 1)["rgb"].shape == (160, 320, 3)
    kinds = [e["kind"] for e in ep.events()]
    assert "env_error" in kinds
    err = [e for e in ep.events() if e["kind"] == "env_error"][0]
    assert err["step"] == res["steps"] and err["data"]["unconfirmed_action"] is not None


def test_sigkill_of_a_recording_runner_leaves_a_readable_episode(tmp_path):
    import os
    import signal
    import subprocess
    import sys

    from stereopatch.data.store import read_manifest
    from rollout_helpers import ROOT

    out = tmp_path / "rec"
    proc = subprocess.Popen([sys.executable, "-m", "workbench.cli", "rollout", "--policy", "expert", "--env",
                             "sim:pick_place", "--episodes", "2", "--seed", "3", "--record", str(out),
                             "--flush-every", "2", "--quiet"], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        def frames() -> int:
            try:
                return int(read_manifest(out / "expert_pick_place_seed3_incomplete")["frames"])
            except Exception:
                return 0
        assert wait_for(lambda: frames() >= 8, timeout=60, every=0.05), "no frames recorded"
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    ep = open_episode(out / "expert_pick_place_seed3_incomplete")  # killed: never got its outcome
    assert not ep.complete and len(ep) >= 8
    for t in range(len(ep)):  # every frame up to the last flush reads back
        f = ep.frame(t)
        assert f["rgb"].shape == (160, 320, 3) and np.isfinite(f["action"]).all()
    assert ep.array("t_wall").shape == (len(ep),)
    ep.events()


def test_estop_latency_embedded_and_through_the_bridge(tmp_path):
    from workbench.rollout.bridge import BridgeServer
    from workbench.rollout.drivers import SimDriver

    def cycle(r: Runner, env_steps, n: int = 4) -> list[float]:
        lat = []
        for _ in range(n):
            assert wait_for(lambda: r.state == "running" and r.snapshot()["step"] >= 1, timeout=20)
            time.sleep(0.05 + 0.1 * np.random.default_rng(len(lat)).random())
            t0 = time.perf_counter()
            r.estop("test")
            assert wait_for(lambda: r.state == "estopped", timeout=5)
            lat.append(r.run_stats.estop_latency_ms[-1])
            held_steps = env_steps()
            time.sleep(0.2)
            assert env_steps() == held_steps, "the robot moved while e-stopped"
            assert r.state == "estopped"  # latched
            assert (time.perf_counter() - t0) * 1e3 >= lat[-1]
            r.clear_estop()
            assert wait_for(lambda: r.state == "paused", timeout=5)
            n = r.snapshot()["step"]
            r.resume()
            # it really goes on (after a hold the bridge's observation must not look stale forever)
            assert wait_for(lambda: r.snapshot()["step"] >= n + 3, timeout=10), r.stats()["watchdog_by_reason"]
        return lat

    env = make_sim_env("stack_extract")
    rec = RolloutRecorder(tmp_path / "rec", fsync=False)
    r = Runner(env, ExpertController(env), RunConfig(episodes=1, seed=2, realtime=True, max_steps=400),
               recorder=rec)
    r.start()
    try:
        emb = cycle(r, lambda: r.snapshot()["step"])
    finally:
        r.stop()
        r.wait(20)
        rec.close()
        env.close()
    events = open_episode(r.results[0]["path"]).events()
    assert sum(e["kind"] == "estop" for e in events) == 4 and sum(e["kind"] == "estop_clear" for e in events) == 4

    drv = SimDriver("stack_extract")
    with BridgeServer(drv) as srv:
        benv = BridgeEnv(srv.url, timeout_s=20)
        r = Runner(benv, ExpertController(benv), RunConfig(episodes=1, seed=2, realtime=True, max_steps=400))
        stops0 = drv.stops
        r.start()
        try:
            via_bridge = cycle(r, lambda: srv.status()["steps"])
        finally:
            r.stop()
            r.wait(20)
            benv.close()
        assert drv.stops >= stops0 + 4  # every e-stop reached driver.stop()
        drv.close()
    print(f"e-stop latency ms: embedded {np.round(emb, 2).tolist()}, bridge (acknowledged) "
          f"{np.round(via_bridge, 2).tolist()}")
    # embedded: at most one in-flight simulator step; bridge: one round trip to driver.stop()
    assert max(emb) < 250 and max(via_bridge) < 250


def test_pause_step_resume_stop(tmp_path):
    env = FakeEnv(max_steps=10_000)
    ctrl = ScriptController(lambda t, obs: [0.0, 0.0, 0.1, 0.0])
    rec = RolloutRecorder(tmp_path, fsync=False)
    r = Runner(env, ctrl, RunConfig(episodes=1, realtime=True, start_paused=True), recorder=rec)
    r.start()
    # the episode counter is set when the reset starts; the paused state follows once it is done
    assert wait_for(lambda: r.snapshot()["episode"] == 0 and r.state == "paused")
    time.sleep(0.1)
    assert env.steps == 0
    r.step_once(3)
    assert wait_for(lambda: env.steps == 3)
    time.sleep(0.15)
    assert env.steps == 3 and r.state == "paused"
    r.resume()
    assert wait_for(lambda: env.steps >= 10)
    r.pause()
    assert wait_for(lambda: r.state == "paused")
    n = env.steps
    time.sleep(0.15)
    assert env.steps == n and env.holds  # paused = held
    r.stop()
    assert r.wait(10) and r.state == "stopped"
    rec.close()
    res = r.results[0]
    assert res["stopped"] == "user" and res["steps"] == n
    ep = open_episode(res["path"])
    assert ep.complete and ep.outcome["stopped"] == "user" and len(ep) == n


def test_watchdog_holds_on_missed_deadline_and_stale_observation(tmp_path):
    env = FakeEnv(max_steps=40, hz=50.0, moving=True)
    stale_at = 25
    orig_step = env.step

    def step(action):
        obs, info = orig_step(action)
        if info.step == stale_at:
            obs.extras["age_s"] = 1.0  # the robot reports an old camera frame
        return obs, info

    env.step = step
    slow = ScriptController(lambda t, obs: [0.0, 0.0, 0.1, 0.0])
    base = slow.act
    slowed: set[int] = set()

    def act(obs):
        # keyed to the env step the action is for (not to the controller's call count, which a
        # replan after a hold advances without a step): the first plan for steps 10 and 11 is slow
        if env.steps in (10, 11) and env.steps not in slowed:
            slowed.add(env.steps)
            time.sleep(0.1)  # misses the 30 ms deadline
        return base(obs)

    slow.act = act
    rec = RolloutRecorder(tmp_path, fsync=False)
    r = run(env, slow, RunConfig(episodes=1, realtime=True), rec,
            safety=SafetyConfig(deadline_s=0.03, max_obs_age_s=0.2))
    assert r.state == "finished" and r.results[0]["steps"] == 40
    ev = [e for e in open_episode(r.results[0]["path"]).events() if e["kind"] == "watchdog"]
    reasons = {e["data"]["reason"] for e in ev}
    assert {"inference_deadline", "stale_observation"} <= reasons
    assert all(e["data"]["held"] for e in ev) and env.holds
    late = [e["step"] for e in ev if e["data"]["reason"] == "inference_deadline"]
    assert 10 in late or 11 in late
    assert [e["step"] for e in ev if e["data"]["reason"] == "stale_observation"][0] == stale_at
    assert r.stats()["interventions_by_kind"]["watchdog"] == len(ev)
    # each hold names the rule that fired, in the recording and in the figures
    assert {e["data"]["name"] for e in ev} == {"deadline", "stale observation"}
    by_rule = r.stats()["interventions_by_rule"]
    assert by_rule["deadline"] + by_rule["stale observation"] == len(ev)
    assert r.results[0]["interventions_by_rule"] == by_rule


def test_safety_interventions_are_recorded_with_their_step(tmp_path):
    env = FakeEnv(max_steps=12)
    wild = {3: [5.0, 0.0, 0.1, 0.0], 7: [0.0, 0.0, -1.0, 2.0], 9: [np.nan, 0, 0.1, 0]}
    ctrl = ScriptController(lambda t, obs: wild.get(t, [0.0, 0.0, 0.1, 0.0]))
    rec = RolloutRecorder(tmp_path, fsync=False)
    r = run(env, ctrl, RunConfig(episodes=1, realtime=False), rec, safety=SafetyConfig(max_step_m=0.05))
    ep = open_episode(r.results[0]["path"])
    ev = {e["step"]: e for e in ep.events() if e["kind"] == "safety"}
    held = [e for e in ep.events() if e["kind"] == "watchdog"]
    assert [(e["step"], e["data"]["reason"]) for e in held] == [(9, "non_finite_action")]
    assert set(ev) == {3, 7, 9}
    assert ev[3]["data"]["rules"] == ["bounds", "workspace", "max_delta"]  # x 5.0 -> 0.25 -> 0.2 -> 0.05
    assert ev[7]["data"]["rules"] == ["bounds", "workspace", "max_delta"]  # z -1 -> 0.01 -> 0.02 -> 0.05
    assert ev[7]["data"]["dims"] == {"bounds": [2, 3], "workspace": [2], "max_delta": [2]}
    assert ev[9]["data"]["rules"] == ["non_finite"]
    assert ev[3]["data"]["names"] == ["clip", "workspace", "step limit"] and ev[9]["data"]["names"] == ["non-finite action"]
    # counted by the rule that fired (3 and 7: all three rules; 9: the non-finite one, once)
    by_rule = {"clip": 2, "workspace": 2, "step limit": 2, "non-finite action": 1}
    assert r.stats()["interventions_by_rule"] == by_rule
    assert ep.outcome["interventions_by_rule"] == by_rule
    # named <policy>_<task>_seed<S>_<outcome>; no limit-less verdict -> "unfinished" or the task's
    assert ep.path.name == f"{r.results[0]['policy'] or 'controller'}_{env.spec.task}_seed0_{r.results[0]['outcome']}"
    acts, raw, flags = ep.array("action"), ep.array("policy_action"), ep.array("intervened")
    assert np.allclose(acts[3], [0.05, 0.0, 0.1, 0.0]) and raw[3][0] == 5.0 and flags[3] and not flags[2]
    assert (acts[:, :3] >= env.spec.workspace_low - 1e-6).all() and (acts[:, :3] <= env.spec.workspace_high + 1e-6).all()
    assert len(ep) == 12  # the non-finite step was held and re-planned, not skipped over


def test_slow_viewer_does_not_slow_control():
    env = FakeEnv(max_steps=60, hz=50.0)
    ctrl = ScriptController(lambda t, obs: [0.0, 0.0, 0.1, 0.0])
    r = Runner(env, ctrl, RunConfig(episodes=1, realtime=True))
    sub = r.subscribe()
    got = []
    stop = threading.Event()

    def viewer():
        while not stop.is_set():
            f = sub.get(timeout=0.1)
            if f is not None:
                got.append(f.step)
                time.sleep(0.25)  # a stalled browser

    t = threading.Thread(target=viewer, daemon=True)
    t.start()
    r.start()
    assert r.wait(30)
    stop.set()
    t.join(5)
    st = r.stats()
    assert r.results[0]["steps"] == 60 and 0 < len(got) < 20 and sub.dropped > 30
    assert st["control_hz_p50"] == pytest.approx(50.0, rel=0.1)


def test_rollout_cli_json(tmp_path, capsys):
    from workbench.rollout.cli import rollout

    code = rollout(policy="expert", env="sim:pick_place", episodes=1, seed=0, rate=0, json_out=True,
                   record=str(tmp_path), quiet=True)
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert code == 0
    for k in ("episodes", "successes", "control_hz_p50", "jitter_ms_p99", "interventions", "inference_ms_p95",
              "interventions_by_rule"):
        assert k in out
    assert out["episodes"] == 1 and out["successes"] == 1 and out["state"] == "finished"
    ep = open_episode(out["results"][0]["path"])
    assert ep.complete and ep.outcome["success"] and ep.task == "pick_place"
    assert ep.path.name == "expert_pick_place_seed0_success" and out["results"][0]["outcome"] == "success"


def test_ctrl_c_in_the_cli_latches_the_estop_and_records_it(tmp_path):
    import os
    import signal
    import subprocess
    import sys

    from stereopatch.data.store import read_manifest
    from rollout_helpers import ROOT

    out = tmp_path / "rec"
    proc = subprocess.Popen([sys.executable, "-m", "workbench.cli", "rollout", "--policy", "expert", "--env",
                             "sim:stack_extract", "--episodes", "3", "--seed", "8", "--record", str(out), "--json",
                             "--flush-every", "2", "--quiet", "--rate", "5"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        def frames() -> int:
            try:
                return int(read_manifest(out / "expert_stack_extract_seed8_incomplete")["frames"])
            except Exception:
                return 0
        assert wait_for(lambda: frames() >= 5, timeout=60, every=0.05)
        proc.send_signal(signal.SIGINT)
        stdout, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 130
    summary = json.loads(stdout.decode().strip().splitlines()[-1])
    assert summary["episodes"] == 1 and summary["state"] == "stopped"
    assert summary["interventions_by_kind"].get("estop") == 1 and summary["estop_latency_ms"]
    assert [p.name for p in out.iterdir()] == ["expert_stack_extract_seed8_stopped"]
    ep = open_episode(out / "expert_stack_extract_seed8_stopped")
    assert ep.complete and ep.outcome["stopped"] == "ctrl-c"
    kinds = [(e["kind"], e["data"].get("source"), e["data"].get("reason")) for e in ep.events()]
    assert ("estop", "cli", "Ctrl-C") in kinds  # the e-stop names its caller (the CLI) and why
    est = summary["estop"]  # the run ended latched: the summary says so, in the viewer's words
    assert est["latched"] and est["source"] == "cli" and est["text"].startswith("E-STOP LATCHED (cli) at ")
    assert est["text"].endswith(": Ctrl-C")


@pytest.mark.parametrize("mode", ["ensemble", "queue"])
def test_async_inference_keeps_the_rate_with_a_slow_model_and_stays_aligned(mode):
    from workbench.rollout.controllers import AsyncPolicyController, PolicyController
    from rollout_helpers import FakePolicy

    # 50 Hz control, a model that needs 45 ms (more than two periods)
    sync = Runner(FakeEnv(max_steps=30, hz=50.0), PolicyController(FakePolicy(0.045), mode=mode),
                  RunConfig(episodes=1, realtime=True))
    sync.start()
    assert sync.wait(30)
    ctrl = AsyncPolicyController(FakePolicy(0.045), mode=mode, rate_hz=50.0)
    env = FakeEnv(max_steps=30, hz=50.0)
    a = Runner(env, ctrl, RunConfig(episodes=1, realtime=True))
    a.start()
    assert a.wait(30)
    ctrl.close()
    assert a.state == sync.state == "finished"
    # the synchronous executor misses its one-period deadline; the asynchronous one never holds
    assert sync.stats()["watchdog_by_reason"].get("inference_deadline", 0) >= 5
    # (a busy CI machine may delay a thread past one 20 ms deadline now and then)
    assert a.stats()["holds"] <= 2 and a.stats()["control_hz_p50"] == pytest.approx(50.0, rel=0.1)
    # every executed action is the one predicted *for that step*, whichever chunk it came from
    acts = np.array([x[0] for x in env.drv.actions])
    assert len(acts) == 30 and np.allclose(acts, np.arange(30) * 0.001, atol=1e-6)


def test_minor_clips_are_applied_and_counted_apart(tmp_path):
    # a policy whose gripper command sits 0.003 under its range [0, 1] at every step, and 0.5 over it once
    env = FakeEnv(max_steps=20)
    ctrl = ScriptController(lambda t, obs: [0.0, 0.0, 0.1, 1.5 if t == 5 else -0.003])
    rec = RolloutRecorder(tmp_path, fsync=False)
    r = run(env, ctrl, RunConfig(episodes=1, realtime=False), rec)
    st, res = r.stats(), r.results[0]
    acts = np.array(env.drv.actions)
    assert len(acts) == 20 and acts[5, 3] == 1.0 and (np.delete(acts[:, 3], 5) == 0.0).all()  # all clamped
    # one intervention (the overshoot); the 19 tiny clips are counted apart
    assert st["interventions"] == 1 and st["interventions_by_rule"] == {"clip": 1}
    assert st["clip_minor"] == 19 and st["clip_minor_by_rule"] == {"clip": 19}
    assert res["interventions"] == 1 and res["clip_minor"] == 19 and res["interventions_by_rule"] == {"clip": 1}
    ep = open_episode(res["path"])
    assert ep.outcome["clip_minor"] == 19 and ep.outcome["interventions_by_rule"] == {"clip": 1}
    assert [e["step"] for e in ep.events() if e["kind"] == "safety"] == [5]
    assert np.flatnonzero(ep.array("intervened")).tolist() == [5]
    assert ep.manifest["extra"]["safety"]["clip_tolerance"] == pytest.approx(0.01)


def test_a_run_obeys_the_latch_it_is_given_and_lets_go_of_it_when_it_ends():
    from workbench.rollout.safety import EStop

    latch = EStop()
    latch.trigger("viewer")  # latched before the run starts (the service's latch outlives runs)
    env = FakeEnv(max_steps=30)
    env.hold_is_threadsafe = True  # the e-stop holds on the caller's thread too
    r = Runner(env, ScriptController(lambda t, obs: [0.0, 0.0, 0.1, 0.0]), RunConfig(episodes=1, realtime=True),
               latch=latch)
    r.start()
    try:
        assert wait_for(lambda: r.state == "estopped", timeout=10)
        time.sleep(0.2)
        assert env.steps == 0 and r.snapshot()["estop"]["source"] == "viewer"
        assert r.clear_estop(by="api") is True and not latch.is_set
        assert wait_for(lambda: r.state == "paused", timeout=5)
        assert r.estop_state()["cleared_by"] == "api"
        assert r.clear_estop() is False and r.state == "paused"  # nothing latched: nothing changes
        r.resume()
        assert wait_for(lambda: env.steps >= 3, timeout=10)
        holds = len(env.holds)
        r.estop("api", "test")  # held at once, on this thread
        assert len(env.holds) == holds + 1 and latch.state()["reason"] == "test"
        r.clear_estop()
        r.resume()
        assert r.wait(30) and r.state == "finished"
    finally:
        r.stop()
        r.wait(10)
    holds = len(env.holds)
    latch.trigger("api")  # the run is over: the latch is no longer wired to its env
    assert len(env.holds) == holds and r.state == "finished" and latch.is_set


def test_a_robot_side_estop_found_at_start_latches_the_run_until_cleared():
    from workbench.rollout.bridge import BridgeServer
    from workbench.rollout.safety import EStop
    from rollout_helpers import FakeDriver

    drv = FakeDriver()
    with BridgeServer(drv, deadman_s=5.0) as srv:
        with BridgeEnv(srv.url) as env:
            env.estop()  # someone hit the robot's e-stop; it outlives this connection
        assert wait_for(lambda: srv.status()["controller"] is None, timeout=5)
        latch = EStop()
        with BridgeEnv(srv.url) as env:
            assert env.welcome["latch"] == "estop"
            r = Runner(env, ScriptController(lambda t, obs: [0.0, 0.0, 0.1, 0.0]),
                       RunConfig(episodes=1, realtime=True, rate_hz=50.0, max_steps=20), latch=latch)
            r.start()
            try:
                st = latch.state()
                assert st["latched"] and st["source"] == "bridge" and "latched when the run started" in st["reason"]
                assert wait_for(lambda: r.state == "estopped", timeout=5)
                time.sleep(0.2)
                assert drv.actions == [] and srv.status()["latch"] == "estop"
                assert r.clear_estop(by="viewer")  # releases the robot side's e-stop too
                assert wait_for(lambda: r.state == "paused", timeout=5) and srv.status()["latch"] is None
                r.resume()
                assert r.wait(30) and r.state == "finished" and r.error is None and len(drv.actions) == 20
            finally:
                r.stop()
                r.wait(10)
