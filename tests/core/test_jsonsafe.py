"""stereopatch.core.jsonsafe: the one JSON converter. What it converts, what it refuses (naming the type
and the key path), and a source check that no other JSON writer brings its own converter."""

from __future__ import annotations

import ast
import dataclasses
import enum
import json
import math
from pathlib import Path, PurePosixPath

import numpy as np
import pytest

from stereopatch.core.jsonsafe import dumps, jsonable

ROOT = Path(__file__).resolve().parents[2]


class Colour(str, enum.Enum):
    RED = "red"


class Level(enum.IntEnum):
    HIGH = 3


@dataclasses.dataclass
class Point:
    x: float
    where: Path
    tags: tuple[str, ...] = ("a",)


class Opaque:
    def __str__(self) -> str:
        return "opaque"


def test_converts_what_json_can_hold_to_plain_values():
    got = jsonable({"p": Path("/tmp/x"), "pp": PurePosixPath("a/b"), "f32": np.float32(0.5), "i64": np.int64(7),
                    "b": np.bool_(True), "arr": np.arange(4, dtype=np.int16).reshape(2, 2),
                    "farr": np.array([1.5, np.nan, np.inf]), "nan": math.nan, "ninf": -math.inf,
                    "t": (1, (2, 3)), "colour": Colour.RED, "level": Level.HIGH,
                    "pt": Point(1.25, Path("rel/p")), 3: "int key", Colour.RED: "enum key", None: 0, 1.5: "f"})
    assert got == {"p": "/tmp/x", "pp": "a/b", "f32": 0.5, "i64": 7, "b": True, "arr": [[0, 1], [2, 3]],
                   "farr": [1.5, None, None], "nan": None, "ninf": None, "t": [1, [2, 3]], "colour": "red",
                   "level": 3, "pt": {"x": 1.25, "where": "rel/p", "tags": ["a"]}, "3": "int key",
                   "red": "enum key", "null": 0, "1.5": "f"}
    # every value is a plain built-in (no numpy scalar, no enum member, no str subclass)
    for k in ("f32", "i64", "b", "colour", "level"):
        assert type(got[k]) in (float, int, bool, str), k
    assert type(got["arr"][0][0]) is int
    assert json.loads(dumps(got)) == got


def test_dumps_never_writes_nan_and_passes_options_on():
    assert dumps({"b": math.nan, "a": np.float64(2.0)}, sort_keys=True) == '{"a": 2.0, "b": null}'
    assert dumps([1, 2], indent=1) == "[\n 1,\n 2\n]"


@pytest.mark.parametrize("value, message", [
    ({"cells": [{"ok": 1}, {"policy": Opaque()}]}, "summary['cells'][1]['policy']: Opaque is not JSON-serialisable"),
    (Opaque(), "summary: Opaque is not JSON-serialisable"),
    ({"s": {1, 2}}, "summary['s']: set is not JSON-serialisable"),
    ({"b": b"raw"}, "summary['b']: bytes is not JSON-serialisable"),
    ({"z": 1j}, "summary['z']: complex is not JSON-serialisable"),
    ({"obj": np.array([Opaque()], dtype=object)}, "summary['obj'][0]: Opaque is not JSON-serialisable"),
    ({"pt": Point(1.0, Path("x"), (Opaque(),))}, "summary['pt']['tags'][0]: Opaque is not JSON-serialisable"),
    ({(1, 2): "tuple key"}, "summary: key (1, 2) (tuple) is not a JSON key"),
    ({"deep": {(1, 2): 0}}, "summary['deep']: key (1, 2) (tuple) is not a JSON key"),
])
def test_refuses_what_json_cannot_hold_naming_type_and_key_path(value, message):
    with pytest.raises(TypeError) as e:
        jsonable(value, what="summary")
    assert str(e.value) == message
    with pytest.raises(TypeError) as e:
        dumps(value, what="summary")
    assert str(e.value) == message


def test_a_dataclass_class_is_not_an_instance():
    with pytest.raises(TypeError, match=r"^value\['cls'\]: type is not JSON-serialisable$"):
        jsonable({"cls": Point})


