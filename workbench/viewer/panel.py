"""The little protocol every viewer panel follows."""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING, Any, Callable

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


def start_saliency_timeline(panel: Any, on_error: Callable[[str], None], on_done: Callable[[], None],
                            thread_name: str) -> None:
    """Compute the saliency timeline of the viewer's current policy and episode on a thread of its
    own (the Timeline and Saliency tabs both offer it). ``panel`` has ``v``, a ``run`` button
    (disabled meanwhile) and a ``_running`` flag; a second start while one runs does nothing.
    ``on_error`` gets the message to show, ``on_done`` runs when the work ends either way."""
    v = panel.v
    st = v.state
    if panel._running or st.policy is None or st.episode is None:
        return
    panel._running = True
    panel.run.disabled = True
    name, eid = st.policy, st.episode

    def work() -> None:
        try:
            v.session.saliency_timeline(name, eid)
        except Exception as e:  # noqa: BLE001 - shown in the panel
            on_error(f"**timeline failed:** {e}")
        finally:
            panel._running = False
            panel.run.disabled = False
            on_done()

    threading.Thread(target=work, daemon=True, name=thread_name).start()
