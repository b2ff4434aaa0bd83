"""Sharing the compute between requests (workbench/compute.py): the FIFO compute lock, long work that
takes it per slice (a profile does not hold the others up), bounded work per request, 429 when busy."""

from __future__ import annotations

import threading
import time

import pytest
from fastapi.testclient import TestClient

from workbench.api import ApiConfig, create_app
from workbench.api.diagnostics import MAX_PROFILE_REPS, MAX_SWAP_PAIRS
from workbench.compute import FairLock, JobGate

EP = "stack_extract:ep0"


def _wait(pred, timeout=30.0):
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            raise TimeoutError("condition not reached")
        time.sleep(0.002)


def test_fair_lock_serves_waiters_in_order():
    lock = FairLock()
    order: list[int] = []
    lock.acquire()
    threads = []
    for i in range(4):
        t = threading.Thread(target=lambda i=i: (lock.acquire(), order.append(i), lock.release()))
        t.start()
        _wait(lambda: lock.waiting == i + 1)  # queued in this order
        threads.append(t)
    lock.release()
    for t in threads:
        t.join(10)
    assert order == [0, 1, 2, 3] and not lock.locked()
    with pytest.raises(RuntimeError):
        lock.release()


def test_fair_lock_a_tight_loop_cannot_starve_a_waiter():
    """A thread that releases and re-takes the lock at once (a profiling loop) lets a waiter in at its
    next release: the waiter gets it after at most one more turn of the loop."""
    lock = FairLock()
    turns = [0]
    stop = threading.Event()

    def loop() -> None:
        while not stop.is_set():
            with lock:
                turns[0] += 1
                time.sleep(0.001)

    t = threading.Thread(target=loop)
    t.start()
    _wait(lambda: turns[0] > 5)
    got = []

    def waiter() -> None:
        with lock:
            got.append(turns[0])

    w = threading.Thread(target=waiter)
    w.start()
    _wait(lambda: lock.waiting == 1 or got)
    queued_at = turns[0]
    w.join(10)
    stop.set()
    t.join(10)
    assert got and got[0] <= queued_at + 1


def test_job_gate_runs_one_queues_one_refuses_more():
    class Busy(Exception):
        pass

    gate = JobGate(running=1, waiting=1, error=Busy)
    release = threading.Event()
    started = []

    def job(name: str) -> None:
        with gate.job(name):
            started.append(name)
            release.wait(10)

    a = threading.Thread(target=job, args=("a",))
    a.start()
    _wait(lambda: started == ["a"])
    b = threading.Thread(target=job, args=("b",))
    b.start()
    _wait(lambda: gate._queued == 1)
    with pytest.raises(Busy, match="busy with a"):
        with gate.job("c"):
            pass
    release.set()
    a.join(10)
    b.join(10)
    assert started == ["a", "b"] and gate.busy() == []


def test_a_profile_does_not_hold_the_compute_lock_for_its_whole_run(session):
    """A maximal profile takes the compute lock per timed call: a frame analysis asked for while it
    runs is answered before the profile ends."""
    out: dict = {}

    def profile() -> None:
        out["budgets"] = session.profile("tiny_sp", EP, 0, reps=MAX_PROFILE_REPS, warmup=0, control_hz=29.5)

    t = threading.Thread(target=profile)
    t.start()
    try:
        _wait(lambda: session.progress["message"].startswith("profiling") or "budgets" in out)
        a = session.analysis("tiny_sp_g2", EP, 3)  # uncached: needs the compute lock
        assert a.actions.shape == (6, 4)
        assert t.is_alive(), "the analysis had to wait for the whole profile"
    finally:
        t.join(120)
    assert out["budgets"][0].extras["reps"] == MAX_PROFILE_REPS


@pytest.fixture(scope="module")
def client(session):
    with TestClient(create_app(session, ApiConfig())) as c:
        yield c


def test_work_per_request_is_bounded(client):
    r = client.post("/api/diagnostics/profile", json={"policy": "tiny_sp", "reps": 1000})
    assert r.status_code == 422 and f"less than or equal to {MAX_PROFILE_REPS}" in r.json()["message"]
    r = client.post("/api/diagnostics/profile", json={"policy": "tiny_sp", "warmup": 100})
    assert r.status_code == 422
    r = client.post("/api/diagnostics/swap", json={"policy": "tiny_sp", "auto": True, "max_pairs": 4096})
    assert r.status_code == 422 and str(MAX_SWAP_PAIRS) in r.json()["message"]


def test_too_many_long_jobs_get_429(client, session):
    release = threading.Event()
    holding = []

    def hold(name: str) -> None:
        with session.jobs.job(name):
            holding.append(name)
            release.wait(30)

    ts = [threading.Thread(target=hold, args=(n,)) for n in ("export x", "export y")]
    ts[0].start()
    _wait(lambda: holding == ["export x"])
    ts[1].start()
    _wait(lambda: session.jobs._queued == 1)
    try:
        r = client.post("/api/diagnostics/profile", json={"policy": "tiny_sp", "reps": 3, "warmup": 0, "hz": 31})
        assert r.status_code == 429 and "busy with export x" in r.json()["detail"]
    finally:
        release.set()
        for t in ts:
            t.join(10)
