"""Study specs: validation errors that name the problem, expansion into cells, content-hash keys."""

import pytest

from stereopatch.study.spec import ANCHOR_ORDER, SpecError, load_spec, parse_spec


def base(**over):
    raw = {"study": {"name": "t", "task": "pick_place", "variants": ["patch_mlp", "stereopatch"], "seeds": [0, 1]},
           "coverage": [{"anchors": 9, "demos_per_anchor": 2}, {"anchors": 4, "demos_per_anchor": 1}],
           "train": {"steps": 10}, "eval": {"seen": 2, "heldout": 2}}
    for k, v in over.items():
        raw[k] = v
    return raw


def err(raw) -> str:
    with pytest.raises(SpecError) as e:
        parse_spec(raw)
    return str(e.value)


def test_expands_the_grid_in_order_with_distinct_keys():
    st = parse_spec(base())
    assert len(st.cells) == 2 * 2 * 2
    names = [c.name for c in st.cells]
    assert names[:2] == ["patch_mlp-act-9x2-s0", "stereopatch-act-9x2-s0"]
    assert len({c.key for c in st.cells}) == 8
    # the demonstrations are shared by every cell of one coverage level, trainings are not
    assert len({c.data_key for c in st.cells}) == 2
    assert len({c.train_key for c in st.cells}) == 8
    four = [c for c in st.cells if c.coverage.label == "4x1"][0]
    assert four.coverage.anchors == tuple(sorted(ANCHOR_ORDER[:4])) == (0, 2, 6, 8)  # the corners
    assert four.coverage.demos == 4


def test_keys_are_content_hashes_eval_changes_keep_the_training():
    a = parse_spec(base()).cells[0]
    b = parse_spec(base(eval={"seen": 4, "heldout": 4})).cells[0]
    c = parse_spec(base(train={"steps": 20})).cells[0]
    assert parse_spec(base()).cells[0].key == a.key  # stable
    assert b.train_key == a.train_key and b.key != a.key
    assert c.train_key != a.train_key and c.data_key == a.data_key


@pytest.mark.parametrize("study, needle", [
    ({"name": "t"}, "missing 'task'"),
    ({"task": "juggle"}, "unknown task 'juggle'; known tasks: pick_place, stack_extract"),
    ({"task": "pick_place", "variants": ["stereopatch", "rgb_only"]}, "unknown variant 'rgb_only'; known variants:"),
    ({"task": "pick_place", "heads": ["mlp"]}, "unknown head 'mlp'"),
    ({"task": "pick_place", "preset": "huge"}, "unknown preset 'huge'"),
    ({"task": "pick_place", "colour": 3}, "[study]: unknown key(s) 'colour'"),
])
def test_study_table_errors(study, needle):
    assert needle in err(base(study=study))


@pytest.mark.parametrize("cov, needle", [
    ([{"anchors": 10, "demos_per_anchor": 2}], "anchors must be 1..9"),
    ([{"anchors": 0, "demos_per_anchor": 2}], "coverage[0].anchors: expected an integer >= 1, got 0"),
    ([{"anchors": 9, "demos_per_anchor": 0}], "coverage[0].demos_per_anchor: expected an integer >= 1, got 0"),
    ([{"anchors": [0, 0], "demos_per_anchor": 1}], "anchors must be distinct indices in 0..8"),
    ([{"anchors": [3, 12], "demos_per_anchor": 1}], "anchors must be distinct indices in 0..8"),
    ([{"demos_per_anchor": 2}], "needs 'anchors'"),
    ([{"anchors": 9, "demos_per_anchor": 2, "demos": 5}], "unknown key(s) 'demos'"),
    ([{"anchors": 9, "demos_per_anchor": "two"}], "expected an integer >= 1, got 'two'"),
])
def test_bad_coverage(cov, needle):
    assert needle in err(base(coverage=cov))


def test_missing_coverage_and_tasks_without_anchors():
    raw = base()
    del raw["coverage"]
    assert "missing [[coverage]]" in err(raw)
    se = base(study={"task": "stack_extract"}, coverage=[{"anchors": 9, "demos_per_anchor": 2}],
              eval={"episodes": 4})
    assert "stack_extract has no anchor grid; give 'demos'" in err(se)
    ok = parse_spec(base(study={"task": "stack_extract"}, coverage=[{"demos": 3}], eval={"episodes": 4}))
    assert ok.cells[0].coverage.label == "3" and ok.cells[0].eval["episodes"] == 4
    assert "no seen/held-out split" in err(base(study={"task": "stack_extract"}, coverage=[{"demos": 3}]))


def test_eval_and_train_errors():
    assert "give 'seen' and 'heldout', not 'episodes'" in err(base(eval={"episodes": 10}))
    assert "'seen' must equal 'heldout'" in err(base(eval={"seen": 4, "heldout": 2}))
    assert "overlaps the collection seeds" in err(base(eval={"seen": 2, "heldout": 2, "seed": 5}))
    assert "[train]: unknown key(s) 'stepz'" in err(base(train={"stepz": 3}))
    assert "[train]: unknown key(s) 'variant'" in err(base(train={"variant": "x"}))  # set by the grid
    assert "train_gpus must be 'auto', 0 or 1" in err(base(resources={"train_gpus": 2}))
    assert "unknown key(s) 'extra'" in err(base(extra={}))


def test_load_spec_file_errors(tmp_path):
    with pytest.raises(SpecError, match="not found"):
        load_spec(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[study\n")
    with pytest.raises(SpecError, match="not valid TOML"):
        load_spec(bad)
    empty = tmp_path / "empty.toml"
    empty.write_text("")
    with pytest.raises(SpecError, match="missing the \\[study\\] table"):
        load_spec(empty)


def test_the_shipped_rq2_spec_is_valid():
    from pathlib import Path

    st = load_spec(Path(__file__).resolve().parents[2] / "studies" / "rq2_pick_place.toml")
    assert {c.variant for c in st.cells} == {"appearance", "geometry", "late_concat", "patch_mlp", "stereopatch"}
    assert all(c.eval["seen"] >= 40 and c.eval["heldout"] >= 40 for c in st.cells)
    assert {c.coverage.demos_per_anchor for c in st.cells} >= {2}


def test_the_shipped_specs_parse():
    import tomllib
    from pathlib import Path

    specs = sorted((Path(__file__).resolve().parents[2] / "studies").glob("*.toml"))
    assert len(specs) >= 2
    for f in specs:
        spec = parse_spec(tomllib.loads(f.read_text()))
        assert spec.cells, f.name
    lp = parse_spec(tomllib.loads((specs[0].parent / "rq2_local_prior.toml").read_text()))
    assert [(c.variant, c.train["fusion_bias_slope"]) for c in lp.cells] == [("stereopatch", 1.0)]
