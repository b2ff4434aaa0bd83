"""Code-shape figures of the two packages, stereopatch/ and workbench/, read from the source text.

    .venv/bin/python scripts/code_metrics.py               the "Measured" table (Markdown)
    .venv/bin/python scripts/code_metrics.py --json        every figure, as one JSON object
    .venv/bin/python scripts/code_metrics.py --write-docs  write the table into docs/architecture.md
    .venv/bin/python scripts/code_metrics.py --check-docs  exit 1 when the table there is out of date

Nothing of the packages is imported: every file is parsed with ``ast`` (standard library only; the
layer rules are read from tests/core/test_layers.py, the one place they are written down). The
figures, and the limit each should keep (the table's last column):

- ``files`` / ``lines``: the ``*.py`` files under the two packages and their physical lines (the table
  rounds the lines to thousands, so that an ordinary edit leaves the table as it is).
- ``stereopatch_modules``: the ``.py`` files directly in ``stereopatch/``, ``__init__.py`` not
  counted (a subpackage is not a module here). At most 10.
- ``upward_imports``: imports against the layer table (``upward_imports()`` of
  tests/core/test_layers.py: upward, sideways between independent siblings, the library importing
  the workbench, a module missing from the table; imports under ``if TYPE_CHECKING:`` are exempt
  from this rule). 0.
- ``import_circles``: sets of two or more modules each of which imports every other one, directly or
  through the others (the strongly connected components of the import graph), where every import
  of one of our modules by another counts: at module level, inside a function, or under ``if
  TYPE_CHECKING:``. A package importing its own submodules (to re-export them) is no edge. 0.
- ``long_functions``: every ``def`` / ``async def`` (methods and nested functions too, each on its
  own) spanning more than 120 lines, from its ``def`` line to the last line of its body (decorators
  not counted). None.
- ``long_files``: files of more than 700 lines. None.
- ``json_converters``: the functions that turn values JSON cannot hold into ones it can. Counted:
  ``stereopatch/core/jsonsafe.py`` as one (its ``jsonable``, the converter every JSON writer should use);
  outside that file, (a) every function defined with a name that is ``jsonable``, ``jsonify`` or
  ``json_default`` or ends in ``_jsonable``, ``_jsonify`` or ``_json_default``; (b) every value passed
  as ``default=`` or ``cls=`` to ``json.dump`` / ``json.dumps`` (the json module under any name, or
  ``dump`` / ``dumps`` imported from it), ``default=str`` included, except a function of
  ``stereopatch.core.jsonsafe``. A name counts once per file (``default=_json_default`` and the
  ``def _json_default`` of the same file are one converter; ``default=str`` twice in a file is one);
  every lambda or call counts on its own. Exactly 1.
- ``swallowed_exceptions``: ``except Exception`` / ``except BaseException`` / bare ``except``
  handlers whose whole body is ``pass`` (``with_reason``: those with a comment on the ``except``
  line). No limit; each should say why.
"""

from __future__ import annotations

import argparse
import ast
import importlib.util
import json
import re
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("stereopatch", "workbench")
DOC = ROOT / "docs" / "architecture.md"
BEGIN, END = "<!-- code_metrics:begin -->", "<!-- code_metrics:end -->"
REGENERATE = ".venv/bin/python scripts/code_metrics.py --write-docs"
LIMITS = {"stereopatch_modules": 10, "upward_imports": 0, "import_circles": 0, "long_function_lines": 120,
          "long_file_lines": 700, "json_converters": 1}
JSONSAFE = "stereopatch/core/jsonsafe.py"
CONVERTER_NAME = re.compile(r"(^|_)(jsonable|jsonify|json_default)$")


def _sources() -> list[Path]:
    return sorted(p for top in PACKAGES for p in (ROOT / top).rglob("*.py"))


def _rel(p: Path) -> str:
    """``p`` relative to the repository (as it is when it lies elsewhere)."""
    return p.relative_to(ROOT).as_posix() if p.is_relative_to(ROOT) else str(p)


