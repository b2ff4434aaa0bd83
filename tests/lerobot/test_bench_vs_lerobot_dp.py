"""bench/vs_lerobot.py's opt-in Diffusion Policy comparison, without a usable LeRobot venv: with
``--dp`` the skip line carries the DP keys (null), without it they are absent (the ``--quick`` line's
keys stay what they were). The comparison itself is a benchmark, not a unit test (minutes)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
BENCH = ROOT / "bench" / "vs_lerobot.py"
DP_KEYS = ("dp_ratio_p50", "lerobot_dp_infer_ms_p50", "project_dp_infer_ms_p50")


def _line(tmp_path, *args: str) -> dict:
    py = tmp_path / "nowhere" / "bin" / "python"
    r = subprocess.run([sys.executable, str(BENCH), *args, "--lerobot-python", str(py)], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert len(lines) == 1
    return json.loads(lines[0])


def test_dp_keys_only_with_dp(tmp_path):
    quick = _line(tmp_path, "--quick")
    assert not set(DP_KEYS) & set(quick) and "dp_rounds" not in quick
    for flag in ("--dp", "--dp-only"):
        d = _line(tmp_path, "--quick", flag)
        assert all(d[k] is None for k in DP_KEYS) and d["dp_rounds"] == 0 and d["skipped"].startswith("no LeRobot venv")
        assert set(quick) <= set(d) and d["head_ratio_p50"] is None
