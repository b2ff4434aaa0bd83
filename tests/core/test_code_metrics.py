"""scripts/code_metrics.py: the "Measured" table of docs/architecture.md is the script's output, the
figures that must already hold do, and each figure counts what its definition says (on planted
sources)."""

from __future__ import annotations

import ast
import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def cm():
    spec = importlib.util.spec_from_file_location("code_metrics", ROOT / "scripts" / "code_metrics.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def figures(cm):
    return cm.measure()


def test_the_docs_table_is_the_scripts_output(cm, figures):
    doc = cm.doc_table((ROOT / "docs" / "architecture.md").read_text())
    assert doc == cm.table(figures), ("the Measured table of docs/architecture.md is out of date; regenerate it "
                                      f"with: {cm.REGENERATE}")


def test_the_figures_that_must_hold(figures):
    assert figures["upward_imports"] == 0, figures["upward_import_list"]
    assert figures["import_circles"] == 0, figures["import_circle_list"]  # type-only imports included
    assert figures["import_circles_executed_only"] == 0


def test_sizes_and_lists_agree_with_the_tree(figures):
    files = sorted(p for top in ("stereopatch", "workbench") for p in (ROOT / top).rglob("*.py"))
    assert figures["files"] == len(files)
    assert figures["lines"] == sum(len(p.read_text().splitlines()) for p in files)
    direct = sorted(p.name for p in (ROOT / "stereopatch").glob("*.py") if p.name != "__init__.py")
    assert figures["stereopatch_module_list"] == direct and figures["stereopatch_modules"] == len(direct)
    assert all(f["lines"] > 700 for f in figures["long_files"])
    assert [f["file"] for f in figures["long_files"]] == [
        str(p.relative_to(ROOT)) for p in sorted(files, key=lambda p: (-len(p.read_text().splitlines()), str(p)))
        if len(p.read_text().splitlines()) > 700]
    assert figures["json_converter_list"][0]["file"] == "stereopatch/core/jsonsafe.py"
    assert figures["json_converters"] == len(figures["json_converter_list"]) >= 1


def test_functions_are_measured_def_to_last_line_with_qualified_names(cm):
    src = ("@decorator\ndef top(a):\n    x = 1\n\n    def inner():\n        return 2\n    return x\n\n"
           "class C:\n    async def m(self):\n        pass\n")
    got = {f["name"]: (f["line"], f["lines"]) for f in cm.functions({"pkg/m.py": ast.parse(src)})}
    assert got == {"top": (2, 6), "top.inner": (5, 2), "C.m": (10, 2)}  # the decorator line is not counted


def test_json_converters_follow_their_definition(cm):
    src = (
        "import json as _json\nfrom json import dumps\nfrom stereopatch.core.jsonsafe import jsonable\n"
        "from stereopatch import jsonsafe\n"
        "def _json_default(x):\n    return str(x)\n"
        "def to_jsonable(x):\n    return x\n"
        "def jsonable_keys(x):\n    return x\n"  # the name does not end in _jsonable
        "def write(d):\n"
        "    _json.dumps(d, default=_json_default)\n"  # the def above: the same converter
        "    _json.dumps(d, default=str)\n    dumps(d, default=str)\n"  # str: once in this file
        "    _json.dump(d, f, default=lambda o: o.tolist())\n    _json.dumps(d, default=lambda o: None)\n"
        "    _json.dumps(d, default=jsonable)\n    _json.dumps(d, default=jsonsafe.jsonable)\n"  # the one converter
        "    other.dumps(d, default=repr)\n"  # not the json module
    )
    trees = {"stereopatch/core/jsonsafe.py": ast.parse("def jsonable(x):\n    return x\ndef _jsonify(x):\n    return x\n"),
             "workbench/x.py": ast.parse(src)}
    got = [(c["file"], c["name"]) for c in cm.json_converters(trees)]
    assert got == [("stereopatch/core/jsonsafe.py", "jsonable"), ("workbench/x.py", "_json_default"),
                   ("workbench/x.py", "to_jsonable"), ("workbench/x.py", "default=str"),
                   ("workbench/x.py", "default=lambda"), ("workbench/x.py", "default=lambda")], got


def test_json_prints_one_object_and_the_table_is_the_default(cm, figures, capsys, monkeypatch):
    monkeypatch.setattr(cm, "measure", lambda: figures)
    assert cm.main(["--json"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1 and json.loads(out) == figures
    assert cm.main([]) == 0
    assert capsys.readouterr().out == cm.table(figures) + "\n"
    with pytest.raises(SystemExit) as e:
        cm.main(["--help"])
    assert e.value.code == 0 and "--write-docs" in capsys.readouterr().out


def test_write_and_check_docs(cm, figures, capsys, monkeypatch, tmp_path):
    monkeypatch.setattr(cm, "measure", lambda: figures)
    doc = tmp_path / "architecture.md"
    monkeypatch.setattr(cm, "DOC", doc)
    doc.write_text(f"# A\n\n## Measured\n\n{cm.BEGIN}\n| old | table |\n{cm.END}\n\nafter\n")
    assert cm.main(["--check-docs"]) == 1
    assert f"out of date; run {cm.REGENERATE}" in capsys.readouterr().err
    assert cm.main(["--write-docs"]) == 0
    text = doc.read_text()
    assert text == f"# A\n\n## Measured\n\n{cm.BEGIN}\n{cm.table(figures)}\n{cm.END}\n\nafter\n"
    assert cm.main(["--check-docs"]) == 0
    assert cm.main(["--write-docs"]) == 0 and "already up to date" in capsys.readouterr().out
    doc.write_text("# no markers\n")
    assert cm.main(["--write-docs"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "lacks the markers <!-- code_metrics:begin -->" in err
