"""bench/vs_lerobot.py without a usable LeRobot venv: one JSON line that says why, the figure keys
present and null, exit 0 (the benchmark itself is not a unit test: it runs minutes)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
BENCH = ROOT / "bench" / "vs_lerobot.py"
KEYS = ("head_ratio_p50", "whole_policy_ratio_p50", "encoder_ms_p50", "encoder_feature_rel_rms", "rounds",
        "load_before", "load_after")


def test_without_the_lerobot_venv_it_prints_one_skip_line(tmp_path):
    py = tmp_path / "nowhere" / "bin" / "python"
    r = subprocess.run([sys.executable, str(BENCH), "--quick", "--lerobot-python", str(py)], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert len(lines) == 1
    d = json.loads(lines[0])
    assert d["bench"] == "vs_lerobot" and d["skipped"] == f"no LeRobot venv at {py} (build it with scripts/lerobot_env.sh)"
    assert set(KEYS) <= set(d) and d["rounds"] == 0
    assert d["head_ratio_p50"] is None and d["whole_policy_ratio_p50"] is None and d["encoder_ms_p50"] is None
    assert isinstance(d["load_before"], float) and isinstance(d["load_after"], float)


def test_an_unfinished_default_venv_is_skipped_too(tmp_path):
    sys.path.insert(0, str(ROOT / "bench"))
    try:
        from vs_lerobot import lerobot_missing
    finally:
        sys.path.remove(str(ROOT / "bench"))
    py = tmp_path / ".venv-lerobot" / "bin" / "python"
    py.parent.mkdir(parents=True)
    py.write_text("")
    why = lerobot_missing(str(py), str(py))
    assert why is not None and "incomplete (no .installed stamp: scripts/lerobot_env.sh has not finished)" in why
    (tmp_path / ".venv-lerobot" / ".installed").write_text("x")
    assert lerobot_missing(str(py), str(py)) is None
    assert lerobot_missing(str(py), str(tmp_path / "other" / "bin" / "python")) is None  # an explicit interpreter
