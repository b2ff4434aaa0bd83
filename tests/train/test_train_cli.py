"""``stereopatch train``'s command line is generated from the config tree: every flag is a config
field or a documented command option, presets are bases that flags override, the old flags resolve
to exactly what the new ones do, and ``stereopatch presets`` prints the same tree. Nothing trains
here: the command line is resolved into its configs only."""

from __future__ import annotations

import dataclasses
import inspect
import json
import re
import typing

import pytest

from stereopatch.core.config import PRESETS, PerceptionConfig, PolicyConfig, TrainConfig, get_preset, train_preset
from stereopatch.core.validation import DataError
from stereopatch.training.cli import (COMMAND_OPTIONS, OLD_FLAGS, resolve_args, resolve_cli_config,
                                      resolve_keywords, rewrite_old_flags, train_cli)

BASE = ["--data", "eps", "--out", "run"]


def _help(capsys, *argv: str) -> str:
    from stereopatch.cli import main

    with pytest.raises(SystemExit) as ei:
        main(["train", *argv, "--help"])
    assert ei.value.code == 0
    return capsys.readouterr().out


def _help_flags(text: str) -> set[str]:
    """The flags of the option lines of a tyro help (not the flags its description mentions)."""
    return {f for entry in _help_entries(text) for f in entry.split(", ")}


def _leaf_flags(cls: type, prefix: str = "") -> set[str]:
    """Every leaf field of a config tree as the flag it must have; the perception's fields sit at the
    policy's level, booleans have their --no- twin."""
    out: set[str] = set()
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            out |= _leaf_flags(tp, prefix if tp is PerceptionConfig else f"{prefix}{f.name}.")
        else:
            name = f.name.replace("_", "-")
            out.add(f"--{prefix}{name}")
            if tp is bool:
                out.add(f"--{prefix}no-{name}")
    return out


def test_every_flag_is_a_config_field_or_a_documented_command_option(capsys):
    text = _help(capsys)
    options: set[str] = {"-h", "--help"}
    for n in COMMAND_OPTIONS:
        options.add("--" + n.replace("_", "-"))
    for n in ("resume", "quiet", "compile"):  # the boolean command options' --no- twins
        options.add(f"--no-{n}")
    fields = _leaf_flags(PolicyConfig) | _leaf_flags(TrainConfig, "train.")
    assert _help_flags(text) == fields | options
    assert not fields & options
    # each command option says what it does (words beyond tyro's type and default)
    entries = {k.split(", ")[0]: v for k, v in _help_entries(text).items()}
    for n in COMMAND_OPTIONS:
        words = re.sub(r"\((default|required)[^)]*\)", "", entries["--" + n.replace("_", "-")]).split()
        assert len(words) >= 3, (n, words)


def _help_entries(text: str) -> dict[str, str]:
    """The option lines of a tyro help (boxed on a terminal, plain when captured): ``"--a, --no-a"``
    -> the help text of the line and its continuation lines (not the flags the description names)."""
    out: dict[str, str] = {}
    cur = None
    for line in text.splitlines():
        line = line.strip("│").rstrip("│ ")
        m = re.match(r"^ {1,2}((?:-h, )?--[a-z][^ ,]*(?:, --[a-z][^ ,]*)*)(?: [^ ]+)?(.*)$", line)
        if m:
            cur = m.group(1)
            out[cur] = m.group(2).strip()
        elif cur and line.startswith(" " * 10):
            out[cur] += " " + line.strip()
        else:
            cur = None
    return out


