"""The bundled sample policies load, and their recorded evaluation reproduces episode by episode."""

import json
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
BUNDLED = ROOT / "sample_data" / "policies"
NAMES = ["stereopatch_act", "stereopatch_dp", "appearance_act", "patch_mlp_act"]


@pytest.fixture
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)  # as the recorded evaluation ran (one thread per worker)
    yield
    torch.set_num_threads(n)


@pytest.mark.parametrize("name", NAMES)
def test_bundled_policy_is_complete(name):
    from stereopatch.checkpoint import load_policy

    d = BUNDLED / name
    assert (d / "eval.json").exists(), f"{d} lacks eval.json: run `make sample-data`"
    policy = load_policy(d)
    assert policy.cfg.name == name
    s = json.loads((d / "eval.json").read_text())
    assert s["episodes"] == 50 and s["task"] == "stack_extract"
    lo, hi = s["success_ci95"]
    assert lo <= s["success_rate"] <= hi


@pytest.mark.slow
def test_stereopatch_act_evaluation_reproduces(one_thread):
    from stereopatch.evaluate import evaluate

    d = BUNDLED / "stereopatch_act"
    recorded = json.loads((d / "eval.json").read_text())
    again = evaluate(str(d), "stack_extract", episodes=3, seed=recorded["seed"], progress=False)
    for a, b in zip(again["results"], recorded["results"][:3]):
        assert (a["seed"], a["success"], a["failure"]) == (b["seed"], b["success"], b["failure"])
        assert abs(a["steps"] - b["steps"]) <= 1
