"""Shared fixtures. Tests run on the CPU with tiny configs; keep each file to seconds."""

from __future__ import annotations

import atexit
import ctypes
import os
import shutil
import sys
import tempfile

import numpy as np
import psutil
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
# the default feature cache (~/.cache/stereopatch/features) is the user's: tests that do not pass a
# cache folder write into a throw-away one (subprocesses inherit it)
os.environ["STEREOPATCH_FEATURE_CACHE"] = _features = tempfile.mkdtemp(prefix="stereopatch-test-features-")
atexit.register(shutil.rmtree, _features, ignore_errors=True)
# ... and so does the default recordings root of `workbench serve` (~/.local/share/...; each server
# of tests/app/servers.py gets a fresh one of its own)
os.environ["WORKBENCH_RECORDINGS"] = _recordings = tempfile.mkdtemp(prefix="stereopatch-test-recordings-")
atexit.register(shutil.rmtree, _recordings, ignore_errors=True)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


# --- nothing a test starts outlives the suite ---------------------------------------------------
# The test process becomes a child subreaper (Linux prctl): a process a test starts that outlives
# its parent (a daemon, a pool worker of a killed campaign, a Ray raylet) is reparented to pytest
# instead of init. At the end of the session every process still below pytest is listed (so the
# leak is visible in the output) and stopped by its PID. A leaked process holding the terminal or
# CI's output pipe open would otherwise keep CI waiting long after the last test.
_PR_SET_CHILD_SUBREAPER = 36


def pytest_configure(config):
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0)
        except (OSError, AttributeError):  # not Linux's libc: leaks are then only those still attached
            pass


def _descendants() -> list[psutil.Process]:
    """Processes below pytest, except multiprocessing's resource tracker (it ends with pytest)."""
    try:
        procs = psutil.Process().children(recursive=True)
    except psutil.Error:
        return []
    out = []
    for p in procs:
        try:
            if "multiprocessing.resource_tracker" not in " ".join(p.cmdline()):
                out.append(p)
        except psutil.Error:
            continue
    return out


def pytest_sessionfinish(session, exitstatus):
    left = _descendants()
    if not left:
        return
    lines = []
    for p in left:
        try:
            lines.append(f"  pid {p.pid}: {' '.join(p.cmdline())[:160]}")
        except psutil.Error:
            continue
    if lines:
        print("\n[tests] processes still running after the suite, now stopped:\n" + "\n".join(lines),
              file=sys.stderr)
    for p in left:
        try:
            p.terminate()
        except psutil.Error:
            pass
    _, alive = psutil.wait_procs(left, timeout=5)
    for p in alive:
        try:
            p.kill()
        except psutil.Error:
            pass
    psutil.wait_procs(alive, timeout=5)


# --- nothing runs at real-time priority -----------------------------------------------------------
# Where the kernel lets a root process do it, a library called in-process has been seen to leave the
# test process's main thread (and some gRPC threads) in SCHED_FIFO at priority 99; every server,
# simulator child and browser a later test starts inherits it, and two busy Chromium renderers at
# real-time priority starve everything else on a 2-core machine (a browser test then times out).
# After each test the process's threads are put back to the normal policy, and the first test that
# left them so is named once in the output, so the culprit can be found.
_RT_SEEN: list[str] = []


def _unset_realtime() -> bool:
    if not hasattr(os, "sched_getscheduler"):
        return False
    found = False
    for tid in (int(t) for t in os.listdir("/proc/self/task")):
        try:
            if os.sched_getscheduler(tid) in (os.SCHED_FIFO, os.SCHED_RR):
                found = True
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        except OSError:  # a thread that ended meanwhile, or no permission: nothing to undo
            continue
    return found


@pytest.fixture(autouse=True)
def _no_realtime_priority(request):
    yield
    if _unset_realtime() and not _RT_SEEN:
        _RT_SEEN.append(request.node.nodeid)
        print(f"\nconftest: {request.node.nodeid} left this process at real-time priority (SCHED_FIFO/RR): "
              "put back to SCHED_OTHER", file=sys.stderr)