def test_every_other_stereopatch_command_documents_each_of_its_options():
    from stereopatch.cli import COMMANDS
    from stereopatch.core.cliutil import _load

    def walk(table, prefix=""):
        for k, v in table.items():
            yield from walk(v, f"{prefix}{k} ") if isinstance(v, dict) else [(prefix + k, v)]

    checked = 0
    for name, cmd in walk(COMMANDS):
        if cmd.raw:
            assert name == "train"  # generated from the config tree (the test above)
            continue
        fn = _load(cmd.target)
        doc = (inspect.getdoc(fn) or "").split("Args:", 1)
        documented = set(re.findall(r"^ {4}(\w+)(?: \([^)]*\))?:", doc[1], re.M)) if len(doc) == 2 else set()
        missing = set(inspect.signature(fn).parameters) - documented
        assert not missing, f"stereopatch {name}: options without a line in its docstring's Args: {sorted(missing)}"
        checked += 1
    assert checked >= 12


def test_help_names_the_old_flags_and_shows_the_base_defaults(capsys):
    text = _help(capsys)
    assert "Old flags still work until the next release" in text
    for old, new in OLD_FLAGS.items():
        assert f"--{old.replace('_', '-')} = " + " + ".join("--" + n.replace("_", "-") for n in new) in text
    assert re.search(r"--train\.steps INT.*?\(default: 10000\)", text, re.S)
    paper = _help(capsys, "--preset", "paper", "--head", "dp")
    assert re.search(r"--train\.steps INT.*?\(default: 80000\)", paper, re.S)
    assert re.search(r"--act\.dec-layers INT.*?\(default: 7\)", paper, re.S)
    assert re.search(r"--n-obs-steps INT.*?\(default: 2\)", paper, re.S)


@pytest.mark.parametrize("preset", sorted(PRESETS))
@pytest.mark.parametrize("head", ["act", "dp"])
def test_with_no_flags_the_tree_is_the_preset_and_its_recipe(preset, head):
    r = resolve_args([*BASE, "--preset", preset, "--head", head])
    assert r.policy == dataclasses.replace(get_preset(preset, head=head), name=f"stereopatch_{head}")  # <variant>_<head>
    assert r.train == train_preset(preset)
    assert r.options == {"data": ["eps"], "out": "run", "preset": preset, "config": None, "resume": False,
                         "cache_dir": None, "threads": None, "quiet": False, "device": "auto", "compile": False}
    assert train_preset("paper").steps == 80_000 and train_preset("compact") == TrainConfig()


def test_flags_override_one_field_of_the_preset():
    r = resolve_args([*BASE, "--preset", "paper", "--act.d-model", "64", "--fusion.width", "32", "--train.steps", "5"])
    paper = get_preset("paper", head="act")
    assert r.policy.act == dataclasses.replace(paper.act, d_model=64)  # the paper's 7 decoder layers stay
    assert r.policy.perception == dataclasses.replace(
        paper.perception, fusion=dataclasses.replace(paper.perception.fusion, width=32))
    assert r.train == dataclasses.replace(train_preset("paper"), steps=5)
    # the name follows the variant unless given; a chunk caps the executed actions unless they are given
    r = resolve_args([*BASE, "--variant", "geometry", "--chunk", "3"])
    assert (r.policy.name, r.policy.chunk, r.policy.n_action_steps) == ("geometry_act", 3, 3)
    r = resolve_args([*BASE, "--name", "mine", "--chunk", "8", "--n-action-steps", "8"])
    assert (r.policy.name, r.policy.chunk, r.policy.n_action_steps) == ("mine", 8, 8)


