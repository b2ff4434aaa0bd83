"""Helpers for tests that start processes (servers) of their own; stdlib only, so that any test
folder can import it (``tests/`` is on ``sys.path`` beside ``tests/conftest.py``), whichever
environment the process it stops runs in."""

from __future__ import annotations

import signal
import subprocess


def stop(p: subprocess.Popen, wait_s: float = 10) -> None:
    """Stop a process this test started, by its own handle: SIGTERM, then SIGKILL after ``wait_s``."""
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(wait_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)
