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


def test_variants_are_checked_and_the_new_keys_are_in_the_skip_line(tmp_path):
    py = tmp_path / "nowhere" / "bin" / "python"
    r = subprocess.run([sys.executable, str(BENCH), "--quick", "--variants", "fastest,nope", "--lerobot-python", str(py)],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and not r.stdout
    assert ("--variants: unknown 'nope'; known: float32, bfloat16, int8, ort-int8, ort-int8-all, fastest_ort_int8_all, "
            "fastest_ort_int8_lean, fastest") in r.stderr
    r = subprocess.run([sys.executable, str(BENCH), "--quick", "--variants", "fastest", "--lerobot-python", str(py)],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    d = json.loads(r.stdout)
    for k in ("whole_policy_ratio_p50_fastest", "whole_policy_ratio_p50_fastest_ort_int8_all",
              "whole_policy_cpu_ratio_p50_fastest", "encoder_feature_rel_rms_ort_int8_lean",
              "whole_policy_ratio_p50_ov_int8", "encoder_ms_p50_ov_int8", "encoder_feature_rel_rms_ov_int8",
              "encoder_feature_rel_rms_pretrained_ov_int8", "whole_policy_ratio_p50_fastest_ort_int8_lean",
              "whole_policy_cpu_ratio_p50_fastest_ort_int8_lean"):
        assert k in d and d[k] is None, k


def test_timed_reports_the_calling_threads_cpu_time_beside_the_wall_clock():
    import time

    sys.path.insert(0, str(ROOT / "bench"))
    try:
        from vs_lerobot import timed
    finally:
        sys.path.remove(str(ROOT / "bench"))

    def busy():
        t = time.thread_time()
        while time.thread_time() - t < 0.03:
            pass

    slept, worked = timed(lambda: time.sleep(0.03), 2, warmup=0), timed(busy, 2, warmup=0)
    assert len(slept) == len(slept.cpu) == 2 and min(slept) >= 30 and max(slept.cpu) < 10  # waiting is no CPU time
    assert min(worked.cpu) >= 30 and all(w >= c - 1 for w, c in zip(worked, worked.cpu))