OLD_AND_NEW = [
    (["--steps", "7", "--batch-size", "4", "--lr", "0.001", "--seed", "3", "--val-fraction", "0",
      "--ckpt-every", "9", "--val-every", "8", "--log-every", "1", "--state-noise", "0.01", "--state-dropout", "0.2",
      "--no-cache"],
     ["--train.steps", "7", "--train.batch-size", "4", "--train.lr", "0.001", "--train.seed", "3",
      "--train.val-fraction", "0", "--train.ckpt-every", "9", "--train.val-every", "8", "--train.log-every", "1",
      "--train.state-noise", "0.01", "--train.state-dropout", "0.2", "--train.no-use-cache"]),
    (["--head", "dp", "--dp-down-dims", "32", "64", "--dp-step-embed-dim", "32", "--dp-obs-encoder", "spatial_softmax",
      "--dp-keypoints", "8", "--dp-inference-steps", "3", "--dp-clip-sample", "False", "--token-pool", "1",
      "--n-obs-steps", "2"],
     ["--head", "dp", "--dp.down-dims", "32", "64", "--dp.step-embed-dim", "32", "--dp.obs-encoder", "spatial_softmax",
      "--dp.keypoints", "8", "--dp.inference-steps", "3", "--dp.no-clip-sample", "--act.token-pool", "1",
      "--dp.token-pool", "1", "--n-obs-steps", "2"]),
    (["--act-d-model", "64", "--act-nheads", "2", "--act-enc-layers", "1", "--act-dec-layers", "3", "--act-ffn-dim",
      "128", "--fusion-width", "32", "--fusion-bias-slope", "0.5", "--dinov3", "/w/dinov3", "--defm=/w/defm.pth",
      "--grid", "5", "10", "--chunk", "4"],
     ["--act.d-model", "64", "--act.nheads", "2", "--act.enc-layers", "1", "--act.dec-layers", "3", "--act.ffn-dim",
      "128", "--fusion.width", "32", "--fusion.bias-init-slope", "0.5", "--rgb.path", "/w/dinov3",
      "--depth.path=/w/defm.pth", "--grid", "5", "10", "--chunk", "4"]),
    (["--act_d_model", "64", "--token-pool=1", "--steps=2", "--cache"],
     ["--act.d-model", "64", "--act.token-pool", "1", "--dp.token-pool", "1", "--train.steps=2", "--train.use-cache"]),
]


@pytest.mark.parametrize("old,new", OLD_AND_NEW, ids=["train", "dp", "act+fusion", "spellings"])
def test_old_flags_resolve_to_the_identical_configs(old, new):
    a, b = resolve_args([*BASE, *old]), resolve_args([*BASE, *new])
    assert a == b
    assert a.policy != get_preset("compact", head=a.policy.head) or a.train != TrainConfig()  # they did change it


def test_every_old_flag_changes_what_its_new_flag_names():
    a = resolve_args([*BASE, "--head", "dp", "--act-d-model", "96", "--dp-keypoints", "7", "--steps", "11",
                      "--fusion-bias-slope", "0.25", "--token-pool", "1", "--no-cache"])
    assert (a.policy.act.d_model, a.policy.dp.keypoints, a.train.steps) == (96, 7, 11)
    assert a.policy.perception.fusion.bias_init_slope == 0.25 and not a.train.use_cache
    assert (a.policy.act.token_pool, a.policy.dp.token_pool) == (1, 1)
    assert rewrite_old_flags(["--data", "a", "--steps", "3", "--token-pool", "2"]) == \
        ["--data", "a", "--train.steps", "3", "--act.token-pool", "2", "--dp.token-pool", "2"]
    assert rewrite_old_flags(["--dp-clip-sample", "None", "--x.y", "1"]) == ["--x.y", "1"]  # None kept the base


def test_the_keyword_form_resolves_as_the_command_line():
    """train_cli's keywords (what a study's [train] table holds) give the same configs as the flags."""
    for old, _ in OLD_AND_NEW[:3]:
        flags = resolve_args([*BASE, *old])
        kw: dict[str, typing.Any] = {}
        i = 0
        while i < len(old):
            key, _, val = old[i][2:].partition("=")
            key, i, vals = key.replace("-", "_"), i + 1, [val] if val else []
            while i < len(old) and not old[i].startswith("--"):
                vals.append(old[i])
                i += 1
            if key == "no_cache":
                kw["cache"] = False
                continue
            hint = typing.get_type_hints(train_cli)[key]
            base = [a for a in typing.get_args(hint) if a is not type(None)][0]
            conv = {int: int, float: float, bool: lambda s: s == "True"}.get(base, str)
            if typing.get_origin(base) is tuple:
                kw[key] = [int(v) for v in vals]
            else:
                kw[key] = conv(vals[0])
        assert resolve_keywords(["eps"], "run", **kw) == flags, old
    with pytest.raises(TypeError, match="unknown train option"):
        resolve_keywords(["eps"], "run", act_d_modle=3)


