"""Imports run downward only: the layers of docs/architecture.md, checked on the source text.

Every module of ``stereopatch/`` and ``workbench/`` is parsed (nothing is imported); every import
statement in it counts, at module level or inside a function. A module may import modules of its own
component, of its own layer's shared foundations, and of any lower layer; never upward, never a
sibling component of the same layer. Imports under ``if TYPE_CHECKING:`` (annotations only, never
executed) are exempt from the layer rule (an engine may name the Session it is handed) but not from
the cycle rule: no two modules may depend on each other, not even through their type hints. The
visualisation and web libraries each stay in their one place. The tables below are the rules;
docs/architecture.md explains them in prose, and scripts/code_metrics.py reports the same figures.
"""

from __future__ import annotations

import ast
import functools
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

# (layer, components, siblings independent), lowest first. A component is a module or a package (a
# prefix; the top-level packages ``stereopatch`` and ``workbench`` stand for their ``__init__`` only,
# so a new module must be placed here); the longest matching prefix names a module's component. Imports within a component are
# free; across components they go to a lower layer, or to the same layer unless its components are
# independent of each other (the engines, the front ends).
LAYERS: list[tuple[str, list[str], bool]] = [
    # the model library: plain data, geometry, configuration, JSON (the folder stereopatch/core)
    ("library foundations", ["stereopatch", "stereopatch.core"], False),
    # sensors, data and the simulator
    ("library data", ["stereopatch.data", "stereopatch.envs", "stereopatch.encoders"], False),
    # the networks (the folders stereopatch/model and stereopatch/heads)
    ("library model parts", ["stereopatch.model.fusion", "stereopatch.model.controls", "stereopatch.model.wrist",
                             "stereopatch.heads"], False),
    ("library models", ["stereopatch.model.perception"], False),
    ("library policy", ["stereopatch.model", "stereopatch.model.policy"], False),
    # what uses a whole policy: files on disk, training, evaluation, checks, the command line
    ("library workflows", ["stereopatch.evaluation", "stereopatch.evaluation.controllers", "stereopatch.checkpoint",
                           "stereopatch.checkpoint.store", "stereopatch.checkpoint.format",
                           "stereopatch.evaluation.results", "stereopatch.evaluation.report", "stereopatch.remote"], False),
    ("library entry points", ["stereopatch.training", "stereopatch.checkpoint.cli", "stereopatch.evaluation.evaluate",
                              "stereopatch.evaluation.on_ray", "stereopatch.evaluation.paired", "stereopatch.cli"], False),
    # studies: grids of collect -> train -> evaluate cells on Ray
    ("library studies", ["stereopatch.study"], False),
    # the workbench: shared helpers with no UI and no model state
    ("workbench foundations", ["workbench", "workbench.errors", "workbench.imaging", "workbench.episodes",
                               "workbench.netutil", "workbench.access", "workbench.compute", "workbench.deeplinks",
                               "workbench.policycheck"], False),
    # engines: diagnostics (numbers), live rollouts, rerun recordings; siblings never import each other
    ("workbench engines", ["workbench.diagnostics", "workbench.rollout", "workbench.record",
                           "workbench.rerun_web", "workbench.studies", "workbench.triage"], True),
    # what is loaded, cached and locked
    ("workbench session", ["workbench.session", "workbench.features", "workbench.analyses", "workbench.caches",
                           "workbench.backends"], False),
    # the two front ends over one Session
    ("workbench front ends", ["workbench.api", "workbench.viewer"], True),
    # processes
    ("workbench entry points", ["workbench.server", "workbench.cli", "workbench.demo", "workbench.commands",
                                "workbench.closed_loop"], False),
]

# third-party libraries that may be imported only where named (module or package prefixes)
CONFINED = {
    "viser": ["workbench.viewer.app", "workbench.viewer.wsclient"],  # wsclient: the headless test/bench client
    "rerun": ["workbench.record"],
    "rerun_cli": ["workbench.rerun_web"],  # the viewer binary whose web viewer the API serves
    "fastapi": ["workbench.api"],
    "starlette": ["workbench.api"],
    "uvicorn": ["workbench.server"],
    "plotly": [],  # the viewer's figures are plain plotly JSON (workbench/viewer/plots.py); viser sends plotly.js
}

OURS = ("stereopatch", "workbench")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


