"""The RQ1 robosuite study specs (studies/rq1_robosuite*.toml): valid, the grid the paper's RQ1 asks
for (StereoPatch and its controls with the ACT head on Lift and PickPlaceCan), 100 evaluation
episodes per cell on seeds never used for training, the training budget and the cost stated."""

from __future__ import annotations

from pathlib import Path

import pytest

from stereopatch.study.spec import SpecError, load_spec, parse_spec

STUDIES = Path(__file__).resolve().parents[2] / "studies"
SPECS = {"robosuite/Lift": STUDIES / "rq1_robosuite.toml", "robosuite/PickPlaceCan": STUDIES / "rq1_robosuite_can.toml"}


@pytest.mark.parametrize("task", sorted(SPECS))
def test_rq1_robosuite_specs_are_the_paper_grid(task):
    st = load_spec(SPECS[task])
    assert {c.task for c in st.cells} == {task}
    assert [c.variant for c in st.cells] == ["stereopatch", "appearance", "patch_mlp", "late_concat"]
    assert {c.head for c in st.cells} == {"act"} and {c.preset for c in st.cells} == {"compact"}
    for c in st.cells:
        assert c.eval["episodes"] == 100 and c.eval["seed"] == 100_000
        # evaluation seeds never overlap the seeds collection may use (100 per demonstration)
        assert c.collect["seed"] + 100 * c.coverage.demos <= c.eval["seed"]
        assert c.train["steps"] == 4000 and c.train["batch_size"] == 32 and c.coverage.demos == 50
    # one set of demonstrations per task, one training per variant
    assert len({c.data_key for c in st.cells}) == 1 and len({c.train_key for c in st.cells}) == 4
    header = SPECS[task].read_text().split("[study]")[0]
    assert "Cost per cell" in header and "4000 steps at batch 32" in header and "100 episodes" in header


def test_the_two_tasks_share_budget_and_protocol():
    lift, can = (load_spec(SPECS[t]).cells for t in ("robosuite/Lift", "robosuite/PickPlaceCan"))
    assert [(c.variant, c.head, c.train, c.eval, c.collect) for c in lift] == \
        [(c.variant, c.head, c.train, c.eval, c.collect) for c in can]
    assert {c.data_key for c in lift}.isdisjoint({c.data_key for c in can})  # the task is in the data key


def test_robosuite_tasks_have_no_seen_heldout_split():
    raw = {"study": {"task": "robosuite/Lift"}, "coverage": [{"demos": 2}], "eval": {"seen": 2, "heldout": 2}}
    with pytest.raises(SpecError, match="robosuite/Lift has no seen/held-out split; give 'episodes'"):
        parse_spec(raw)
    with pytest.raises(SpecError, match="robosuite/Lift has no anchor grid; give 'demos'"):
        parse_spec({"study": {"task": "robosuite/Lift"}, "coverage": [{"anchors": 9, "demos_per_anchor": 2}]})
