"""scripts/gpu_check.sh on this CPU: without a GPU it skips cleanly (exit 0, one line, no results);
``--smoke`` runs its checks with tiny settings and collects one JSON line per check plus a summary;
bad options are refused. (The --smoke subset keeps this file to seconds; every check goes through
the same ``run`` function of the script.)"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "gpu_check.sh"


def _run(*args: str, env: dict[str, str] | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    e = {**os.environ, "PYTHON": sys.executable, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", **(env or {})}
    return subprocess.run(["bash", str(SCRIPT), *args], cwd=ROOT, env=e, capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL)


def test_without_a_gpu_it_skips_cleanly(tmp_path):
    out = tmp_path / "results.jsonl"
    r = _run("--out", str(out), env={"CUDA_VISIBLE_DEVICES": ""})  # hides any GPU this runs on
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("gpu_check: no GPU: skipped") and len(r.stdout.splitlines()) == 1
    assert not out.exists()


def test_bad_options_are_refused():
    r = _run("--only", "nonsense")
    assert r.returncode == 2 and "unknown check nonsense for --only (known: encode_fuse," in r.stderr
    r = _run("--fast")
    assert r.returncode == 2 and "unknown option --fast" in r.stderr


def test_smoke_run_collects_one_json_line_per_check(tmp_path):
    out = tmp_path / "results.jsonl"
    r = _run("--smoke", "--only", "paper_preset,train_eager", "--out", str(out), timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "gpu_check: encode_fuse: not run (--only)" in r.stdout and "gpu_check: paper_preset: ok" in r.stdout
    lines = [json.loads(x) for x in out.read_text().splitlines()]
    assert [d["check"] for d in lines] == ["paper_preset", "train_eager", "summary"]
    paper, train, summary = lines
    assert paper["bench"] == "paper_preset" and paper["smoke"] and paper["head_tokens"] == 800
    assert paper["stages"]["act"]["budget_ms"] == 33.33 and paper["stages"]["act"]["fits_30hz"] in (True, False)
    assert {"rgb_encoder", "depth_encoder", "fusion", "head"} <= set(paper["stages"]["act"]["stage_ms"])
    assert paper["train_steps_per_s_cached"] > 0 and paper["train_steps_per_s_uncached"] > 0
    assert train["steps"] == 2 and train["device"] == "cpu" and not train["compile"]
    assert train["encoder_precision"] == {"rgb": "float32", "depth": "float32"}  # autocast is for CUDA only
    assert summary == {**summary, "device": "cpu", "smoke": True, "compile": False, "failed": [],
                       "checks": ["paper_preset", "train_eager"]}
    assert summary["train_steps_per_s"]["train_eager"] == train["steps_per_s"]
