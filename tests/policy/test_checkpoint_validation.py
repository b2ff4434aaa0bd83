"""Damaged or hand-edited checkpoints: ``checkpoint info`` (describe), ``load_policy`` and both CLIs
give the same clear message naming the file, the field and the problem, and describe reports a
problem exactly when load would fail."""

from __future__ import annotations

import json
import shutil

import pytest
from policy_toys import tiny_policy

from stereopatch.checkpoint.store import CheckpointError, describe, load_policy, save_policy
from stereopatch.cli import main as stereopatch_main
from workbench.cli import main as workbench_main


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    root = tmp_path_factory.mktemp("ckpt_validation")
    return {"act": save_policy(tiny_policy("act"), root / "act"), "dp": save_policy(tiny_policy("dp"), root / "dp")}


def _bad(good, tmp_path, edit, file="config.json", head="act", raw=False):
    d = tmp_path / f"bad_{head}"
    shutil.copytree(good[head], d)
    if raw:
        (d / file).write_text(edit((d / file).read_text()))
    else:
        data = json.loads((d / file).read_text())
        edit(data)
        (d / file).write_text(json.dumps(data))
    return d


# (edit of config.json or stats.json, file, the message after "<dir>/<file>: ")
INVALID = {
    "weights_is_a_string": (lambda m: m.update(weights="x"), "config.json",
                            "weights: expected an object, got 'x' (a string)"),
    "encoders_is_a_list": (lambda m: m.update(encoders=[]), "config.json",
                           "encoders: expected an object, got [] (a list)"),
    "d_model_is_a_string": (lambda m: m["policy"]["act"].update(d_model="128"), "config.json",
                            "policy.act.d_model: expected an integer, got '128' (a string)"),
    "unknown_variant": (lambda m: m["policy"]["perception"].update(variant="magic"), "config.json",
                        "policy.perception.variant: 'magic' is not a known name; known: stereopatch, appearance"),
    "fusion_dropout_infinite": (lambda m: m["policy"]["perception"]["fusion"].update(dropout=float("inf")),
                                "config.json", "policy.perception.fusion.dropout: must be finite, got inf"),
    "sha256_not_hex": (lambda m: m["weights"].update(sha256="abc"), "config.json",
                       "weights.sha256: expected 64 lowercase hex digits, got 'abc'"),
    "unknown_ema_mode": (lambda m: m["weights"].update(ema="sometimes"), "config.json",
                         "weights.ema: 'sometimes' is not a known name; known: none, separate, merged"),
    "unknown_encoder_branch": (lambda m: m["encoders"].update(lidar={"kind": "compact_rgb"}), "config.json",
                               "encoders: 'lidar' is not an encoder branch of this 'stereopatch' policy"),
    "encoder_kind_differs": (lambda m: m["encoders"]["rgb"].update(kind="dinov3"), "config.json",
                             "encoders.rgb.kind: 'dinov3', but the policy config's rgb encoder is 'compact_rgb'"),
    "encoder_width_not_an_int": (lambda m: m["encoders"]["depth"].update(out_dim=16.5), "config.json",
                                 "encoders.depth.out_dim: expected an integer, got 16.5"),
    "ema_step_negative": (lambda m: m.update(ema_step=-3), "config.json", "ema_step: must be >= 0, got -3"),
    "n_samples_infinite": (lambda m: m.update(n_samples=float("inf")), "stats.json",
                           "n_samples: expected an integer, got inf"),
    "std_zero": (lambda s: s["action"]["std"].__setitem__(0, 0.0), "stats.json",
                 "action.std[0]: std is 0 but min"),
    "std_negative": (lambda s: s["state"]["std"].__setitem__(1, -0.5), "stats.json",
                     "state.std[1]: a standard deviation must be >= 0, got -0.5"),
    "stats_not_numbers": (lambda s: s["state"].update(mean="0"), "stats.json",
                          "state.mean: expected a list, got '0' (a string)"),
}