def _layers() -> Any:
    """tests/core/test_layers.py as a module (its layer table, import graph and circle finder)."""
    spec = importlib.util.spec_from_file_location("_code_metrics_layers", ROOT / "tests" / "core" / "test_layers.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.ROOT = ROOT
    return mod


def functions(trees: dict[str, ast.AST]) -> list[dict[str, Any]]:
    """Every function: ``{"file", "line", "name" (qualified: Class.method, outer.inner), "lines"}``,
    longest first."""
    out: list[dict[str, Any]] = []

    def visit(node: ast.AST, prefix: str, rel: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                out.append({"file": rel, "line": child.lineno, "name": prefix + child.name,
                            "lines": child.end_lineno - child.lineno + 1})
                visit(child, f"{prefix}{child.name}.", rel)
            elif isinstance(child, ast.ClassDef):
                visit(child, f"{prefix}{child.name}.", rel)
            else:
                visit(child, prefix, rel)

    for rel, tree in trees.items():
        visit(tree, "", rel)
    return sorted(out, key=lambda f: (-f["lines"], f["file"], f["line"]))


def swallowed(texts: dict[str, str], trees: dict[str, ast.AST]) -> tuple[int, int]:
    """``(broad handlers whose body is only pass, of those the ones with a comment on the except line)``."""
    total = reasoned = 0
    for rel, tree in trees.items():
        lines = texts[rel].splitlines()
        for node in ast.walk(tree):
            if not isinstance(node, ast.ExceptHandler):
                continue
            broad = node.type is None or (isinstance(node.type, ast.Name) and node.type.id in ("Exception", "BaseException"))
            if broad and len(node.body) == 1 and isinstance(node.body[0], ast.Pass):
                total += 1
                reasoned += "#" in lines[node.lineno - 1]
    return total, reasoned


def json_converters(trees: dict[str, ast.AST]) -> list[dict[str, Any]]:
    """The JSON converters as the module docstring defines them: ``{"file", "line", "name"}``."""
    found: dict[tuple[str, str], dict[str, Any]] = {}
    if JSONSAFE in trees:
        found[(JSONSAFE, "jsonable")] = {"file": JSONSAFE, "line": next(
            (n.lineno for n in ast.walk(trees[JSONSAFE]) if isinstance(n, ast.FunctionDef) and n.name == "jsonable"), 1),
            "name": "jsonable"}
    for rel, tree in trees.items():
        if rel == JSONSAFE:
            continue
        json_modules, json_funcs, safe_names, safe_modules = set(), set(), set(), set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.name == "json":
                        json_modules.add(a.asname or "json")
                    elif a.name.endswith("jsonsafe"):
                        safe_modules.add(a.asname or a.name)
            elif isinstance(node, ast.ImportFrom):
                mod = node.module or ""
                for a in node.names:
                    if mod == "json" and a.name in ("dump", "dumps"):
                        json_funcs.add(a.asname or a.name)
                    elif mod.endswith("jsonsafe"):
                        safe_names.add(a.asname or a.name)
                    elif a.name == "jsonsafe":
                        safe_modules.add(a.asname or a.name)
        defs = {n.name: n.lineno for n in ast.walk(tree)
                if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and CONVERTER_NAME.search(n.name)}
        for name, line in defs.items():
            found[(rel, name)] = {"file": rel, "line": line, "name": name}
        for node in ast.walk(tree):
            if not isinstance(node, ast.Call):
                continue
            f = node.func
            is_dump = (isinstance(f, ast.Attribute) and f.attr in ("dump", "dumps") and isinstance(f.value, ast.Name)
                       and f.value.id in json_modules) or (isinstance(f, ast.Name) and f.id in json_funcs)
            if not is_dump:
                continue
            for kw in node.keywords:
                if kw.arg not in ("default", "cls"):
                    continue
                v = kw.value
                if isinstance(v, ast.Name):
                    if v.id in safe_names:
                        continue
                    key = (rel, v.id)
                    name = f"{kw.arg}={v.id}"  # (a def of that name in this file is already listed)
                elif isinstance(v, ast.Attribute) and isinstance(v.value, ast.Name) and v.value.id in safe_modules:
                    continue
                elif isinstance(v, ast.Attribute):
                    key = (rel, ast.unparse(v))
                    name = f"{kw.arg}={ast.unparse(v)}"
                else:  # a lambda or a call: each its own converter
                    key = (rel, f"{kw.arg}@{v.lineno}:{v.col_offset}")
                    name = f"{kw.arg}={'lambda' if isinstance(v, ast.Lambda) else ast.unparse(v)}"
                found.setdefault(key, {"file": rel, "line": v.lineno, "name": name})
    return sorted(found.values(), key=lambda c: (c["file"] != JSONSAFE, c["file"], c["line"], c["name"]))


def measure() -> dict[str, Any]:
    """Every figure of the module docstring, as one JSON-ready dict."""
    paths = _sources()
    texts = {_rel(p): p.read_text() for p in paths}
    trees = {rel: ast.parse(text, filename=rel) for rel, text in texts.items()}
    sizes = sorted(((len(t.splitlines()), rel) for rel, t in texts.items()), key=lambda x: (-x[0], x[1]))
    funcs = functions(trees)
    layers = _layers()
    up = list(layers.upward_imports())
    circles = layers.import_circles(type_only=True)
    total, reasoned = swallowed(texts, trees)
    direct = sorted(p.name for p in (ROOT / "stereopatch").glob("*.py") if p.name != "__init__.py")
    convs = json_converters(trees)
    return {
        "files": len(paths), "lines": sum(n for n, _ in sizes),
        "stereopatch_modules": len(direct), "stereopatch_module_list": direct,
        "upward_imports": len(up), "upward_import_list": up,
        "import_circles": len(circles), "import_circle_list": circles,
        "import_circles_executed_only": len(layers.import_circles(type_only=False)),
        "long_functions": [f for f in funcs if f["lines"] > LIMITS["long_function_lines"]],
        "long_files": [{"file": rel, "lines": n} for n, rel in sizes if n > LIMITS["long_file_lines"]],
        "longest_functions": funcs[:5], "longest_files": [{"file": rel, "lines": n} for n, rel in sizes[:5]],
        "json_converters": len(convs), "json_converter_list": convs,
        "swallowed_exceptions": total, "with_reason": reasoned,
        "limits": LIMITS,
    }


def _listing(n: int, items: list[str]) -> str:
    return str(n) if not items else f"{n}: " + ", ".join(items)


def table(m: dict[str, Any]) -> str:
    """The Markdown table of docs/architecture.md's "Measured" section."""
    lim = m["limits"]
    circles = [f"({len(c)} modules: " + ", ".join(f"`{x}`" for x in c) + ")" for c in m["import_circle_list"]]
    rows = [
        ("Python files in `stereopatch/` and `workbench/`", f"{m['files']} (~{round(m['lines'] / 1000)}k lines)", ""),
        ("modules directly in `stereopatch/`", str(m["stereopatch_modules"]), f"at most {lim['stereopatch_modules']}"),
        ("upward imports (against the layer table)", _listing(m["upward_imports"], [f"`{u}`" for u in m["upward_import_list"]]),
         str(lim["upward_imports"])),
        ("import circles (type-only imports included)", _listing(m["import_circles"], circles), str(lim["import_circles"])),
        (f"functions over {lim['long_function_lines']} lines",
         _listing(len(m["long_functions"]), [f"`{f['file']}` `{f['name']}` ({f['lines']})" for f in m["long_functions"]]),
         "none"),
        (f"files over {lim['long_file_lines']} lines",
         _listing(len(m["long_files"]), [f"`{f['file']}` ({f['lines']})" for f in m["long_files"]]), "none"),
        ("JSON converters", _listing(m["json_converters"], [f"`{c['file']}` `{c['name']}`" for c in m["json_converter_list"]]),
         f"exactly {lim['json_converters']}"),
        ("broad `except` whose body is only `pass` (with a reason)", f"{m['swallowed_exceptions']} ({m['with_reason']})",
         "each with a reason"),
    ]
    out = ["| figure | now | limit |", "|---|---|---|"]
    out += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    return "\n".join(out)


def doc_table(text: str) -> str:
    """The table between the markers of docs/architecture.md (ValueError when they are missing)."""
    if BEGIN not in text or END not in text or text.index(BEGIN) > text.index(END):
        raise ValueError(f"{_rel(DOC)} lacks the markers {BEGIN} ... {END} around its Measured table")
    return text[text.index(BEGIN) + len(BEGIN):text.index(END)].strip("\n")


def write_docs(tab: str) -> bool:
    """Put ``tab`` between the markers of docs/architecture.md; True when the file changed."""
    text = DOC.read_text()
    doc_table(text)  # the markers are there
    new = text[:text.index(BEGIN) + len(BEGIN)] + "\n" + tab + "\n" + text[text.index(END):]
    if new != text:
        DOC.write_text(new)
    return new != text


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--json", action="store_true", help="print every figure as one JSON object")
    g.add_argument("--write-docs", action="store_true", help=f"write the table into {_rel(DOC)} (between its markers)")
    g.add_argument("--check-docs", action="store_true", help=f"exit 1 when the table in {_rel(DOC)} is out of date")
    a = ap.parse_args(argv)
    m = measure()
    if a.json:
        print(json.dumps(m, allow_nan=False))
        return 0
    tab = table(m)
    if a.write_docs or a.check_docs:
        try:
            current = doc_table(DOC.read_text())
        except ValueError as e:
            print(f"code_metrics: {e}", file=sys.stderr)
            return 2
        if a.check_docs:
            if current != tab:
                print(f"code_metrics: the Measured table of {_rel(DOC)} is out of date; run {REGENERATE}", file=sys.stderr)
                return 1
            return 0
        print(f"{_rel(DOC)}: " + ("table updated" if write_docs(tab) else "table already up to date"))
        return 0
    print(tab)
    return 0


if __name__ == "__main__":
    sys.exit(main())
