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
    ({"task": "juggle"}, "unknown task 'juggle'; known tasks: pick_place, robosuite/Lift, robosuite/NutAssemblySquare, "
                         "robosuite/PickPlaceCan, robosuite/Stack, stack_extract"),
    ({"task": "pick_place", "variants": ["stereopatch", "rgb_only"]}, "unknown variant 'rgb_only'; known variants:"),
    ({"task": "pick_place", "heads": ["mlp"]}, "unknown head 'mlp'"),
    ({"task": "pick_place", "preset": "huge"}, "unknown preset 'huge'"),
    ({"task": "pick_place", "colour": 3}, "[study]: unknown key(s) 'colour'"),
    ({"task": ["pick_place"]}, "unknown task ['pick_place']; known tasks:"),
    ({"task": "pick_place", "preset": {"a": 1}}, "unknown preset {'a': 1}"),
    ({"task": "pick_place", "variants": [["stereopatch"]]}, "unknown variant ['stereopatch']"),
    ({"task": "pick_place", "name": ""}, "[study].name: expected a non-empty string, got ''"),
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


NAN = float("nan")


@pytest.mark.parametrize("train, needle", [
    ({"steps": -5}, "[train].steps: must be >= 1, got -5"),
    ({"steps": 0}, "[train].steps: must be >= 1, got 0"),
    ({"steps": 2.5}, "[train].steps: expected an integer, got 2.5"),
    ({"batch_size": 0}, "[train].batch_size: must be >= 1, got 0"),
    ({"lr": "fast"}, "[train].lr: expected a number, got 'fast' (a string)"),
    ({"lr": NAN}, "[train].lr: must be finite, got nan"),
    ({"lr": 0}, "[train].lr: must be > 0, got 0.0"),
    ({"val_fraction": 1.0}, "[train].val_fraction: must be < 1.0, got 1.0"),
    ({"state_dropout": -0.1}, "[train].state_dropout: must be >= 0.0, got -0.1"),
    ({"ckpt_every": 0}, "[train].ckpt_every: must be >= 1, got 0"),
    ({"threads": 0}, "[train].threads: must be >= 1, got 0"),
    ({"cache": 1}, "[train].cache: expected true or false, got 1"),
    ({"device": "tpu"}, "[train].device: 'tpu' is not a device; known: auto, cpu, cuda, cuda:N, mps"),
    ({"dp_obs_encoder": "pixels"}, "[train].dp_obs_encoder: 'pixels' is not a known name; known: token_code,"),
    ({"grid": [10]}, "[train].grid: expected 2 values, got 1"),
    ({"grid": [0, 20]}, "[train].grid: (0, 20) does not fit the patch_mlp-act policy: PerceptionConfig.grid[0]: "
                        "must be >= 1, got 0"),
    ({"act_d_model": 0}, "[train].act_d_model: 0 does not fit the patch_mlp-act policy: ACTConfig.d_model: must be"),
    ({"chunk": 0}, "[train].chunk: 0 does not fit the patch_mlp-act policy: PolicyConfig.chunk: must be >= 1, got 0"),
    ({"fusion_width": 30}, "[train].fusion_width: 30 does not fit the stereopatch-act policy"),
    ({"n_obs_steps": 2}, "[train].n_obs_steps: 2 does not fit the patch_mlp-act policy: --n-obs-steps: ACT conditions"),
    ({"config": "/nonexistent/config.json"}, "[train].config: config file '/nonexistent/config.json' not found"),
    ({"stepz": 3}, "[train]: unknown key(s) 'stepz'"),
])
def test_bad_train_values_name_the_file_and_key(train, needle):
    msg = err_from("spec.toml", base(train={"steps": 10, **train}))
    assert msg.startswith("spec.toml: ") and needle in msg and "\n" not in msg, msg


def test_train_options_are_checked_together_not_one_by_one():
    # d_model 96 with 3 heads is valid although 3 heads alone (d_model 128) would not be
    ok = parse_spec(base(train={"steps": 10, "act_d_model": 96, "act_nheads": 3}))
    assert ok.cells[0].train == {"steps": 10, "act_d_model": 96, "act_nheads": 3}
    msg = err(base(train={"steps": 10, "act_d_model": 100, "act_nheads": 8}))
    assert "[train]: act_d_model, act_nheads do not fit together for patch_mlp-act" in msg
    assert "100 is not divisible by nheads=8" in msg