def test_numeric_arrays_refuses_string_arrays_with_their_path():
    assert jsonable({"a": np.array(["x"])}) == {"a": ["x"]}
    with pytest.raises(TypeError, match=r"^meta\['a'\]: arrays must be numeric, got dtype <U1$"):
        jsonable({"a": np.array(["x"])}, what="meta", numeric_arrays=True)
    assert jsonable({"a": np.array([True, False])}, numeric_arrays=True) == {"a": [True, False]}


def test_study_write_json_refuses_and_leaves_no_file(tmp_path):
    from stereopatch.study.cells import read_json, write_json

    target = tmp_path / "sub" / "state.json"
    with pytest.raises(TypeError, match=r"^state\.json\['errors'\]\[0\]: Opaque is not JSON-serialisable$"):
        write_json(target, {"errors": [Opaque()]})
    assert not target.exists() and not (tmp_path / "sub").exists()
    write_json(target, {"log": Path("log.txt"), "n": np.int32(2), "x": math.nan})
    assert read_json(target) == {"log": "log.txt", "n": 2, "x": None}


def test_an_episode_result_with_an_unknown_extra_is_refused():
    from stereopatch.evaluation.results import EpisodeResult

    r = EpisodeResult(index=0, seed=1, success=True, milestones={}, failure=None, steps=3,
                      extras={"pos": np.array([0.5, 1.0], np.float32)})
    assert json.loads(r.to_line())["extras"] == {"pos": [0.5, 1.0]}
    r.extras["handle"] = Opaque()
    with pytest.raises(TypeError, match=r"^episode result\['extras'\]\['handle'\]: Opaque is not JSON-serialisable$"):
        r.to_line()


def test_episode_metadata_refusal_is_an_episode_error():
    from stereopatch.data.episode_format import EpisodeError, EpisodeMeta

    meta = EpisodeMeta(fps=10.0, source={"seed": 1, "bad": Opaque()})
    with pytest.raises(EpisodeError, match=r"^EpisodeMeta\.source\['bad'\]: Opaque is not JSON-serialisable$"):
        meta.to_manifest()


# ----------------------------------------------------------------------------------------------
# the source: every JSON writer of both packages goes through jsonsafe


def _converter_calls(tree: ast.AST) -> list[tuple[int, str]]:
    """``(line, what)`` for each ``dump`` / ``dumps`` call (any module: ``json``, an alias, a bare
    import) given ``default=`` or ``cls=``, and each class deriving from ``JSONEncoder``."""
    found = []
    for n in ast.walk(tree):
        if isinstance(n, ast.Call):
            f = n.func
            name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else None
            if name in ("dump", "dumps"):
                for kw in n.keywords:
                    if kw.arg in ("default", "cls"):
                        found.append((n.lineno, f"{name}(..., {kw.arg}=...)"))
        elif isinstance(n, ast.ClassDef):
            for b in n.bases:
                if (b.attr if isinstance(b, ast.Attribute) else getattr(b, "id", None)) == "JSONEncoder":
                    found.append((n.lineno, f"class {n.name}(JSONEncoder)"))
    return found


def test_the_source_check_sees_every_spelling():
    src = ("import json as _j\nfrom json import dumps\n"
           "_j.dumps(1, default=str)\n"
           "dumps(1,\n      cls=X)\n"
           "json.dump(1, f, default=lambda x: x)\n"
           "class E(json.JSONEncoder):\n    pass\n"
           "json.dumps(1, indent=1)\n")
    assert sorted(_converter_calls(ast.parse(src))) == [(3, "dumps(..., default=...)"), (4, "dumps(..., cls=...)"),
                                                        (6, "dump(..., default=...)"), (7, "class E(JSONEncoder)")]


def test_no_json_writer_outside_jsonsafe_brings_its_own_converter():
    offenders = []
    for pkg in ("stereopatch", "workbench"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            if rel == "stereopatch/core/jsonsafe.py":
                continue
            for line, what in _converter_calls(ast.parse(path.read_text(), rel)):
                offenders.append(f"{rel}:{line}: {what}")
    assert not offenders, ("JSON writers with their own converter (use stereopatch.core.jsonsafe.dumps / jsonable):\n"
                           + "\n".join(offenders))