@functools.lru_cache(maxsize=None)
def _all_imports(path: Path) -> list[tuple[int, str, bool]]:
    """``(line, imported module, type_only)`` of every import in ``path`` (relative ones resolved;
    ``from pkg import name`` counts as ``pkg.name``: the name may be a submodule); ``type_only`` marks
    the ones under ``if TYPE_CHECKING:``."""
    name = ".".join(path.relative_to(_root_of(path)).with_suffix("").parts).removesuffix(".__init__")
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: list[tuple[int, str, bool]] = []

    def visit(node: ast.AST, type_only: bool) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for child in node.body:
                visit(child, True)
            for child in node.orelse:
                visit(child, type_only)
            return
        if isinstance(node, ast.Import):
            out.extend((node.lineno, a.name, type_only) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.extend((node.lineno, f"{mod}.{a.name}", type_only) for a in node.names)
        for child in ast.iter_child_nodes(node):
            visit(child, type_only)

    visit(ast.parse(path.read_text(), filename=str(path)), False)
    return out


def _imports(path: Path) -> list[tuple[int, str]]:
    """``(line, imported module)`` of every executed import in ``path`` (not those under TYPE_CHECKING)."""
    return [(line, mod) for line, mod, type_only in _all_imports(path) if not type_only]


def _root_of(path: Path) -> Path:
    """The folder holding the top-level package ``path`` belongs to."""
    p = path.parent
    while p.name not in OURS:
        p = p.parent
    return p.parent


def _sources() -> list[Path]:
    return sorted(p for top in OURS for p in (ROOT / top).rglob("*.py"))


RANK = {comp: i for i, (_, comps, _) in enumerate(LAYERS) for comp in comps}


def _component(module: str) -> str | None:
    parts = module.split(".")
    for n in range(len(parts), 1, -1):
        c = ".".join(parts[:n])
        if c in RANK:
            return c
    return module if module in RANK else None  # a top-level package: its __init__ only


def _known(module: str) -> str:
    """The longest prefix of ``module`` that is one of our modules (``pkg.name`` may be a name in pkg)."""
    mods = _all_modules()
    parts = module.split(".")
    for n in range(len(parts), 0, -1):
        if ".".join(parts[:n]) in mods:
            return ".".join(parts[:n])
    return module


_MODULES: set[str] = set()


def _all_modules() -> set[str]:
    if not _MODULES:
        _MODULES.update(_module_name(p) for p in _sources())
    return _MODULES


def upward_imports() -> list[str]:
    """Every import that breaks the layer table, as ``file:line: a -> b (why)``."""
    bad = []
    for path in _sources():
        me = _module_name(path)
        mine = _component(me)
        for line, imp in _imports(path):
            if imp.split(".")[0] not in OURS:
                continue
            target = _known(imp)
            theirs = _component(target)
            where = f"{path.relative_to(ROOT)}:{line}: {me} -> {target}"
            if mine is None or theirs is None:
                bad.append(f"{where} (module not in the layer table)")
            elif me.split(".")[0] == "stereopatch" and target.split(".")[0] == "workbench":
                bad.append(f"{where} (the library never imports the workbench)")
            elif mine != theirs and RANK[theirs] > RANK[mine]:
                bad.append(f"{where} (upward: {LAYERS[RANK[mine]][0]} -> {LAYERS[RANK[theirs]][0]})")
            elif mine != theirs and RANK[theirs] == RANK[mine] and LAYERS[RANK[mine]][2]:
                bad.append(f"{where} (sideways between {mine} and {theirs} in {LAYERS[RANK[mine]][0]})")
    return bad


def test_every_module_is_in_the_layer_table():
    missing = [m for m in sorted(_all_modules()) if _component(m) is None]
    assert not missing, f"add these modules to LAYERS (and docs/architecture.md): {missing}"


def test_imports_run_downward_only():
    bad = upward_imports()
    assert not bad, "imports against the layers (see docs/architecture.md):\n" + "\n".join(bad)


def import_edges(type_only: bool = True) -> dict[tuple[str, str], list[str]]:
    """Our module -> our module imports, each with its places (``file:line``, `` (type-only)`` where
    it is under TYPE_CHECKING); ``type_only=False`` leaves those out. A package importing its own
    submodules (to re-export them) is no edge: the package is their common parent, not a peer."""
    edges: dict[tuple[str, str], list[str]] = {}
    for path in _sources():
        me = _module_name(path)
        for line, imp, annotation in _all_imports(path):
            if imp.split(".")[0] not in OURS or (annotation and not type_only):
                continue
            target = _known(imp)
            if target == me or target not in _all_modules() or target.startswith(me + "."):
                continue
            where = f"{path.relative_to(ROOT)}:{line}" + (" (type-only)" if annotation else "")
            places = edges.setdefault((me, target), [])
            if where not in places:
                places.append(where)
    return edges


def import_circles(type_only: bool = True) -> list[list[str]]:
    """The import circles: each a set of two or more modules every one of which imports every other,
    directly or through the rest (a strongly connected component of :func:`import_edges`), sorted."""
    graph: dict[str, set[str]] = {m: set() for m in _all_modules()}
    for a, b in import_edges(type_only):  # setdefault: a module written while this runs is still a node
        graph.setdefault(a, set()).add(b)
        graph.setdefault(b, set())
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles: list[list[str]] = []

    def strongconnect(m: str) -> None:  # Tarjan's algorithm
        index[m] = low[m] = len(index)
        stack.append(m)
        on_stack.add(m)
        for t in sorted(graph[m]):
            if t not in index:
                strongconnect(t)
                low[m] = min(low[m], low[t])
            elif t in on_stack:
                low[m] = min(low[m], index[t])
        if low[m] == index[m]:
            comp = []
            while True:
                t = stack.pop()
                on_stack.discard(t)
                comp.append(t)
                if t == m:
                    break
            if len(comp) > 1:
                circles.append(sorted(comp))

    for m in sorted(graph):
        if m not in index:
            strongconnect(m)
    return sorted(circles)


def describe_circles(type_only: bool = True) -> list[str]:
    """One paragraph per circle: its modules and the imports between them, with their places."""
    edges = import_edges(type_only)
    out = []
    for circle in import_circles(type_only):
        inside = set(circle)
        lines = [f"  {a} -> {b}: {', '.join(w)}" for (a, b), w in sorted(edges.items()) if a in inside and b in inside]
        out.append(f"{len(circle)} modules: {', '.join(circle)}\n" + "\n".join(lines))
    return out


def test_no_import_cycles():
    """Module-level, lazy or type-only, an import cycle between our modules hides a missing layer (or,
    for type hints, a module typed against the whole of another that depends on it)."""
    circles = describe_circles(type_only=True)
    assert not circles, "import cycles (type-only imports count):\n" + "\n".join(circles)


@pytest.mark.parametrize("library", sorted(CONFINED))
def test_libraries_stay_in_their_module(library):
    allowed = CONFINED[library]
    bad = [f"{p.relative_to(ROOT)}:{line}: {imp}" for p in _sources() for line, imp in _imports(p)
           if imp.split(".")[0] == library
           and not any(_module_name(p) == a or _module_name(p).startswith(a + ".") for a in allowed)]
    assert not bad, f"{library} may be imported only in {allowed}:\n" + "\n".join(bad)


def test_the_checker_sees_upward_imports(tmp_path, monkeypatch):
    """The checker itself: a planted upward, sideways and TYPE_CHECKING import are told apart."""
    pkg = tmp_path / "workbench"
    (pkg / "diagnostics").mkdir(parents=True)
    (tmp_path / "stereopatch" / "core").mkdir(parents=True)
    (tmp_path / "stereopatch" / "__init__.py").write_text("")
    (tmp_path / "stereopatch" / "core" / "__init__.py").write_text("")
    (tmp_path / "stereopatch" / "core" / "types.py").write_text("from workbench import session\n")
    (pkg / "__init__.py").write_text("")
    (pkg / "session.py").write_text("from .diagnostics import engine\n")
    (pkg / "record.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .session import S\n"
                                   "def f():\n    from .rollout import runner\n")
    (pkg / "rollout").mkdir()
    (pkg / "rollout" / "__init__.py").write_text("")
    (pkg / "rollout" / "runner.py").write_text("")
    (pkg / "diagnostics" / "__init__.py").write_text("")
    (pkg / "diagnostics" / "engine.py").write_text("import numpy\nfrom ..session import Session\n")
    monkeypatch.setattr(f"{__name__}.ROOT", tmp_path)
    _MODULES.clear()
    try:
        bad = upward_imports()
    finally:
        _MODULES.clear()
    text = "\n".join(bad)
    assert "stereopatch.core.types -> workbench.session (the library never imports the workbench)" in text
    assert "workbench.diagnostics.engine -> workbench.session (upward" in text
    assert "workbench.record -> workbench.rollout.runner (sideways" in text
    assert "workbench.record -> workbench.session" not in text  # annotation-only import
    assert "workbench.session -> workbench.diagnostics.engine" not in text  # downward
    assert len(bad) == 3, text


def test_the_checker_sees_type_only_circles(tmp_path, monkeypatch):
    """A circle closed only by a TYPE_CHECKING import is a circle; a package importing its submodule
    is not; a chain is not."""
    pkg = tmp_path / "workbench"
    (pkg / "viewer").mkdir(parents=True)
    (tmp_path / "stereopatch").mkdir()
    (tmp_path / "stereopatch" / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text("")
    (pkg / "viewer" / "__init__.py").write_text("from . import app\n")
    (pkg / "viewer" / "app.py").write_text("from . import panel\n")
    (pkg / "viewer" / "panel.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                                             "    from .app import ClientViewer\n")
    (pkg / "viewer" / "context.py").write_text("from .state import ViewState\n")
    (pkg / "viewer" / "state.py").write_text("")
    monkeypatch.setattr(f"{__name__}.ROOT", tmp_path)
    _MODULES.clear()
    _all_imports.cache_clear()
    try:
        with_types = import_circles(type_only=True)
        executed = import_circles(type_only=False)
        text = "\n".join(describe_circles(type_only=True))
    finally:
        _MODULES.clear()
        _all_imports.cache_clear()
    assert with_types == [["workbench.viewer.app", "workbench.viewer.panel"]], with_types
    assert executed == []
    assert "workbench/viewer/panel.py:3 (type-only)" in text, text


def test_no_module_imports_an_old_library_path():
    """The library's folders follow its layers; the old flat paths stay importable for one release
    (stereopatch.MOVED) but nothing of ours, tests and scripts included, uses them."""
    import stereopatch

    old = set(stereopatch.MOVED)
    files = _sources() + sorted((ROOT / "tests").rglob("*.py")) + sorted((ROOT / "scripts").rglob("*.py")) \
        + sorted((ROOT / "bench").rglob("*.py")) + sorted((ROOT / "studies").rglob("*.py"))
    bad = []
    for path in files:
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            bad += [f"{path.relative_to(ROOT)}:{node.lineno} {n}" for n in names if n in old]
    assert not bad, "old module paths (see stereopatch.MOVED):\n" + "\n".join(bad)


def test_an_old_library_path_is_the_moved_module_with_a_warning():
    import importlib
    import subprocess
    import sys

    code = ("import warnings, importlib\n"
            "with warnings.catch_warnings(record=True) as w:\n"
            "    warnings.simplefilter('always')\n"
            "    import stereopatch.evaluate as old\n"
            "import stereopatch.evaluation.evaluate as new\n"
            "assert old is new, (old, new)\n"
            "msgs = [str(x.message) for x in w if issubclass(x.category, DeprecationWarning)]\n"
            "assert any('stereopatch.evaluate moved to stereopatch.evaluation.evaluate' in m for m in msgs), msgs\n"
            "from stereopatch.checkpoint import load_policy\n"
            "from stereopatch.checkpoint.store import load_policy as lp\n"
            "assert load_policy is lp\n"
            "import stereopatch\n"
            "for o, n in stereopatch.MOVED.items():\n"
            "    assert importlib.util.find_spec(n) is not None, n\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert importlib.util.find_spec("stereopatch.nothing_here") is None


def _doc_rows(text: str, header: str) -> dict[str, set[str]]:
    """The rows of the Markdown table of docs/architecture.md under ``header``: first cell -> the
    backticked names of the row."""
    import re

    rows: dict[str, set[str]] = {}
    start = text.index(header)
    for line in text[start:].splitlines()[2:]:
        if not line.startswith("|"):
            break
        cells = line.strip("|").split("|")
        rows[cells[0].strip()] = set(re.findall(r"`([^`]+)`", "|".join(cells[1:])))
    return rows


def _named(component: str, names: set[str]) -> bool:
    """``component`` is among ``names`` in full, by its tail (``model.controls`` for
    ``stereopatch.model.controls``), or as the package of a named module."""
    return any(component == n or component.endswith("." + n) or n.startswith(component + ".")
               or n.startswith(component.split(".", 1)[-1] + ".") for n in names)


def test_the_docs_layer_table_names_every_component_in_its_layer():
    text = (ROOT / "docs" / "architecture.md").read_text()
    rows = _doc_rows(text, "| layer (lowest first) | components | may import |")
    assert list(rows) == [name for name, _, _ in LAYERS]
    missing = [f"{layer}: {c}" for layer, comps, _ in LAYERS for c in comps
               if c not in OURS and not _named(c, rows[layer])]
    assert not missing, "docs/architecture.md's layer table lacks:\n" + "\n".join(missing)


def test_the_docs_name_every_old_library_path_and_its_new_one():
    """Each old path of stereopatch.MOVED is in the docs' old -> new table, on a row whose new cell
    names the folder it moved to."""
    import re

    import stereopatch

    text = (ROOT / "docs" / "architecture.md").read_text()
    rows = []
    for line in text[text.index("| old path | new path |"):].splitlines()[2:]:
        if not line.startswith("|"):
            break
        old_cell, new_cell = line.strip("|").split("|")[:2]
        rows.append((set(re.findall(r"`([^`]+)`", old_cell)), new_cell))
    missing = []
    for old, new in stereopatch.MOVED.items():
        tail = old.removeprefix("stereopatch.")
        folder = new.rpartition(".")[0]
        if not any((old in names or tail in names) and folder in new_cell for names, new_cell in rows):
            missing.append(f"{old} -> {new}")
    assert not missing, "docs/architecture.md's old path table lacks:\n" + "\n".join(missing)
