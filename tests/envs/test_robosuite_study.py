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


def _lift(**extra):
    return {"study": {"task": "robosuite/Lift", "variants": ["stereopatch"]}, "coverage": [{"demos": 2}],
            "eval": {"episodes": 2}, **extra}


def test_env_table_reaches_the_cells_and_their_data_key():
    plain, fast = parse_spec(_lift()).cells[0], parse_spec(_lift(env={"render_samples": 0})).cells[0]
    assert plain.env == {} and fast.env == {"render_samples": 0}
    # other images are other data: every key moves; without [env] cell.json is what it always was
    assert fast.data_key != plain.data_key and fast.train_key != plain.train_key and fast.key != plain.key
    assert "env" not in plain.to_dict() and fast.to_dict()["env"] == {"render_samples": 0}
    assert fast.data_config()["env"] == {"render_samples": 0} and "env" not in plain.data_config()


def test_specs_without_env_keep_their_bundled_cell_keys():
    bundled = STUDIES.parent / "sample_data" / "studies" / "rq1" / "lift" / "cells"
    assert {c.key for c in load_spec(SPECS["robosuite/Lift"]).cells} == {p.name for p in bundled.iterdir()}


@pytest.mark.parametrize("raw, msg", [
    ({"study": {"task": "pick_place"}, "coverage": [{"anchors": 9, "demos_per_anchor": 2}],
      "env": {"render_samples": 0}}, r"\[env\]: pick_place takes no environment options \(robosuite tasks take render_samples\)"),
    (_lift(env={"antialias": 0}), r"\[env\]: unknown key\(s\) 'antialias'; known: render_samples"),
    (_lift(env={"render_samples": 99}), r"\[env\].render_samples"),
    (_lift(env={"render_samples": "0"}), r"\[env\].render_samples"),
    (_lift(env={"render_samples": -1}), r"\[env\].render_samples"),
])
def test_env_table_refusals_name_the_key(raw, msg):
    with pytest.raises(SpecError, match=msg):
        parse_spec(raw)


def test_render_samples_flags_refuse_builtin_tasks(capsys):
    from stereopatch.envs.collect import collect
    from stereopatch.evaluation.evaluate import eval_cli

    assert eval_cli(policy="expert", task="pick_place", episodes=1, render_samples=0, quiet=True) == 2
    assert "--render-samples applies to robosuite tasks only, not 'pick_place'" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="--render-samples applies to robosuite tasks only"):
        collect(task="stack_extract", episodes=1, render_samples=0)