def test_validation_keeps_the_values_as_written():
    """Checking converts nothing: the content hashes (folder names) of existing studies stay."""
    a = parse_spec(base(train={"steps": 10, "lr": 1, "grid": [10, 20]})).cells[0]
    assert a.train == {"steps": 10, "lr": 1, "grid": [10, 20]}
    assert a.train_key == parse_spec(base(train={"steps": 10, "lr": 1, "grid": [10, 20]})).cells[0].train_key


@pytest.mark.parametrize("section, value, needle", [
    ("eval", {"seen": 2, "heldout": 2, "seed": -1000}, "[eval].seed: expected an integer >= 0, got -1000"),
    ("eval", {"seen": 2, "heldout": 2, "seed": NAN}, "[eval].seed: expected an integer >= 0, got nan"),
    ("eval", {"seen": 2, "heldout": 2, "seed": "abc"}, "[eval].seed: expected an integer >= 0, got 'abc'"),
    ("eval", {"seen": 2, "heldout": 2, "seed": 2**31 - 2}, "[eval].seed: seeds 2147483646..2147483649 go past"),
    ("eval", {"seen": 2, "heldout": 2, "chunk": 0}, "[eval].chunk: expected an integer >= 1, got 0"),
    ("collect", {"seed": -1}, "[collect].seed: expected an integer >= 0, got -1"),
    ("collect", {"noise": -1.0}, "[collect].noise: must be >= 0.0, got -1.0"),
    ("collect", {"depth": "lidar"}, "[collect].depth: expected one of rendered, sgbm, onnx:PATH, got 'lidar'"),
    ("resources", {"train_cpus": 0}, "[resources].train_cpus: expected an integer >= 1, got 0"),
    ("resources", {"train_cpus": 1.5}, "[resources].train_cpus: expected an integer >= 1, got 1.5"),
    ("resources", {"eval_cpus": 0}, "[resources].eval_cpus: must be > 0, got 0"),
    ("resources", {"collect_cpus": "many"}, "[resources].collect_cpus: expected a number, got 'many' (a string)"),
    ("resources", {"train_gpus": True}, "train_gpus must be 'auto', 0 or 1, got True"),
    ("retries", {"max": -1}, "[retries].max: expected an integer >= 0, got -1"),
    ("train", [1, 2], "[train]: expected a table, got [1, 2]"),
])
def test_bad_values_of_the_other_tables(section, value, needle):
    msg = err_from("spec.toml", base(**{section: value}))
    assert msg.startswith("spec.toml: ") and needle in msg, msg


def test_study_seeds_are_checked():
    assert "[study].seeds: expected an integer >= 0, got -1" in err(base(study={"task": "pick_place", "seeds": [-1]}))


def test_resources_beyond_what_the_machine_or_cluster_has_are_refused():
    from stereopatch.study.spec import check_resources

    st = parse_spec(base(resources={"train_cpus": 1000}), "big.toml")
    with pytest.raises(SpecError) as e:
        check_resources(st, 16, 0, "the Ray cluster at 10.0.0.1:6379")
    assert str(e.value) == ("big.toml: [resources].train_cpus = 1000 but the Ray cluster at 10.0.0.1:6379 has 16 "
                            "CPU(s); a task asking for more would wait forever: lower it or add CPUs")
    check_resources(st, 1000, 0)  # exactly enough
    ev = parse_spec(base(resources={"eval_cpus": 2.5}), "e.toml")
    with pytest.raises(SpecError, match=r"\[resources\].eval_cpus = 2.5 but this machine has 2 CPU"):
        check_resources(ev, 2)
    gpu = parse_spec(base(resources={"train_gpus": 1}), "g.toml")
    with pytest.raises(SpecError, match="train_gpus = 1 but the embedded Ray instance has no GPU"):
        check_resources(gpu, 8, 0, "the embedded Ray instance")
    check_resources(gpu, 8, 1)
    check_resources(parse_spec(base(resources={"train_gpus": "auto"})), 8, 0)  # auto: none needed


