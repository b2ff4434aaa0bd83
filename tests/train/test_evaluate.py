import json

import pytest

from stereopatch.evaluate import EpisodeResult, format_rate, markdown_table, summarize, wilson_interval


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
    md = markdown_table(s, "t")
    assert "| all | 1/4 (25.0%) |" in md
    assert format_rate(66, 80) == "66/80 (82.5%)"
    json.dumps(s)


def test_expert_through_the_evaluation_loop_reports_its_success(tmp_path):
    from stereopatch.data.store import open_episode
    from stereopatch.evaluate import evaluate

    s = evaluate("expert", "stack_extract", episodes=3, seed=0, record=str(tmp_path), progress=False)
    assert s["successes"] == 3, s["results"]
    assert s["milestones"]["lift"] == 3
    ep = open_episode(tmp_path / "eval_000000")
    assert ep.complete and ep.outcome["success"] and len(ep) == s["results"][0]["steps"]
    assert ep.camera is not None
