"""docs/diagnostics.md's JSON schemas hold for what the commands print (a small validator for the
subset of JSON Schema the doc uses: type, const, enum, required, properties, items)."""

import json
import re
from pathlib import Path

import pytest
from diag_toys import run_cli

DOC = Path(__file__).resolve().parents[2] / "docs" / "diagnostics.md"
TYPES = {"object": dict, "array": list, "string": str, "boolean": bool, "null": type(None)}


def _schemas():
    out = {}
    for block in re.findall(r"```json\n(.*?)```", DOC.read_text(), flags=re.S):
        if '"$id"' in block:
            s = json.loads(block)
            out[s["$id"].removeprefix("workbench-")] = s
    return out


def _is(v, t):
    if t == "integer":
        return isinstance(v, int) and not isinstance(v, bool)
    if t == "number":
        return isinstance(v, (int, float)) and not isinstance(v, bool)
    return isinstance(v, TYPES[t])


def validate(v, s, where="$"):
    if "const" in s:
        assert v == s["const"], f"{where}: {v!r} != {s['const']!r}"
    if "enum" in s:
        assert v in s["enum"], f"{where}: {v!r} not in {s['enum']}"
    if "type" in s:
        types = s["type"] if isinstance(s["type"], list) else [s["type"]]
        assert any(_is(v, t) for t in types), f"{where}: {v!r} is not {types}"
    if isinstance(v, dict):
        for r in s.get("required", []):
            assert r in v, f"{where}: missing {r!r}"
        props = s.get("properties")
        for k, x in v.items() if props is not None else ():  # objects without properties are free-form
            assert k in props, f"{where}: undocumented key {k!r}"
            validate(x, props[k], f"{where}.{k}")
    if isinstance(v, list) and "items" in s:
        for i, x in enumerate(v):
            validate(x, s["items"], f"{where}[{i}]")


def test_every_command_has_a_schema():
    assert set(_schemas()) == {"attention", "saliency", "support", "swap", "profile", "depth-edit", "deletion"}


@pytest.mark.parametrize("cmd, extra", [
    ("attention", ["--maps", "--points", "--row", "1", "--col", "2"]),
    ("saliency", ["--maps"]),
    ("support", ["--box", "10", "10", "40", "30", "--maps"]),
    ("swap", ["--auto", "--phases", "0.5", "--per-pair"]),
    ("profile", ["--reps", "2", "--warmup", "0"]),
])
def test_output_matches_schema(setup, capsys, cmd, extra):
    rc, out, err = run_cli(capsys, cmd, "--policy", setup["policy"], "--episodes", setup["episodes"], *extra, "--json")
    assert rc == 0, err
    validate(json.loads(out), _schemas()[cmd])


@pytest.mark.parametrize("cmd, extra", [
    ("depth-edit", ["--episode", "ep_b", "--h-mm", "-10", "0", "10", "--n-boot", "50"]),
    ("deletion", ["--episode", "ep_b", "--k-max", "3"]),
])
def test_probe_output_matches_schema(setup, capsys, cmd, extra):
    rc, out, err = run_cli(capsys, cmd, "--policy", setup["policy"], "--episodes", setup["episodes"], *extra,
                           "--json", "-")
    assert rc == 0, err
    validate(json.loads(out), _schemas()[cmd])