def test_the_study_sees_every_keyword_with_its_config_type():
    from stereopatch.study.spec import train_options

    opts = train_options()
    assert {"steps", "batch_size", "act_d_model", "fusion_bias_slope", "token_pool", "dp_down_dims", "grid",
            "device", "threads", "config"} <= opts
    hints = typing.get_type_hints(train_cli)
    assert hints["act_d_model"] == typing.Optional[int] and hints["dp_down_dims"] == typing.Optional[tuple[int, ...]]
    params = inspect.signature(train_cli).parameters
    assert all(p.default is None for k, p in params.items() if k not in ("data", "out"))
    cfg = resolve_cli_config(get_preset("compact", head="act"), variant="geometry", chunk=4, act_d_model=64)
    assert (cfg.name, cfg.chunk, cfg.n_action_steps, cfg.act.d_model) == ("geometry_act", 4, 4, 64)
    assert cfg.perception.variant == "geometry"


def test_bad_values_are_one_line_errors_naming_the_flag():
    with pytest.raises(DataError, match=r"^--fusion\.width: StereoPatch fusion needs a width divisible by 4"):
        resolve_args([*BASE, "--fusion.width", "30"])
    with pytest.raises(DataError, match=r"^--n-obs-steps: ACT conditions on the current observation only"):
        resolve_args([*BASE, "--n-obs-steps", "2"])
    with pytest.raises(DataError, match=r"^--act\.d-model: must be >= 1, got 0"):
        resolve_keywords(["eps"], "run", act_d_model=0)
    with pytest.raises(DataError, match=r"^--train\.lr: must be > 0"):
        resolve_keywords(["eps"], "run", lr=-1.0)
    with pytest.raises(KeyError, match="known presets"):
        resolve_args([*BASE, "--preset", "nope"])


def test_a_config_file_is_the_base_keeping_its_head_and_variant(tmp_path):
    cfg = dataclasses.replace(get_preset("compact", head="dp"), name="x")
    cfg = dataclasses.replace(cfg, perception=dataclasses.replace(cfg.perception, variant="geometry"))
    from stereopatch.core.config import to_dict

    (tmp_path / "config.json").write_text(json.dumps({"policy": to_dict(cfg)}))
    r = resolve_args([*BASE, "--config", str(tmp_path / "config.json"), "--dp.keypoints", "5"])
    assert r.policy == dataclasses.replace(cfg, name="geometry_dp", dp=dataclasses.replace(cfg.dp, keypoints=5))
    r = resolve_args([*BASE, "--config", str(tmp_path / "config.json"), "--head", "act"])
    assert (r.policy.head, r.policy.n_obs_steps, r.policy.name) == ("act", 1, "geometry_act")


def test_presets_prints_the_same_tree_as_the_flags(capsys):
    from stereopatch.cli import main

    assert main(["presets", "--head", "dp"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert sorted(out) == sorted(PRESETS)

    def leaves(d, prefix=""):
        for k, v in d.items():
            yield from leaves(v, f"{prefix}{k}.") if isinstance(v, dict) else ["--" + (prefix + k).replace("_", "-")]

    flags = {f for f in _leaf_flags(PolicyConfig) | _leaf_flags(TrainConfig, "train.") if ".no-" not in f
             and not f.startswith("--no-")}
    for name, tree in out.items():
        assert set(leaves(tree)) == flags
        r = resolve_args([*BASE, "--preset", name, "--head", "dp"])
        assert tree["act"]["d_model"] == r.policy.act.d_model and tree["grid"] == list(r.policy.perception.grid)
        assert tree["train"] == dataclasses.asdict(r.train)
