"""Small facts about recorded episodes that several layers of the workbench need.

Pure helpers (no model, no UI): which action dimensions are end-effector positions. They sit below
the diagnostics engine, the recorder and the front ends, so each of those may use them.
"""

from __future__ import annotations

from typing import Sequence


def xyz_dims(names: Sequence[str] | None) -> list[int] | None:
    """Indices of the x, y, z action dimensions (world metres) among the action ``names`` (any
    case), or None when the actions are not end-effector positions."""
    low = [str(n).lower() for n in (names or [])]
    if all(k in low for k in ("x", "y", "z")):
        return [low.index("x"), low.index("y"), low.index("z")]
    return None
