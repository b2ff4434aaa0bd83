"""What a viewer panel may use of the viewer it draws in: :class:`PanelContext`.

Every panel (``panel.Panel`` and the modules beside it) is handed the viewer of one browser tab as
``v`` (``app.ClientViewer`` implements this protocol) and types it as :class:`PanelContext`, never as
the class: no panel imports ``app.py``, so the viewer's modules form no import circle, type hints
included, and a panel is typed against what it may use, not against the whole viewer:

- the connection: ``client`` (viser's handle of the tab), its ``gui`` and ``scene``, and ``app``
  (the part shared by every tab: the links to show, a refresh of every tab's lists);
- the data: ``session``, the shown frame's observation ``obs`` and its analysis ``analysis``
  (a ``panel.ShownAnalysis``, or None before the policy ran), ``grid`` (a policy's patch grid);
- the view and the selection: ``state`` (policy, episode, frame, selected patch and pixel, ...) and
  the ways to change it: ``update_state``, ``select_pixel``, ``switch``, ``jump``;
- drawing: ``request(*parts)`` (a redraw of those parts on the render thread), ``render_parts`` and
  ``last_part`` (the render in progress), ``plots`` and ``pictures`` (figures and pictures of the tabs,
  drawn when their tab is shown), ``popout`` (a floating window);
- clicks: ``pickable`` (a GUI picture whose clicks select a pixel), ``on_plot_click``;
- the few panels others forward to: ``attention`` and ``support`` take a clicked pixel, ``compare``
  holds the second policy's analysis, ``live_bar`` is the live run's status line above the tabs,
  ``scene3d`` hides the recorded episode's 3-D nodes while a live run is shown;
- playback bookkeeping: ``drawn`` (frames drawn while playing) and ``closed`` (the tab is gone).

``tests/app/test_viewer_context.py`` checks that panels use nothing else of ``v`` and that
``ClientViewer`` provides all of it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Callable, Protocol

if TYPE_CHECKING:
    import numpy as np

    from ..session import Session
    from .plots import Plots
    from .relay import Pick
    from .state import ViewState


class ViewerHandle(Protocol):
    """The server-wide viewer (``app.ViewerApp``) as a panel sees it."""

    session: Session
    studies: Any  # a workbench.studies.StudyLibrary for the Studies panel, or None

    def links(self) -> dict[str, str]:
        """The API / landing-page URLs shown in the Data tab."""

    def refresh_all(self) -> None:
        """Every tab reloads its policy and episode lists."""


class PictureBoard(Protocol):
    """The GUI pictures and texts of the tabs (``panel.Pictures``): drawn when their tab is shown."""

    def add(self, gui: Any, *, label: str, format: str) -> Any: ...

    def show(self, h: Any, pic: np.ndarray | Callable[[], np.ndarray]) -> None: ...

    def add_text(self, gui: Any, content: str = "") -> Any: ...

    def text(self, h: Any, content: str | Callable[[], str]) -> None: ...


class PixelTarget(Protocol):
    """A panel that takes a clicked reference-image pixel (attention: select it; support: a corner)."""

    def on_pixel(self, px: tuple[float, float]) -> None: ...


class RecordedScene(Protocol):
    """The 3-D panel: the recorded episode's nodes, hidden while a live run's layer is shown."""

    def show_recorded(self, shown: bool) -> None: ...


class Compared(Protocol):
    """The Compare panel: the second policy's analysis of the frame (None when there is none)."""

    analysis: Any


class PanelContext(Protocol):
    """What a panel may use of the viewer of its browser tab (see the module docstring)."""

    # the connection
    client: Any  # viser.ClientHandle
    gui: Any  # the client's viser GUI API
    scene: Any  # the client's viser scene API
    app: ViewerHandle
    # the data
    session: Session
    obs: Any  # the shown frame's Observation
    analysis: Any  # panel.ShownAnalysis of the shown frame, or None
    # the view
    state: ViewState
    # drawing
    plots: Plots
    pictures: PictureBoard
    render_parts: set[str]
    # other panels
    attention: PixelTarget
    support: PixelTarget
    compare: Compared
    scene3d: RecordedScene
    live_bar: Any  # rollout_panel.LiveBar: the live run's status line and e-stop banner, above the tabs
    # playback
    drawn: list[tuple[float, int]]

    @property
    def closed(self) -> bool:
        """True once the browser tab is gone (threads of its panels stop)."""

    def grid(self, policy: str | None = None) -> tuple[int, int] | None:
        """The patch grid ``(H_p, W_p)`` of ``policy`` (default: the primary one)."""

    def update_state(self, **changes: Any) -> None:
        """Change ``state`` fields (under the session lock)."""

    def request(self, *parts: str) -> None:
        """Redraw ``parts`` soon on the render thread (merged with pending requests)."""

    def last_part(self, part: str, among: tuple[str, ...]) -> bool:
        """True when ``part`` is the last of ``among`` drawn in the render in progress."""

    def select_pixel(self, px: tuple[float, float], note: str = "") -> None:
        """Select the patch under reference-image pixel ``px``."""

    def switch(self, *, policy: str | None = None, episode: str | None = None) -> None:
        """Change the primary policy and/or the episode (the selection carried over or reset)."""

    def jump(self, frame: int) -> None:
        """Go to ``frame`` of the current episode."""

    def view_link(self, **view: Any) -> str:
        """A deep link (``workbench/viewer/links.py``) to ``view`` on this page's viewer URL."""

    def popout(self, title: str, items: list[tuple[str, Any]]) -> None:
        """A floating window with ``items`` (label, picture) at twice their size."""

    def pickable(self, label: str, to_pixel: Callable[[Pick], tuple[float, float] | None]) -> None:
        """Clicks on the GUI picture labelled ``label`` select the pixel ``to_pixel(pick)``."""

    def on_plot_click(self, meta: str, fn: Callable[[Pick], None]) -> None:
        """Clicks on the figure whose ``layout.meta`` is ``meta`` call ``fn(pick)``."""
