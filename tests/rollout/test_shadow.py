"""Shadow mode: a policy on a live stream whose actions are never executed. Over a real bridge
(127.0.0.1, the built-in sim driver) joined with the observe role: the robot's step counters do
not move, and the observer's control requests are refused with a typed error. The report's flags
against the definitions (bounds clips beyond the tolerance, jumps between consecutive chunks)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from workbench.rollout.bridge import BridgeEnv, BridgeForbidden, BridgeRequestError, BridgeServer
from workbench.rollout.drivers import SimDriver
from workbench.rollout.shadow import (FLAGS, BridgeStream, ShadowConfig, ShadowError, ShadowRun, SimStream,
                                      chunk_jump, draw_report, open_stream, report_text, tick_flags)

ROOT = Path(__file__).resolve().parents[2]
POLICY = str(ROOT / "sample_data" / "policies" / "patch_mlp_act")


@pytest.fixture(scope="module")
def bridge():
    drv = SimDriver("stack_extract")
    try:
        with BridgeServer(drv, deadman_s=5.0) as srv:
            with BridgeEnv(srv.url) as ctl:  # the robot's controller resets it once, then leaves
                ctl.reset(seed=3)
            yield srv, drv
    finally:
        drv.close()  # its renderer now, on this thread (not whenever the collector gets to it)


@pytest.fixture(scope="module")
def controller():
    import torch

    from stereopatch.checkpoint.store import load_policy
    from stereopatch.evaluation.controllers import PolicyController

    torch.set_num_threads(1)
    return PolicyController(load_policy(POLICY), name="patch_mlp_act")


def test_shadow_over_the_bridge_executes_nothing(bridge, controller):
    srv, drv = bridge
    steps0, sim_steps0, stops0 = srv.status()["steps"], drv.env.info.step, srv.stop_count
    stream = BridgeStream(srv.url)
    try:
        assert stream.env.welcome["role"] == "observe"
        report = ShadowRun(stream, controller, ShadowConfig(ticks=3, rate_hz=0), policy_name="patch_mlp_act").run()
    finally:
        stream.close()
    assert report["summary"]["ticks"] == 3 and report["executed_actions"] == 0
    assert report["robot_steps"] == {"before": 0, "after": 0}
    # the driver's own counters: the bridge's step count, the simulator's step, no stop was needed
    assert srv.status()["steps"] == steps0 == 0 and drv.env.info.step == sim_steps0 == 0
    assert srv.stop_count == stops0
    H, A = controller.chunk_shape
    assert all(np.asarray(t["chunk"]).shape == (H, A) for t in report["ticks"])
    assert "no action executed" in report_text(report) and "took 0 step(s)" in report_text(report)


def test_the_observe_role_cannot_send_actions(bridge):
    srv, drv = bridge
    stops0 = srv.stop_count
    with BridgeEnv(srv.url, role="observe") as obs_env:
        assert obs_env.observe().rgb.ndim == 3
        state = obs_env.observe().state
        with pytest.raises(BridgeForbidden) as e:
            obs_env.step(np.array([*state[:3], 0.0], np.float32))
        assert e.value.code == "forbidden" and e.value.needs == "control" and e.value.frame["role"] == "observe"
        assert "observer" in str(e.value)
        for call in (lambda: obs_env.reset(seed=1), obs_env.release, obs_env.hold):
            with pytest.raises(BridgeForbidden):
                call()
        assert isinstance(e.value, BridgeRequestError)  # what older callers catch
        assert obs_env.observe().rgb.ndim == 3  # the connection stays usable
    assert srv.status()["steps"] == 0 and drv.env.info.step == 0 and srv.stop_count == stops0


def test_flags_follow_their_definitions(bridge, controller):
    srv, _ = bridge
    stream = BridgeStream(srv.url)
    try:
        run = ShadowRun(stream, controller, ShadowConfig(ticks=2, rate_hz=0, jump_m=0.001))
        report = run.run()
    finally:
        stream.close()
    spec = stream.spec
    lo, hi = np.asarray(spec.action_low, np.float64), np.asarray(spec.action_high, np.float64)
    tol = 0.01 * (hi - lo)  # the safety filter's default clip tolerance
    for t in report["ticks"]:
        c = np.asarray(t["chunk"], np.float64)
        a32 = c.astype(np.float32).astype(np.float64)
        excess = np.maximum(np.maximum(np.float32(lo) - a32, a32 - np.float32(hi)), 0)
        assert t["clips"].get("clip", []) == [j for j in range(len(c)) if np.any(excess[j] > tol + 1e-9)]
        strict = [j for j in range(len(c)) if np.any((c[j] < lo) | (c[j] > hi))]
        assert sorted(t["outside_limits"] + t["outside_limits_minor"]) == strict
    # the jump: previous chunk shifted by one tick against this one, position dims, metres
    p, c = (np.asarray(t["chunk"], np.float64)[:, :3] for t in report["ticks"])
    want = float(np.linalg.norm(p[1:] - c[:-1], axis=1).max())
    assert report["ticks"][1]["jump_m"] == pytest.approx(want) and report["ticks"][0]["jump_m"] is None
    assert report["ticks"][1]["jump"] == (want > 0.001)
    assert chunk_jump(None, c, [0, 1, 2]) is None and chunk_jump(c, c, [0, 1, 2], shift=0) == 0.0
    flagged = report["summary"]["reasons"]
    assert (report["summary"]["verdict"] == "clear") == (not flagged)
    pic = draw_report(report, run.last_obs)
    assert pic.dtype == np.uint8 and pic.shape[0] == 360 and pic.shape[1] > 720


def test_cli_writes_the_report_on_the_simulator(tmp_path, capsys):
    from workbench.cli import main

    rc = main(["shadow", "--policy", "expert", "--source", "sim:stack_extract", "--ticks", "4", "--drive", "expert",
               "--rate", "0", "--out", str(tmp_path / "r"), "--json"])
    out = capsys.readouterr().out
    assert rc == 0
    rep = json.loads(out)
    assert rep == json.loads((tmp_path / "r" / "report.json").read_text())
    assert rep["executed_actions"] == 0 and rep["summary"]["ticks"] == 4
    assert rep["robot_steps"]["before"] == 0  # the expert, not the shadowed controller, moves the simulator
    assert (tmp_path / "r" / "summary.txt").read_text().startswith("shadow: expert on sim:stack_extract")
    assert (tmp_path / "r" / "chunks.png").stat().st_size > 1000


@pytest.mark.parametrize("args, message", [
    (["--source", "tcp://x"], "source 'tcp://x': expected sim:TASK or ws://HOST:PORT"),
    (["--source", "sim:nope"], "unknown task 'nope'"),
    (["--ticks", "0"], "ticks must be >= 1"),
    (["--source", "ws://127.0.0.1:9", "--drive", "expert"], "--drive moves the embedded simulator only"),
    (["--drive", "teleop"], "drive must be one of none, expert"),
])
def test_cli_bad_input_is_one_line_exit_2(capsys, args, message):
    from workbench.cli import main

    rc = main(["shadow", "--policy", "expert", *args])
    err = capsys.readouterr().err
    assert rc == 2 and message in err and len(err.strip().splitlines()) == 1


def test_a_sim_stream_left_alone_does_not_move():
    s = open_stream("sim:stack_extract", seed=2)
    try:
        assert isinstance(s, SimStream)
        a, b = s.next(), s.next()
        assert a is b and s.robot_steps() == 0
    finally:
        s.close()
    with pytest.raises(ShadowError, match="--token"):
        open_stream("sim:stack_extract", token="abcdefgh123")


def test_overruns_and_stale_observations_follow_their_definitions(bridge, controller):
    srv, drv = bridge
    stream = BridgeStream(srv.url)
    try:  # a 10 us deadline: every inference overruns; a 1 us age limit: every observation is stale
        report = ShadowRun(stream, controller, ShadowConfig(ticks=2, rate_hz=0, deadline_s=1e-5,
                                                            max_obs_age_s=1e-6)).run()
        calm = ShadowRun(stream, controller, ShadowConfig(ticks=2, rate_hz=0, deadline_s=60.0,
                                                          max_obs_age_s=60.0)).run()
    finally:
        stream.close()
    for rep in (report, calm):
        for t in rep["ticks"]:
            assert t["overrun"] == (t["act_ms"] > rep["deadline_ms"])
            assert t["stale"] == (t["obs_age_ms"] > rep["max_obs_age_ms"])
    s = report["summary"]
    assert s["overruns"] == 2 and report["deadline_ms"] == pytest.approx(0.01)
    assert s["verdict"] == "review" and any("2 inference overruns (> 0 ms)" in r for r in s["reasons"])
    assert s["stale"] == sum(t["obs_age_ms"] > 1e-3 for t in report["ticks"])
    assert calm["summary"]["overruns"] == 0 and calm["summary"]["stale"] == 0
    assert not any("overrun" in r or "stale" in r for r in calm["summary"]["reasons"])
    assert srv.status()["steps"] == 0 and drv.env.info.step == 0  # still nothing executed


def test_the_limits_view_draws_each_dimension_against_its_limits(bridge, controller):
    srv, _ = bridge
    stream = BridgeStream(srv.url)
    try:
        report = ShadowRun(stream, controller, ShadowConfig(ticks=1, rate_hz=0, jump_m=10.0)).run()
    finally:
        stream.close()
    from workbench.rollout.shadow import draw_limits

    size, names = 360, report["action_names"]
    strip = size // len(names)
    g = names.index("gripper")
    hi = report["action_limits"]["high"][g]

    def colours(pic):
        part = pic[g * strip:(g + 1) * strip].astype(int)
        blue = np.argwhere((part[..., 2] > 200) & (part[..., 0] < 100) & (part[..., 1] < 120))
        red = np.argwhere((part[..., 0] > 180) & (part[..., 1] < 80) & (part[..., 2] < 80))
        return blue, red

    t = report["ticks"][0]
    blue, red = colours(draw_limits(report, size))
    assert len(blue) and (len(red) > 0) == bool(t["clips"] or t["outside_limits"] or t["jump"])  # red: flagged
    # a chunk whose gripper command is 0.5 above its limit, flagged as the check would: red above the band
    bad = dict(report["ticks"][0])
    chunk = np.asarray(bad["chunk"], np.float64)
    chunk[:, g] = hi + 0.5
    bad.update(chunk=chunk.tolist(), outside_limits=list(range(len(chunk))), clips={"clip": [0]})
    blue, red = colours(draw_limits({**report, "ticks": [bad]}, size))
    assert len(red) > 50 and red[:, 0].max() < blue[:, 0].min()  # every red pixel above the upper limit line
    pic = draw_report({**report, "ticks": [bad]}, None, size)
    assert pic.shape == (size, 3 * size, 3)  # top view, side view, limits (no frame without a camera)


TIMINGS = ("t_s", "obs_age_ms", "infer_ms", "act_ms")


def _untimed(report: dict) -> dict:
    """The report without what the clock decides (timings; overrun and stale are made certain by
    the config of the test that calls this)."""
    r = {k: v for k, v in report.items() if k != "wall_s"}
    r["summary"] = {k: v for k, v in report["summary"].items() if not k.startswith("infer_ms")}
    r["ticks"] = [{k: v for k, v in t.items() if k not in TIMINGS} for t in report["ticks"]]
    return r


def test_on_tick_sees_every_tick_in_order_and_changes_nothing(bridge, controller):
    srv, drv = bridge
    cfg = ShadowConfig(ticks=3, rate_hz=0, deadline_s=60.0, max_obs_age_s=60.0)
    seen: list[tuple[dict, str, int]] = []
    stream = BridgeStream(srv.url)
    try:
        plain = ShadowRun(stream, controller, cfg).run()
        run = ShadowRun(stream, controller, cfg, on_tick=lambda t: seen.append((t, json.dumps(t), len(seen))))
        report = run.run()
        # a callback may end the run: stop() on the second tick, nothing after it
        stopped: list[int] = []
        short = ShadowRun(stream, controller, ShadowConfig(ticks=5, rate_hz=0),
                          on_tick=lambda t: (stopped.append(t["tick"]), t["tick"] == 1 and short.stop()))
        cut = short.run()
    finally:
        stream.close()
    assert [t["tick"] for t, _, _ in seen] == [0, 1, 2] == [i for _, _, i in seen]  # once per tick, in order
    assert all(t is r for (t, _, _), r in zip(seen, report["ticks"]))  # the report's own entry
    assert [json.loads(text) for _, text, _ in seen] == json.loads(json.dumps(report["ticks"]))  # complete when called
    assert _untimed(report) == _untimed(plain)  # the callback changes nothing in the report
    assert stopped == [0, 1] and cut["summary"]["ticks"] == 2
    assert srv.status()["steps"] == 0 and drv.env.info.step == 0


def test_tick_flags_name_what_the_report_flags():
    clean = {"clips": {}, "outside_limits": [], "jump": False, "overrun": False, "stale": False}
    assert tick_flags(clean) == []
    every = {"clips": {"clip": [0]}, "outside_limits": [2], "jump": True, "overrun": True, "stale": True}
    assert tick_flags(every) == list(FLAGS)
    assert tick_flags({**clean, "jump": True, "stale": True}) == ["jump", "stale"]
