"""Code-shape figures of the tree, printed as one JSON line.

    .venv/bin/python scripts/code_metrics.py [--top N]

- ``upward_imports``: imports that break the layer table (the rules of tests/core/test_layers.py,
  described in docs/architecture.md); must be 0.
- ``longest_functions`` / ``longest_files``: the N longest functions (lines from ``def`` to the last
  line of the body) and source files of ``stereopatch/`` and ``workbench/``.
- ``swallowed_exceptions``: ``except Exception`` / bare ``except`` handlers whose whole body is
  ``pass`` (``with_reason``: of those, the ones with a comment on the ``except`` line).
- ``python_files`` / ``python_lines``: size of the two packages.
"""

from __future__ import annotations

import argparse
import ast
import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("stereopatch", "workbench")


def _sources() -> list[Path]:
    return sorted(p for top in PACKAGES for p in (ROOT / top).rglob("*.py"))


def _rel(p: Path) -> str:
    return str(p.relative_to(ROOT))


def functions(paths: list[Path]) -> list[tuple[int, str]]:
    out = []
    for p in paths:
        tree = ast.parse(p.read_text())
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                out.append((node.end_lineno - node.lineno + 1, f"{_rel(p)}:{node.lineno} {node.name}"))
    return sorted(out, reverse=True)


def swallowed(paths: list[Path]) -> tuple[int, int]:
    total = reasoned = 0
    for p in paths:
        lines = p.read_text().splitlines()
        for node in ast.walk(ast.parse("\n".join(lines))):
            if not isinstance(node, ast.ExceptHandler):
                continue
            broad = node.type is None or (isinstance(node.type, ast.Name) and node.type.id in ("Exception", "BaseException"))
            if broad and len(node.body) == 1 and isinstance(node.body[0], ast.Pass):
                total += 1
                reasoned += "#" in lines[node.lineno - 1]
    return total, reasoned


def upward_imports() -> list[str]:
    spec = importlib.util.spec_from_file_location("_layers", ROOT / "tests" / "core" / "test_layers.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return list(mod.upward_imports())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--top", type=int, default=5, help="how many of the longest functions and files to list")
    a = ap.parse_args()
    paths = _sources()
    sizes = sorted(((len(p.read_text().splitlines()), _rel(p)) for p in paths), reverse=True)
    total, reasoned = swallowed(paths)
    up = upward_imports()
    print(json.dumps({"upward_imports": len(up), "upward_import_list": up,
                      "longest_functions": [f"{n} {w}" for n, w in functions(paths)[:a.top]],
                      "longest_files": [f"{n} {w}" for n, w in sizes[:a.top]],
                      "swallowed_exceptions": total, "with_reason": reasoned,
                      "python_files": len(paths), "python_lines": sum(n for n, _ in sizes)}))


if __name__ == "__main__":
    main()
