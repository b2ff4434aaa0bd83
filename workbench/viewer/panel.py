"""The little protocol every viewer panel follows."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from .app import ClientViewer
    from .state import ViewState

NONE = "(none)"
BLANK = np.full((8, 8, 3), 255, np.uint8)


class Panel:
    """A panel builds its GUI in ``__init__`` (inside its tab) and redraws in :meth:`update` for each
    dirty part it lists in ``parts``; :meth:`empty` clears it when nothing is loaded."""

    parts: frozenset[str] = frozenset()
    during_playback: bool = False  # drawn while playing (else only once playback stops)

    def update(self, v: "ClientViewer", part: str, st: "ViewState") -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def empty(self, v: "ClientViewer") -> None:
        pass


def options(names: list[str]) -> list[str]:
    """Dropdown options: viser needs at least one."""
    return list(names) if names else [NONE]


def md_table(header: list[str], rows: list[list[Any]]) -> str:
    """A markdown table; floats get 4 significant digits."""

    def f(x: Any) -> str:
        if isinstance(x, float):
            return "—" if not np.isfinite(x) else f"{x:.4g}"
        return str(x)

    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(f(x) for x in r) + " |" for r in rows]
    return "\n".join(out)


def id_prefix(ids: list[str]) -> str:
    """The folder part ``root:`` shared by every episode id in ``ids`` ('' if they differ): tables
    show ids without it so that an id never wraps over several lines."""
    roots = {i.split(":", 1)[0] for i in ids if ":" in i}
    return f"{roots.pop()}:" if len(roots) == 1 and all(":" in i for i in ids) else ""
