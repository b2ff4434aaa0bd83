import json

import pytest

from stereopatch.evaluation.evaluate import EpisodeResult, format_rate, markdown_table, summarize, wilson_interval


@pytest.mark.parametrize("k,n,lo,hi", [
    (0, 10, 0.0, 0.2775), (5, 10, 0.2366, 0.7634), (10, 10, 0.7225, 1.0),
    (1, 40, 0.0044, 0.1288),
])
def test_wilson_interval_known_values(k, n, lo, hi):
    a, b = wilson_interval(k, n)
    assert a == pytest.approx(lo, abs=1e-3) and b == pytest.approx(hi, abs=1e-3)


def test_wilson_bad_input():
    with pytest.raises(ValueError, match="0 <= k <= n"):
        wilson_interval(5, 3)


def test_summary_counts_milestones_over_a_common_denominator():
    rs = [EpisodeResult(0, 0, True, {"reach": True, "grasp": True, "lift": True}, None, 50),
          EpisodeResult(1, 1, False, {"reach": True, "grasp": True, "lift": False}, "empty", 80),
          EpisodeResult(2, 2, False, {"reach": True, "grasp": False, "lift": False}, "multi", 80),
          EpisodeResult(3, 3, False, {"reach": False}, None, 100)]
    s = summarize(rs, ["reach", "grasp", "lift"])
    assert s["successes"] == 1 and s["episodes"] == 4 and s["success_str"] == "1/4 (25.0%)"
    assert s["milestones"] == {"reach": 3, "grasp": 2, "lift": 1}
    assert s["milestones_str"]["grasp"] == "2/4 (50.0%)"
    assert s["failures"] == {"empty": 1, "multi": 1, "timeout": 1}
    assert s["mean_steps"] == pytest.approx((50 + 80 + 80 + 100) / 4)
    assert "splits" not in s
    md = markdown_table(s, "t")
    assert "| all | 1/4 (25.0%) |" in md
    assert format_rate(66, 80) == "66/80 (82.5%)"
    json.dumps(s)


def test_milestones_are_cumulative_in_the_task_order():
    """A later milestone counts only if every earlier one was reached (hand-computed)."""
    M = ("reach", "grasp", "lift", "place")

    def ep(i, flags, success=False, failure=None, split=None, kind=None):
        return EpisodeResult(i, 100 + i, success, dict(zip(M, flags)), failure, 60 + i, split=split, kind=kind)

    rs = [ep(0, (1, 1, 1, 1), True, split="seen", kind="seen"),
          ep(1, (0, 1, 1, 0), failure="timeout", split="heldout", kind="between"),  # grasp, no reach
          ep(2, (1, 1, 0, 1), failure="dropped", split="seen", kind="seen"),       # place without lift
          ep(3, (1, 1, 1, 0), failure="timeout", split="heldout", kind="beyond")]
    s = summarize(rs, list(M))
    assert s["milestone_order"] == list(M)
    # e0: r g l p; e1: -; e2: r g; e3: r g l
    assert s["milestones"] == {"reach": 3, "grasp": 3, "lift": 2, "place": 1}
    assert s["milestones_raw"] == {"reach": 3, "grasp": 4, "lift": 3, "place": 2}
    assert s["milestones_str"] == {"reach": "3/4 (75.0%)", "grasp": "3/4 (75.0%)", "lift": "2/4 (50.0%)",
                                   "place": "1/4 (25.0%)"}
    assert list(s["splits"]) == ["seen", "heldout"]
    seen, held = s["splits"]["seen"], s["splits"]["heldout"]
    assert (seen["episodes"], seen["successes"]) == (2, 1)
    assert seen["milestones"] == {"reach": 2, "grasp": 2, "lift": 1, "place": 1}
    assert "kinds" not in seen and "splits" not in seen
    assert held["milestones"] == {"reach": 1, "grasp": 1, "lift": 1, "place": 0}
    assert held["failures"] == {"timeout": 2}
    assert held["kinds"]["between"]["milestones"] == {"reach": 0, "grasp": 0, "lift": 0, "place": 0}
    assert held["kinds"]["beyond"]["milestones"] == {"reach": 1, "grasp": 1, "lift": 1, "place": 0}
    md = markdown_table(s)
    rows = [line.split(" | ")[0].lstrip("| ") for line in md.splitlines() if line.startswith("| ")]
    assert rows == ["split", "all", "seen", "heldout", "heldout: between", "heldout: beyond"]
    assert "| seen | 1/2 (50.0%) | [9.5, 90.5]% | 2/2 (100.0%) | 2/2 (100.0%) | 1/2 (50.0%) | 1/2 (50.0%) | dropped 1 |" in md


def test_a_milestone_missing_from_an_episode_breaks_its_chain():
    rs = [EpisodeResult(0, 0, False, {"grasp": True, "lift": True}, "timeout", 10)]
    assert summarize(rs, ["reach", "grasp", "lift"])["milestones"] == {"reach": 0, "grasp": 0, "lift": 0}
    # without a given order the chain follows first appearance
    assert summarize(rs)["milestones"] == {"grasp": 1, "lift": 1}


def test_expert_through_the_evaluation_loop_reports_its_success(tmp_path):
    from stereopatch.data.store import open_episode
    from stereopatch.evaluation.evaluate import evaluate

    s = evaluate("expert", "stack_extract", episodes=3, seed=0, record=str(tmp_path), progress=False)
    assert s["successes"] == 3, s["results"]
    assert s["milestones"]["lift"] == 3 and s["milestone_order"] == ["reach", "grasp", "lift"]
    assert s["complete"] and s["results_file"] is None
    assert [r["index"] for r in s["results"]] == [0, 1, 2]
    ep = open_episode(tmp_path / "eval_000000")
    assert ep.complete and ep.outcome["success"] and len(ep) == s["results"][0]["steps"]
    assert ep.camera is not None