@pytest.mark.parametrize("case", sorted(INVALID))
def test_invalid_fields_are_named_by_info_load_and_both_clis(good, tmp_path, case, capsys):
    edit, file, msg = INVALID[case]
    d = _bad(good, tmp_path, edit, file)
    want = f"{d / file}: {msg}"
    for fn in (describe, load_policy):
        with pytest.raises(CheckpointError) as ei:
            fn(d)
        assert str(ei.value).startswith(want), (fn.__name__, str(ei.value))
        assert ei.value.kind == "invalid"
    assert stereopatch_main(["checkpoint", "info", str(d)]) == 1
    assert capsys.readouterr().err.strip().startswith(f"stereopatch checkpoint info: {want}")
    assert stereopatch_main(["checkpoint", "info", str(d), "--json"]) == 1
    assert json.loads(capsys.readouterr().out)["error"].startswith(want)
    assert workbench_main(["profile", "--policy", str(d), "--reps", "1"]) == 2
    assert capsys.readouterr().err.strip().startswith(f"workbench profile: {want}")


def test_infinity_written_as_a_json_literal(good, tmp_path):
    d = _bad(good, tmp_path, lambda t: t.replace('"n_samples": 64', '"n_samples": Infinity'), "stats.json", raw=True)
    with pytest.raises(CheckpointError, match=r"stats\.json: n_samples: expected an integer, got inf$"):
        load_policy(d)


# edits that leave every file valid on its own but make the checkpoint unloadable: describe lists
# the problem (so `checkpoint info` exits 1) and load_policy raises it
INCONSISTENT = {
    "stats_of_the_wrong_width": (
        lambda s: s["state"].update(mean=[0.0] * 7, std=[1.0] * 7, min=[-2.0] * 7, max=[2.0] * 7), "stats.json",
        r"stats\.json: state: statistics of 7 dimensions, but the policy config's state_dim is 3"),
    "d_model_of_another_policy": (
        lambda m: m["policy"]["act"].update(d_model=48), "config.json",
        r"model\.safetensors does not match the model that config\.json describes:\n  shape mismatches"),
    "config_that_cannot_be_built": (
        lambda m: m["policy"].update(n_obs_steps=2), "config.json",
        r"config\.json: the policy it describes cannot be built: ACT conditions on the current observation only"),
}


@pytest.mark.parametrize("case", sorted(INCONSISTENT))
def test_describe_reports_what_load_would_fail_on(good, tmp_path, case, capsys):
    edit, file, pattern = INCONSISTENT[case]
    d = _bad(good, tmp_path, edit, file)
    info = describe(d)
    assert len(info["problems"]) == 1
    with pytest.raises(CheckpointError) as ei:
        load_policy(d)
    assert str(ei.value) == info["problems"][0]
    import re

    assert re.search(pattern, str(ei.value)), str(ei.value)
    assert stereopatch_main(["checkpoint", "info", str(d)]) == 1
    assert "PROBLEM" in capsys.readouterr().out


@pytest.mark.parametrize("head", ["act", "dp"])
def test_valid_checkpoints_have_no_problems(good, head):
    assert describe(good[head])["problems"] == []
    load_policy(good[head])


def test_a_constant_dimension_is_valid(tmp_path):
    import numpy as np

    from stereopatch.core.normalize import NormStats

    p = tiny_policy("act")
    rng = np.random.default_rng(0)
    actions = np.c_[rng.normal(size=(50, 1)), np.full((50, 1), 0.25)]  # a gripper that never moved
    p.set_stats(NormStats.from_arrays(rng.normal(size=(50, 3)), actions))
    d = save_policy(p, tmp_path / "constant")
    stats = json.loads((d / "stats.json").read_text())["action"]
    assert stats["std"][1] == 0.0 and stats["min"][1] == stats["max"][1] == 0.25
    assert describe(d)["problems"] == []
    assert load_policy(d).stats.action.constant == (False, True)


def test_any_command_raising_a_data_error_prints_one_line(good, tmp_path, capsys):
    from stereopatch.core.cliutil import Command, dispatch

    d = _bad(good, tmp_path, lambda m: m.update(weights="x"))
    table = {"describe": Command("stereopatch.checkpoint.store:describe", "describe a checkpoint")}
    assert dispatch("prog", table, "test", ["describe", "--path", str(d)]) == 2
    err = capsys.readouterr().err
    assert err == f"prog describe: {d / 'config.json'}: weights: expected an object, got 'x' (a string)\n"
