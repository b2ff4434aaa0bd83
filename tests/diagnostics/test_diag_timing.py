"""Latency budget arithmetic (docs/diagnostics.md: p50/p95 per stage, serial sums, control budget)."""

import numpy as np
import pytest

from workbench.diagnostics.timing import budget, time_ms


def test_budget_sums_percentiles_and_compares_with_the_control_rate():
    a = np.arange(1, 101, dtype=float)  # p50 50.5, p95 95.05
    b = np.full(20, 3.0)
    lb = budget("act", {"rgb_encoder": a / 10, "head": b}, control_hz=30)
    assert [s.name for s in lb.stages] == ["rgb_encoder", "head"]
    assert lb.stages[0].p50_ms == pytest.approx(5.05) and lb.stages[0].p95_ms == pytest.approx(9.505)
    assert lb.serial_p50_ms == pytest.approx(8.05) and lb.serial_p95_ms == pytest.approx(12.505)
    assert lb.budget_ms == pytest.approx(1000 / 30)
    assert lb.headroom_ms == pytest.approx(1000 / 30 - 12.505)
    assert lb.fits
    slow = budget("dp-ddim16", {"head": np.full(5, 40.0)}, control_hz=30)
    assert not slow.fits and slow.headroom_ms == pytest.approx(1000 / 30 - 40)
    d = budget("x", {"head": b}, control_hz=10).to_dict()
    assert d["budget_ms"] == 100.0 and d["fits"] and d["stages"][0]["n"] == 20
    with pytest.raises(ValueError):
        budget("x", {"head": b}, control_hz=0)


def test_time_ms_counts_reps_and_runs_warmup():
    calls = []
    xs = time_ms(lambda: calls.append(1), reps=4, warmup=2)
    assert len(xs) == 4 and len(calls) == 6 and all(x >= 0 for x in xs)


def test_diagnostics_never_import_ui_libraries():
    import subprocess
    import sys

    code = ("import sys\n"
            "import workbench.diagnostics.attention, workbench.diagnostics.swaps, workbench.diagnostics.saliency\n"
            "import workbench.diagnostics.support, workbench.diagnostics.timing, workbench.diagnostics.pairing\n"
            "import workbench.diagnostics.engine, workbench.commands.diagnostics\n"
            "bad = [m for m in ('viser', 'fastapi', 'rerun') if m in sys.modules]\n"
            "assert not bad, bad\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
