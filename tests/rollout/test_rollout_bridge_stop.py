"""A bridge ``stop`` / ``estop`` stops: queued requests are cancelled, nothing moves afterwards.

Real sockets on 127.0.0.1: an in-process server with a fake driver whose commands take a known
time (so that requests queue up behind a running one), and a real ``workbench bridge`` subprocess
serving the simulator for the pipelined case as a client would send it.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from workbench.rollout.bridge import BridgeCancelled, BridgeEnv, BridgeHeld, BridgeServer
from rollout_helpers import BridgeProcess, FakeDriver, RawBridge, wait_for

A = np.array([0.0, 0.0, 0.1, 0.0], np.float32)


class SlowDriver(FakeDriver):
    """FakeDriver whose ``send_action`` takes ``step_s`` and records when each command ran."""

    def __init__(self, step_s: float):
        super().__init__(step_s=0.0)  # the base class does not sleep: this one does, once
        self.slow_s = step_s
        self.started = threading.Event()
        self.spans: list[tuple[float, float]] = []

    def send_action(self, action):
        t0 = time.monotonic()
        self.started.set()
        time.sleep(self.slow_s)
        out = super().send_action(action)
        self.spans.append((t0, time.monotonic()))
        return out


def steps(first_id: int, n: int) -> list[dict]:
    return [{"type": "step", "id": first_id + i, "action": A} for i in range(n)]


def test_stop_cancels_every_queued_step_and_restops_after_the_one_in_flight():
    drv = SlowDriver(step_s=0.5)
    with BridgeServer(drv, deadman_s=5.0) as srv, RawBridge(srv.url) as c:
        assert c.welcome["type"] == "welcome"
        assert c.call({"type": "reset", "id": 1})["type"] == "obs"
        for m in steps(10, 7):
            c.send(m)
        assert drv.started.wait(5)  # step 10 is inside the driver, 11..16 wait in the queue
        t_stop = time.monotonic()
        c.send({"type": "stop", "id": 99})
        order = c.frames_until(99)  # every frame up to the stop's answer, in arrival order
        r = {m["id"]: m for m in order}
        t_done = time.monotonic()
        assert set(r) == {99, *range(10, 17)}
        assert r[99]["type"] == "stopped" and sorted(r[99]["cancelled"]) == list(range(11, 17))
        assert r[10]["type"] == "obs" and r[10]["preempted"]  # it was already running: it finished and says so
        # stopped comes last, after the running step's obs, and names that step
        assert order[-1]["id"] == 99 and r[99]["running"] == {"id": 10, "type": "step"}
        assert r[99]["settle_ms"] > 0 and r[99]["stop_ms"] < r[99]["settle_ms"]
        for i in range(11, 17):
            assert r[i]["type"] == "error" and r[i]["code"] == "cancelled" and r[i]["by"] == "stop", r[i]
            assert not r[i]["fatal"]
        time.sleep(0.5)
        assert len(drv.actions) == 1  # only the step in flight ever reached the driver
        # driver.stop() at once (not behind the running step), and again once that step returned
        assert len(drv.stops) == 2 and t_stop <= drv.stops[0] < drv.spans[0][1]
        assert drv.stops[1] >= drv.spans[0][1] and drv.stops[1] <= t_done + 0.5
        assert [s["reason"] for s in srv.stops] == ["client", "preempted"]
        st = c.call({"type": "status", "id": 100})
        assert not st["active"] and st["held"] and st["latch"] == "stop" and st["steps"] == 1
        # nothing moves until a new reset (or release): a step after the stop is refused
        r = c.call({"type": "step", "id": 101, "action": A})
        assert r["type"] == "error" and r["code"] == "held" and r["latch"] == "stop"
        assert len(drv.actions) == 1
        assert c.call({"type": "reset", "id": 102})["type"] == "obs"
        assert c.call({"type": "step", "id": 103, "action": A})["type"] == "obs"
        assert c.call({"type": "stop", "id": 104})["cancelled"] == []
        assert c.call({"type": "release", "id": 105})["type"] == "released"
        assert c.call({"type": "step", "id": 106, "action": A})["type"] == "obs"


def test_pipelined_steps_then_stop_through_a_real_bridge(tmp_path):
    """The reported case as a client sends it: hello, reset, 7 steps, stop without waiting."""
    with BridgeProcess("--driver", "sim:stack_extract", log=tmp_path / "bridge.log") as bp, RawBridge(bp.url, bp.token) as c:
        state = c.call({"type": "reset", "id": 1, "seed": 0}, timeout=60)["obs"]["state"]
        a = np.array([*state[:3], 0.0], np.float32)
        for i in range(7):
            c.send({"type": "step", "id": 10 + i, "action": a})
        c.send({"type": "stop", "id": 99})
        r = c.replies({99, *range(10, 17)}, timeout=60)
        assert r[99]["type"] == "stopped"
        done = [i for i in range(10, 17) if r[i]["type"] == "obs"]
        cancelled = [i for i in range(10, 17) if r[i].get("code") == "cancelled"]
        assert len(done) <= 1 and len(done) + len(cancelled) == 7 and sorted(r[99]["cancelled"]) == cancelled
        time.sleep(0.3)
        st = c.call({"type": "status", "id": 100})
        assert not st["active"] and st["steps"] == len(done) and st["latch"] == "stop"
        r = c.call({"type": "step", "id": 101, "action": a})
        assert r["code"] == "held"
        assert c.call({"type": "status", "id": 102})["steps"] == len(done)


def test_an_observer_estop_latches_until_released_with_estop():
    drv = SlowDriver(step_s=1.0)  # the e-stop must arrive while step 10 runs, also on a loaded machine
    with BridgeServer(drv, deadman_s=5.0) as srv, RawBridge(srv.url) as c, RawBridge(srv.url, role="observe") as o:
        c.call({"type": "reset", "id": 1})
        for m in steps(10, 4):
            c.send(m)
        assert drv.started.wait(5)
        # steps 11..13 wait in the server's queue before the observer's e-stop goes out: they come on
        # another connection, so nothing else orders them (on a loaded machine 13 could come later)
        assert wait_for(lambda: srv._controller is not None and srv._controller.mailbox._requests == 3, 10)
        r = o.call({"type": "estop", "id": 7})  # anyone on the bridge may hit the e-stop
        t_stopped = time.monotonic()
        assert r["type"] == "stopped" and r["latch"] == "estop" and sorted(r["cancelled"]) == [11, 12, 13]
        # the observer hears stopped only once the step the controller was running has returned
        assert r["running"] == {"id": 10, "type": "step"} and drv.spans and drv.spans[0][1] <= t_stopped
        got = c.replies(set(range(10, 14)))
        assert got[10]["type"] == "obs" and all(got[i]["code"] == "cancelled" and got[i]["by"] == "estop"
                                                for i in (11, 12, 13))
        assert srv.stops[0]["reason"] == "estop"
        n = len(drv.actions)
        # neither a step nor a reset (homing moves the robot) passes the e-stop; a plain release neither
        for m in ({"type": "step", "id": 20, "action": A}, {"type": "reset", "id": 21},
                  {"type": "release", "id": 22}):
            r = c.call(m)
            assert r["type"] == "error" and r["code"] == "held" and r["latch"] == "estop", (m, r)
        # observers cannot clear it; a plain stop does not weaken it
        assert o.call({"type": "release", "id": 8, "estop": True})["code"] == "forbidden"
        c.call({"type": "stop", "id": 23})
        assert c.call({"type": "status", "id": 24})["latch"] == "estop"
        assert len(drv.actions) == n
        assert c.call({"type": "release", "id": 25, "estop": True})["type"] == "released"
        assert c.call({"type": "step", "id": 26, "action": A})["type"] == "obs"
        assert len(drv.actions) == n + 1


def test_the_latch_outlives_the_connection():
    drv = FakeDriver()
    with BridgeServer(drv, deadman_s=5.0) as srv:
        with RawBridge(srv.url) as c:
            c.call({"type": "reset", "id": 1})
            c.call({"type": "step", "id": 2, "action": A})
        # the controller vanished mid-episode: stopped, and the next controller must reset or release
        assert wait_for(lambda: srv.status()["controller"] is None, timeout=5)
        assert srv.stops[-1]["reason"] == "disconnect"
        with RawBridge(srv.url) as c:
            r = c.call({"type": "step", "id": 1, "action": A})
            assert r["code"] == "held" and r["latch"] == "disconnect"
            assert len(drv.actions) == 1
            c.call({"type": "reset", "id": 2})
            assert c.call({"type": "step", "id": 3, "action": A})["type"] == "obs"


def test_bridge_env_hold_cancels_a_queued_step_of_another_thread():
    drv = SlowDriver(step_s=0.4)
    with BridgeServer(drv, deadman_s=5.0) as srv, BridgeEnv(srv.url) as env:
        env.reset()
        out: dict = {}

        def step(name: str) -> None:
            try:
                out[name] = env.step(A)
            except Exception as e:  # reported to the test
                out[name] = e

        ta = threading.Thread(target=step, args=("a",))
        ta.start()
        assert drv.started.wait(5)
        tb = threading.Thread(target=step, args=("b",))
        tb.start()
        assert wait_for(lambda: env._inflight == 2, timeout=5)
        time.sleep(0.05)  # b's frame is at the server, queued behind a
        env.hold()
        ta.join(5)
        tb.join(5)
        assert isinstance(out["a"], tuple)  # in flight: completed
        assert isinstance(out["b"], BridgeCancelled) and out["b"].code == "cancelled" and out["b"].by == "stop"
        assert len(drv.actions) == 1
        with pytest.raises(BridgeHeld) as e:
            env.step(A)
        assert e.value.latch == "stop"
        env.release()
        env.step(A)
        env.estop()
        with pytest.raises(BridgeHeld) as e:
            env.reset()
        assert e.value.latch == "estop"
        env.release(estop=True)
        env.reset()
        assert len(drv.actions) == 0 and srv.status()["latch"] is None


def test_runner_pause_resume_and_estop_through_the_latching_bridge():
    from workbench.rollout.runner import RunConfig, Runner
    from rollout_helpers import ScriptController

    drv = FakeDriver()
    with BridgeServer(drv, deadman_s=2.0) as srv, BridgeEnv(srv.url) as env:
        r = Runner(env, ScriptController(lambda t, obs: [0.0, 0.0, 0.1, 0.0]),
                   RunConfig(episodes=1, realtime=True, rate_hz=50.0))
        r.start()
        try:
            assert wait_for(lambda: r.snapshot()["step"] >= 5, timeout=20)
            r.pause()
            assert wait_for(lambda: r.state == "paused", timeout=5)
            assert wait_for(lambda: srv.status()["latch"] == "stop", timeout=5)
            n = len(drv.actions)
            time.sleep(0.2)
            assert len(drv.actions) == n
            r.resume()  # the runner releases its own hold before it steps again
            assert wait_for(lambda: len(drv.actions) >= n + 5, timeout=10), r.error
            r.estop("test")
            assert wait_for(lambda: r.state == "estopped", timeout=5)
            assert srv.status()["latch"] == "estop"
            n = len(drv.actions)
            time.sleep(0.2)
            assert len(drv.actions) == n
            r.clear_estop()
            assert wait_for(lambda: r.state == "paused", timeout=5)
            r.resume()
            assert wait_for(lambda: len(drv.actions) >= n + 5, timeout=10), r.error
            assert r.error is None
        finally:
            r.stop()
            r.wait(10)
