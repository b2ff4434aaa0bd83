"""The panels' view of the viewer, ``workbench/viewer/context.PanelContext``, read on the source text:
every attribute a panel reads or sets on its viewer ``v`` (and on the parts of it the protocol types
with protocols of its own: ``v.app``, ``v.pictures``, ``v.attention``, ...) is declared there, and
``ClientViewer`` / ``ViewerApp`` (``workbench/viewer/app.py``) define every member declared. No
panel names ``ClientViewer`` in its types (the import circle through ``app.py`` is checked in
tests/core/test_layers.py)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from workbench.viewer import context, plots

VIEWER = Path(__file__).resolve().parents[2] / "workbench" / "viewer"


def _members(cls: type) -> set[str]:
    """The public names a class declares: annotated attributes, methods, properties."""
    names = set(getattr(cls, "__annotations__", {}))
    names |= {k for k, v in vars(cls).items() if not k.startswith("_") and (callable(v) or isinstance(v, property))}
    return names


def _panel_modules() -> list[Path]:
    """The viewer modules typed against the protocol (every module handed a viewer)."""
    return sorted(p for p in VIEWER.glob("*.py") if "PanelContext" in p.read_text() and p.name != "context.py")


def _viewer_uses(tree: ast.AST) -> dict[tuple[str, ...], set[str]]:
    """Attributes used on the viewer: ``{(): {names on v}, ("app",): {names on v.app}, ...}`` where the
    viewer is a name ``v`` or an attribute ``self.v`` / ``panel.v``; ``getattr(v.app, "x", ...)`` counts."""

    def path_of(node: ast.AST) -> tuple[str, ...] | None:
        """The attribute path below the viewer, () for the viewer itself, None when not the viewer."""
        if isinstance(node, ast.Name) and node.id == "v":
            return ()
        if isinstance(node, ast.Attribute) and node.attr == "v" and isinstance(node.value, ast.Name) \
                and node.value.id in ("self", "panel"):
            return ()
        if isinstance(node, ast.Attribute):
            below = path_of(node.value)
            return None if below is None else below + (node.attr,)
        return None

    uses: dict[tuple[str, ...], set[str]] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute):
            below = path_of(node.value)
            if below is not None and len(below) <= 1:
                uses.setdefault(below, set()).add(node.attr)
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in ("getattr", "hasattr") \
                and len(node.args) >= 2 and isinstance(node.args[1], ast.Constant):
            below = path_of(node.args[0])
            if below is not None and len(below) <= 1:
                uses.setdefault(below, set()).add(node.args[1].value)
    return uses


def _protocol_of(member: str) -> type | None:
    """The class ``PanelContext`` declares ``member`` as, where it is a class the test can list."""
    ann = context.PanelContext.__annotations__.get(member)
    if ann is None:
        return None
    cls = getattr(context, ann, None)
    if isinstance(cls, type) and cls.__module__ == context.__name__:
        return cls
    return {"Plots": plots.Plots}.get(ann)


def _defined(cls_name: str) -> set[str]:
    """What class ``cls_name`` of app.py defines: methods, properties and every ``self.x`` it assigns."""
    tree = ast.parse((VIEWER / "app.py").read_text())
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == cls_name)
    names = {n.name for n in cls.body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))}
    for node in ast.walk(cls):
        targets = node.targets if isinstance(node, ast.Assign) else [node.target] \
            if isinstance(node, (ast.AnnAssign, ast.AugAssign)) else []
        for t in targets:
            for e in (t.elts if isinstance(t, ast.Tuple) else [t]):
                if isinstance(e, ast.Attribute) and isinstance(e.value, ast.Name) and e.value.id == "self":
                    names.add(e.attr)
    return names


def test_the_panels_and_their_types():
    mods = {p.name for p in _panel_modules()}
    # every module that builds a panel from the viewer (the class with ``__init__(self, v)``)
    expected = {"attention.py", "compare.py", "controls.py", "data.py", "images.py", "latency.py", "panel.py",
                "probes.py", "rollout_panel.py", "saliency.py", "scene3d.py", "studies.py", "support.py", "swaps.py",
                "timeline.py"}
    assert expected <= mods, sorted(expected - mods)
    for p in _panel_modules():
        assert "ClientViewer\"" not in p.read_text() and "import ClientViewer" not in p.read_text(), p.name


@pytest.mark.parametrize("path", _panel_modules(), ids=lambda p: p.name)
def test_a_panel_uses_only_what_the_context_declares(path):
    uses = _viewer_uses(ast.parse(path.read_text()))
    top = _members(context.PanelContext)
    assert uses.get((), set()) <= top, f"{path.name} uses {sorted(uses[()] - top)} of the viewer: " \
        "declare them in workbench/viewer/context.PanelContext (or do without)"
    for (member,), names in ((k, v) for k, v in uses.items() if k):
        proto = _protocol_of(member)
        if proto is None:
            continue  # typed Any (viser's gui, scene, client) or a plain value (state, obs, ...)
        assert names <= _members(proto), f"{path.name} uses v.{member}.{sorted(names - _members(proto))}, " \
            f"not in {proto.__name__}"


def test_the_viewer_provides_the_context():
    missing = _members(context.PanelContext) - _defined("ClientViewer")
    assert not missing, f"ClientViewer lacks {sorted(missing)} of PanelContext"
    missing = _members(context.ViewerHandle) - _defined("ViewerApp")
    assert not missing, f"ViewerApp lacks {sorted(missing)} of ViewerHandle"


def test_the_checker_sees_an_undeclared_use():
    tree = ast.parse("class P:\n    def __init__(self, v):\n        self.v = v\n        v.gui.add_text('a')\n"
                     "    def go(self):\n        self.v._cond.notify()\n        getattr(self.v.app, 'studies', None)\n"
                     "        self.v.app.server.stop()\n")
    uses = _viewer_uses(tree)
    assert uses[()] == {"gui", "_cond", "app"}
    assert uses[("app",)] == {"studies", "server"}
    assert not uses[()] <= _members(context.PanelContext)  # _cond is the viewer's own
    assert "server" not in _members(context.ViewerHandle)
    assert "add_text" in uses[("gui",)] and _protocol_of("gui") is None
