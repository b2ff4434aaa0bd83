"""The campaign results file: round trip, torn lines, refusals (exists, other campaign, in use),
older files (summary JSON, old split names)."""

import json

import pytest

from stereopatch.evaluation.report import campaign_summary
from stereopatch.evaluation.results import EpisodeResult, ResultsFileError, ResultsWriter, read_results

CAMPAIGN = {"policy": "expert", "policy_id": "expert", "task": "pick_place", "seed": 7, "episodes": 3,
            "env": {}, "schedule": "s", "milestone_order": ["reach", "grasp", "lift", "place"]}


def _ep(i, success=True, split="seen", kind="seen"):
    return EpisodeResult(i, 7 + i, success, {"reach": True, "grasp": success, "lift": success, "place": success},
                         None if success else "empty", 50 + i, split=split, wall_s=0.5, kind=kind)


def test_round_trip_and_episode_order(tmp_path):
    p = tmp_path / "r.jsonl"
    with ResultsWriter(p, CAMPAIGN) as w:
        for i in (2, 0):  # finish order is not index order
            w.append(_ep(i))
        with pytest.raises(ResultsFileError, match="episode 2 is already in"):
            w.append(_ep(2))
    lines = p.read_text().splitlines()
    assert len(lines) == 3 and json.loads(lines[0])["campaign"] == CAMPAIGN
    res = read_results(p)
    assert [r.index for r in res.episodes] == [0, 2] and res.missing == [1] and not res.torn
    assert res.episodes[1] == _ep(2)
    s = campaign_summary(res)
    assert not s["complete"] and s["missing"] == [1] and s["episodes"] == 2 and s["episodes_planned"] == 3


def test_existing_file_is_refused_without_resume_and_resumed_with_it(tmp_path):
    p = tmp_path / "r.jsonl"
    with ResultsWriter(p, CAMPAIGN) as w:
        w.append(_ep(0))
    before = p.read_bytes()
    with pytest.raises(ResultsFileError, match=r"already exists \(1 episode\(s\) recorded\); pass --resume"):
        ResultsWriter(p, CAMPAIGN)
    assert p.read_bytes() == before
    with ResultsWriter(p, CAMPAIGN, resume=True) as w:
        assert set(w.done) == {0}
        w.append(_ep(1))
    assert p.read_bytes().startswith(before)
    assert [r.index for r in read_results(p).episodes] == [0, 1]


@pytest.mark.parametrize("key,value", [("task", "stack_extract"), ("seed", 8), ("episodes", 4),
                                       ("policy_id", "sha256:abc"), ("env", {"max_steps": 10})])
def test_resume_refuses_another_campaign(tmp_path, key, value):
    p = tmp_path / "r.jsonl"
    ResultsWriter(p, CAMPAIGN).close()
    with pytest.raises(ResultsFileError, match=f"belongs to another campaign.*{key}: the file has"):
        ResultsWriter(p, {**CAMPAIGN, key: value}, resume=True)
    # the policy's folder may move: only its id counts
    ResultsWriter(p, {**CAMPAIGN, "policy": "/elsewhere/expert"}, resume=True).close()


def test_a_file_being_written_is_refused(tmp_path):
    p = tmp_path / "r.jsonl"
    with ResultsWriter(p, CAMPAIGN):
        with pytest.raises(ResultsFileError, match="being written by another campaign"):
            ResultsWriter(p, CAMPAIGN, resume=True)


def test_torn_last_line_is_ignored_and_cut_on_resume(tmp_path):
    p = tmp_path / "r.jsonl"
    with ResultsWriter(p, CAMPAIGN) as w:
        w.append(_ep(0))
    good = p.read_bytes()
    with open(p, "ab") as f:
        f.write(_ep(1).to_line().encode()[:40])  # a write cut short
    res = read_results(p)
    assert res.torn and [r.index for r in res.episodes] == [0]
    with ResultsWriter(p, CAMPAIGN, resume=True) as w:
        assert set(w.done) == {0}
        assert p.read_bytes() == good
        w.append(_ep(1))
    res = read_results(p)
    assert not res.torn and [r.index for r in res.episodes] == [0, 1]


def test_damage_in_the_middle_names_the_line(tmp_path):
    p = tmp_path / "r.jsonl"
    with ResultsWriter(p, CAMPAIGN) as w:
        w.append(_ep(0))
        w.append(_ep(1))
    lines = p.read_text().splitlines()
    lines[1] = lines[1][:20]
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(ResultsFileError, match=r"r.jsonl:2: not a JSON line"):
        read_results(p)
    (tmp_path / "x.jsonl").write_text('{"a": 1}\n')
    with pytest.raises(ResultsFileError, match="is not an evaluation results file"):
        read_results(tmp_path / "x.jsonl")
    with pytest.raises(ResultsFileError, match="does not exist"):
        read_results(tmp_path / "nope.jsonl")


def test_older_split_names_and_summary_json_are_read(tmp_path):
    """Files written before the one split vocabulary: ``held_out`` reads as ``heldout``, the
    position kind comes from the stored task state."""
    old = {"policy": "/x/pol", "task": "pick_place", "seed": 10, "episodes": 2, "successes": 1,
           "results": [
               {"index": 0, "seed": 10, "success": True, "milestones": {"reach": True, "grasp": True},
                "failure": None, "steps": 40, "split": "seen", "wall_s": 1.0, "extras": {"position_kind": "seen"}},
               {"index": 1, "seed": 11, "success": False, "milestones": {"reach": False, "grasp": True},
                "failure": "empty", "steps": 150, "split": "held_out", "wall_s": 1.0,
                "extras": {"position_kind": "between"}}]}
    p = tmp_path / "eval.json"
    p.write_text(json.dumps(old, indent=2))
    res = read_results(p)
    assert res.legacy and [(r.split, r.kind) for r in res.episodes] == [("seen", "seen"), ("heldout", "between")]
    s = campaign_summary(res)
    assert s["complete"] and list(s["splits"]) == ["seen", "heldout"]
    assert s["milestones"] == {"reach": 1, "grasp": 1} and s["milestones_raw"] == {"reach": 1, "grasp": 2}
    with pytest.raises(ResultsFileError, match="is a summary, not a results file"):
        ResultsWriter(p, CAMPAIGN, resume=True)
    # an old results line with the old spelling
    q = tmp_path / "r.jsonl"
    ResultsWriter(q, CAMPAIGN).close()
    with open(q, "a") as f:
        f.write(json.dumps({"type": "episode", **old["results"][1]}) + "\n")
    assert read_results(q).episodes[0].split == "heldout"


def test_values_json_cannot_hold_are_stored_safely(tmp_path):
    import math

    import numpy as np

    p = tmp_path / "r.jsonl"
    r = _ep(0)
    r.extras = {"lift_m": np.array([0.01, float("nan")]), "n": np.int64(3)}
    with ResultsWriter(p, {**CAMPAIGN, "env": {"image_size": (160, 320)}}) as w:
        w.append(r)
    back = read_results(p)
    assert back.episodes[0].extras == {"lift_m": [0.01, None], "n": 3}
    assert back.campaign["env"] == {"image_size": [160, 320]} and not math.isnan(back.episodes[0].wall_s)