def test_run_refuses_too_many_cpus_before_writing_anything(tmp_path):
    import os

    from stereopatch.study.runner import run_study

    st = parse_spec(base(resources={"train_cpus": 1000}), "big.toml")
    out = tmp_path / "out"
    with pytest.raises(SpecError, match=f"train_cpus = 1000 but this machine has {os.cpu_count()} CPU"):
        run_study(st, out, progress=False)
    with pytest.raises(SpecError, match="train_cpus = 1000 but --num-cpus has 4 CPU"):
        run_study(st, out, num_cpus=4, progress=False)
    assert not (out / "study.json").exists() and not (out / "cells").exists()


def test_the_cli_reports_a_bad_spec_in_one_line(tmp_path, capsys):
    from stereopatch.study.cli import run

    spec = tmp_path / "s.toml"
    spec.write_text('[study]\ntask = "pick_place"\n[[coverage]]\nanchors = 9\ndemos_per_anchor = 1\n'
                    '[train]\nsteps = -5\n[eval]\nseen = 2\nheldout = 2\n')
    assert run(str(spec), str(tmp_path / "out"), quiet=True) == 2
    e = capsys.readouterr().err
    assert e == f"study run: {spec}: [train].steps: must be >= 1, got -5\n"
    assert not (tmp_path / "out").exists()


def err_from(source, raw) -> str:
    with pytest.raises(SpecError) as e:
        parse_spec(raw, source)
    return str(e.value)


@pytest.mark.slow
def test_run_checks_the_connected_ray_instance_and_stops_it(tmp_path, monkeypatch):
    """The check against what Ray reports (a cluster's resources are known only once connected):
    a GPU asked for on an instance without one is refused, and the instance is stopped."""
    pytest.importorskip("ray")
    import ray

    from stereopatch.study.runner import run_study

    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")  # the embedded instance sees no GPU on any machine
    st = parse_spec(base(resources={"train_gpus": 1}), "gpu.toml")
    with pytest.raises(SpecError, match=r"^gpu.toml: \[resources\].train_gpus = 1 but the embedded Ray instance "
                                        "has no GPU; use 'auto'"):
        run_study(st, tmp_path / "out", num_cpus=1, progress=False)
    assert not ray.is_initialized()
    assert not list((tmp_path / "out" / "cells").glob("*/state.json"))  # no stage was started


def test_the_seed_and_pretrained_studies_share_rq2s_episodes():
    """The seeds study reuses RQ2's seed-0 cells (same keys) and the pretrained study its data and
    evaluation episodes: a cell only differs in what the study varies."""
    from pathlib import Path

    studies = Path(__file__).resolve().parents[2] / "studies"
    rq2 = load_spec(studies / "rq2_pick_place.toml")
    seeds = load_spec(studies / "rq2_seeds.toml")
    pre = load_spec(studies / "rq2_pretrained.toml")
    rq2_keys = {c.key for c in rq2.cells}
    assert {c.seed for c in seeds.cells} == {0, 1, 2}
    assert {c.key for c in seeds.cells if c.seed == 0} <= rq2_keys
    assert not {c.key for c in seeds.cells if c.seed != 0} & rq2_keys
    r95 = next(c for c in rq2.cells if c.coverage.label == "9x5")
    for c in pre.cells:
        assert c.preset == "pretrained" and c.eval == r95.eval and c.collect == r95.collect
        assert c.coverage.to_dict() == r95.coverage.to_dict()


def test_the_pretrained_seeds_spec_repeats_the_deciding_pretrained_cells_with_new_seeds():
    from pathlib import Path

    studies = Path(__file__).resolve().parents[2] / "studies"
    pre = load_spec(studies / "rq2_pretrained.toml")
    seeds = load_spec(studies / "rq2_pretrained_seeds.toml")
    assert {(c.variant, c.seed) for c in seeds.cells} == {(v, s) for v in ("stereopatch", "patch_mlp", "appearance") for s in (0, 1, 2)}
    pre_keys = {c.key for c in pre.cells}
    assert {c.key for c in seeds.cells if c.seed == 0} <= pre_keys  # seed 0 is the grid's own cells
    assert not {c.key for c in seeds.cells if c.seed != 0} & pre_keys
