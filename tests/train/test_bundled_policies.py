"""The bundled sample policies load, and their recorded evaluation holds on this machine.

What an evaluation promises (docs/evaluation.md, "Reproducibility"): on one machine, with one torch
thread and one CPU kernel set, a campaign is bit-identical run after run; on another machine (another
kernel set: ``ATEN_CPU_CAPABILITY`` default / avx2 / avx512) the closed loop may diverge after a
few ulps of difference in one forward pass, so only what is statistically stable is compared with the
recorded ``eval.json``: the seeds, the success rate (interval overlap) and the distribution of
outcome classes (success / each failure class), never step counts.
"""

import json
import math
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
BUNDLED = ROOT / "sample_data" / "policies"
NAMES = ["stereopatch_act", "stereopatch_dp", "appearance_act", "patch_mlp_act"]

N_AGAIN = 10  # episodes re-run against the recorded campaign
# a test at this level rejects a campaign that agrees with the recorded one about once in a thousand
# machines; a broken policy or evaluation (success 80% -> 20%, a new failure class in most episodes)
# is far below it at 10 episodes
ALPHA = 1e-3
Z = 3.29  # two-sided normal quantile of ALPHA, for the Wilson intervals


@pytest.fixture
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)  # as the recorded evaluation ran (one thread per worker)
    yield
    torch.set_num_threads(n)


@pytest.mark.parametrize("name", NAMES)
def test_bundled_policy_is_complete(name):
    from stereopatch.checkpoint.store import load_policy

    d = BUNDLED / name
    assert (d / "eval.json").exists(), f"{d} lacks eval.json: run `make sample-data`"
    policy = load_policy(d)
    assert policy.cfg.name == name
    s = json.loads((d / "eval.json").read_text())
    assert s["episodes"] == 50 and s["task"] == "stack_extract"
    lo, hi = s["success_ci95"]
    assert lo <= s["success_rate"] <= hi
    assert [r["seed"] for r in s["results"]] == [s["seed"] + i for i in range(50)]


# ----------------------------------------------------------------------------------------------
# statistical agreement of two campaigns


def fisher_exact(a: int, b: int, c: int, d: int) -> float:
    """Two-sided p-value of Fisher's exact test for the 2x2 table [[a, b], [c, d]] (the
    probabilities of every table with the same margins that is no more likely than this one)."""
    row, col, n = a + b, a + c, a + b + c + d

    def p(x: int) -> float:
        return math.comb(col, x) * math.comb(n - col, row - x) / math.comb(n, row)

    here = p(a)
    lo, hi = max(0, row + col - n), min(row, col)
    return min(1.0, sum(q for q in (p(x) for x in range(lo, hi + 1)) if q <= here * (1 + 1e-9)))


def wilson(k: int, n: int, z: float = Z) -> tuple[float, float]:
    ph = k / n
    centre = (ph + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(ph * (1 - ph) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


def outcome(r: dict) -> str:
    return "success" if r["success"] else str(r["failure"])


def disagreements(new: list[dict], recorded: list[dict]) -> list[str]:
    """Why campaign ``new`` is not a plausible re-run of ``recorded`` (nothing when it is): the
    success intervals (at level ALPHA) must overlap, and no outcome class may be more or less
    frequent than Fisher's exact test allows at level ALPHA."""
    out = []
    kn, km = sum(r["success"] for r in new), sum(r["success"] for r in recorded)
    (a, b), (c, d) = wilson(kn, len(new)), wilson(km, len(recorded))
    if b < c or d < a:
        out.append(f"success {kn}/{len(new)} (interval [{a:.2f}, {b:.2f}]) vs recorded {km}/{len(recorded)} "
                   f"([{c:.2f}, {d:.2f}])")
    cn, cm = Counter(map(outcome, new)), Counter(map(outcome, recorded))
    for cls in sorted(set(cn) | set(cm)):
        p = fisher_exact(cn[cls], len(new) - cn[cls], cm[cls], len(recorded) - cm[cls])
        if p < ALPHA:
            out.append(f"outcome {cls!r}: {cn[cls]}/{len(new)} vs recorded {cm[cls]}/{len(recorded)} (p = {p:.2g})")
    return out


def test_fisher_exact_matches_the_textbook_values():
    assert fisher_exact(3, 1, 1, 3) == pytest.approx(0.4857142857)  # Fisher's tea-tasting table
    assert fisher_exact(10, 0, 0, 10) == pytest.approx(2 / math.comb(20, 10))
    assert fisher_exact(1, 9, 11, 3) == pytest.approx(0.002759, abs=1e-6)
    assert fisher_exact(5, 5, 5, 5) == pytest.approx(1.0)


def test_agreement_accepts_a_resample_and_rejects_another_policy():
    recorded = json.loads((BUNDLED / "stereopatch_act" / "eval.json").read_text())["results"]
    assert disagreements(recorded[:N_AGAIN], recorded) == []
    assert disagreements(recorded[-N_AGAIN:], recorded) == []
    # an appearance-only policy fails in other ways (empty grasps, timeouts) and half as often succeeds
    other = json.loads((BUNDLED / "appearance_act" / "eval.json").read_text())["results"]
    worst = [r for r in other if not r["success"]][:N_AGAIN]
    problems = disagreements(worst, recorded)
    assert any(p.startswith("success ") for p in problems), problems
    assert any(p.startswith("outcome 'multi'") or p.startswith("outcome 'empty'") for p in problems), problems


@pytest.mark.slow
def test_stereopatch_act_evaluation_agrees_with_the_recorded_campaign(one_thread):
    from stereopatch.evaluation.evaluate import evaluate

    d = BUNDLED / "stereopatch_act"
    recorded = json.loads((d / "eval.json").read_text())
    again = evaluate(str(d), "stack_extract", episodes=N_AGAIN, seed=recorded["seed"], progress=False)
    assert [r["seed"] for r in again["results"]] == [r["seed"] for r in recorded["results"][:N_AGAIN]]
    assert disagreements(again["results"], recorded["results"]) == []
    # every episode ends in a known way: a success or one of the task's failure classes
    assert all(r["success"] == (r["failure"] is None) for r in again["results"])


# ----------------------------------------------------------------------------------------------
# one machine: bit-identical


def _campaign_in_a_fresh_process(tmp_path: Path, tag: str, hash_seed: str) -> list[dict]:
    results = tmp_path / f"{tag}.results.jsonl"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONHASHSEED": hash_seed}
    proc = subprocess.run([sys.executable, "-m", "stereopatch.cli", "eval", "--policy",
                           str(BUNDLED / "stereopatch_act"), "--task", "stack_extract", "--episodes", "2",
                           "--seed", "100003", "--results", str(results), "--quiet"],
                          env=env, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = [json.loads(x) for x in results.read_text().splitlines()]
    assert lines[0]["type"] == "campaign" and len(lines) == 3
    for rec in lines[1:]:
        rec.pop("wall_s"), rec.pop("finished")  # clocks, not results
    return sorted(lines[1:], key=lambda r: r["index"])


@pytest.mark.slow
def test_a_campaign_run_twice_on_this_machine_is_bit_identical(tmp_path):
    first = _campaign_in_a_fresh_process(tmp_path, "first", "1")
    second = _campaign_in_a_fresh_process(tmp_path, "second", "2")
    # whole records, final object poses included: JSON floats are written exactly (shortest repr)
    assert first == second
    assert [r["seed"] for r in first] == [100003, 100004]
    assert all(isinstance(r["steps"], int) and r["steps"] > 0 for r in first)
