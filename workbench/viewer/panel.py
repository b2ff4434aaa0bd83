"""The little protocol every viewer panel follows."""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

if TYPE_CHECKING:
    from .context import PanelContext
    from .state import ViewState

NONE = "(none)"
BLANK = np.full((8, 8, 3), 255, np.uint8)


class Panel:
    """A panel builds its GUI in ``__init__`` (inside its tab) and redraws in :meth:`update` for each
    dirty part it lists in ``parts``; :meth:`empty` clears it when nothing is loaded."""

    parts: frozenset[str] = frozenset()
    during_playback: bool = False  # drawn while playing (else only once playback stops)

    def update(self, v: "PanelContext", part: str, st: "ViewState") -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def empty(self, v: "PanelContext") -> None:
        pass


class Pictures:
    """The GUI pictures of one client's tabs. A picture in a tab the browser does not show is not
    drawn: the latest one waits as the function that draws it (not even built) and is drawn when its
    tab is shown (:meth:`open_tab`, on the render thread); a picture of the shown tab, or outside the
    tabs, is drawn at once. So a frame change draws and sends only what the user sees, and a tab
    shows the current frame as soon as it is opened. A markdown element registered with
    :meth:`add_text` is treated the same way by :meth:`text` (its text is not even built while its tab
    is hidden)."""

    def __init__(self, current_tab: Callable[[], str | None]):
        self.current_tab = current_tab
        self.building: str | None = None  # the tab whose panel is being built
        self._tab: dict[int, str | None] = {}  # id(handle) -> its tab (None: outside the tabs)
        self._pending: dict[int, tuple[Any, str, Callable[[], Any]]] = {}  # id(handle) -> (handle, attribute, fn)
        self._lock = threading.Lock()

    def add(self, gui: Any, *, label: str, format: str) -> Any:
        """A GUI picture (blank until drawn) in the tab being built."""
        h = gui.add_image(BLANK, label=label, format=format)
        self._tab[id(h)] = self.building
        return h

    def add_text(self, gui: Any, content: str = "") -> Any:
        """A GUI markdown element in the tab being built, whose text :meth:`text` sets."""
        h = gui.add_markdown(content)
        self._tab[id(h)] = self.building
        return h

    def shown(self, h: Any) -> bool:
        tab = self._tab.get(id(h))
        return tab is None or tab == self.current_tab()

    def show(self, h: Any, pic: "np.ndarray | Callable[[], np.ndarray]") -> None:
        """Show ``pic`` (a picture, or a function that draws it) in ``h``: now if its tab is shown, else
        when the tab is next shown."""
        self._put(h, "image", pic)

    def text(self, h: Any, content: "str | Callable[[], str]") -> None:
        """Set the text of ``h`` (from :meth:`add_text`) to ``content`` (a string, or a function that
        builds it): now if its tab is shown, else when the tab is next shown."""
        self._put(h, "content", content)

    def _put(self, h: Any, attr: str, value: Any) -> None:
        with self._lock:
            if not self.shown(h):
                self._pending[id(h)] = (h, attr, value if callable(value) else (lambda: value))
                return
            self._pending.pop(id(h), None)
        setattr(h, attr, value() if callable(value) else value)

    def deferred(self, h: Any) -> bool:
        """True while ``h`` waits for its tab (its ``image`` is older than what it will show)."""
        with self._lock:
            return id(h) in self._pending

    def open_tab(self, name: str) -> int:
        """Draw the pictures (and build the texts) of tab ``name`` that waited for it; returns how many."""
        with self._lock:
            todo = [(k, hp) for k, hp in self._pending.items() if self._tab.get(k) == name]
            for k, _ in todo:
                del self._pending[k]
        for _, (h, attr, fn) in todo:
            setattr(h, attr, fn())
        return len(todo)


class ShownAnalysis:
    """The primary policy's analysis of the frame being shown, as the panels read it: actions and
    attention from the forward pass (``Session.prediction``); ``saliency`` from the full analysis
    (``Session.analysis``: the backward pass), run the first time a panel reads it, so a frame change
    pays for the saliency only when a panel that shows it is drawn."""

    def __init__(self, session: Any, policy: str, episode: str, frame: int, base: Any):
        self._session, self._key, self._base = session, (policy, episode, int(frame)), base

    def __getattr__(self, name: str) -> Any:  # actions, actions_normalized, attention, trace, timing
        return getattr(self._base, name)

    @property
    def saliency(self) -> Any:
        if self._base.saliency is None:
            self._base = self._session.analysis(*self._key)
        return self._base.saliency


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
