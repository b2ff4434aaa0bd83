"""Studies panel: a study's table and its plots (an interactive plotly figure, ``plots.study_figure``:
hover for k/n and the interval, a legend entry per variant); a cell's evaluation episodes with outcome and failure
class; opening one loads the cell's policy and that episode in the viewer (engine:
``workbench/studies.py``), so a held-out failure is two clicks from its attention maps and swaps."""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

from ..errors import SessionError
from . import plots
from .panel import NONE, Panel, md_table, options

if TYPE_CHECKING:
    from .context import PanelContext
    from .state import ViewState


PLOT_TITLE = "Success vs coverage; seen vs held-out (95% intervals)"


OPEN_LABEL = "Open this episode with the cell's policy"


def _cell_text(x: object) -> str:
    """Text read from a (possibly damaged) file, safe inside a markdown table cell."""
    return str(x).replace("\\", "\\\\").replace("|", "\\|").replace("<", "&lt;").replace("\n", " ")


class StudiesPanel(Panel):
    parts = frozenset()

    def __init__(self, v: "PanelContext"):
        gui = v.gui
        self.v = v
        self.lib = getattr(v.app, "studies", None)
        names = self.lib.names() if self.lib else []
        self.study = gui.add_dropdown("Study", options(names), initial_value=options(names)[0])
        self.table = gui.add_markdown("No study registered: start with `workbench serve --study DIR`."
                                      if not names else "")
        self.plot = v.plots.add(PLOT_TITLE, aspect=1.0)
        self.cell = gui.add_dropdown("Cell", [NONE])
        self.listing = gui.add_markdown("")
        self.index = gui.add_number("Evaluation episode (index)", 0, min=0, max=1_000_000, step=1)
        self.open = gui.add_button(OPEN_LABEL, disabled=True)  # enabled for a cell whose policy is there
        self.msg = gui.add_markdown("")
        self._keys: dict[str, str] = {}

        @self.study.on_update
        def _(_) -> None:
            threading.Thread(target=self.show_study, daemon=True, name="studies-panel").start()

        @self.cell.on_update
        def _(_) -> None:
            self.show_cell()

        @self.open.on_click
        def _(_) -> None:
            threading.Thread(target=self.open_episode, daemon=True, name="studies-open").start()

        if names:
            threading.Thread(target=self.show_study, daemon=True, name="studies-panel").start()

    def show_study(self) -> None:
        name = self.study.value
        if self.lib is None or name == NONE:
            return
        try:
            rep = self.lib.report(name)
        except SessionError as e:
            self.table.content = f"**cannot read the study:** {e}"
            return
        rows = []
        for c in rep["cells"]:
            s = c["splits"]
            rates = [f"{s[k]['successes']}/{s[k]['episodes']}" for k in ("seen", "heldout", "all") if k in s]
            rows.append([c["name"], *rates])
        split = bool(rep["cells"]) and "seen" in rep["cells"][0]["splits"]
        header = ["cell", "seen", "held-out", "all"] if split else ["cell", "success"]
        damaged = rep.get("damaged") or []
        text = (f"**{rep['name']}** ({rep['task']}): {len(rep['cells'])} finished, "
                f"{len(rep['unfinished'])} unfinished" + (f", {len(damaged)} damaged" if damaged else "") + "\n\n"
                + (md_table(header, rows) if rows else ""))
        if damaged:  # left out of the table; the reason says what to repair
            text += "\n\n**Damaged cells** (left out):\n\n" + md_table(
                ["cell", "reason"], [[_cell_text(d.get("name") or d["key"]), _cell_text(d["reason"])] for d in damaged])
        self.table.content = text
        self._keys = {c["name"]: c["key"] for c in rep["cells"]}
        self.cell.options = options(list(self._keys))
        self.cell.value = options(list(self._keys))[0]
        if rep["cells"]:
            self.v.plots.show(self.plot, lambda: plots.study_figure(rep))
        else:
            self.v.plots.clear(self.plot, "no finished cell to plot yet")
        self.show_cell()

    def show_cell(self) -> None:
        key = self._keys.get(self.cell.value)
        if self.lib is None or key is None:
            self.listing.content = ""
            self._allow_open("pick a study with a finished cell first")
            return
        try:
            d = self.lib.episodes(self.study.value, key)
            refusal = self.lib.open_refusal(self.study.value, key)
        except SessionError as e:
            self.listing.content = f"**cannot read the cell:** {e}"
            self._allow_open(str(e))
            return
        self._allow_open(refusal)
        rows = [[e["index"], e["seed"], e["split"] or "-", e["kind"] or "-",
                 "success" if e["success"] else e["failure"], "yes" if e["recorded"] else "no"]
                for e in d["episodes"]]
        note = "" if refusal is None else "\n\n*This cell's policy is not in the study folder: its episodes cannot be opened.*"
        self.listing.content = (f"**{d['name']}**: {sum(e['success'] for e in d['episodes'])}/{len(d['episodes'])} "
                                f"successes{note}\n\n" + md_table(["index", "seed", "split", "kind", "outcome",
                                                                   "recorded"], rows))

    def _allow_open(self, refusal: str | None) -> None:
        """Open enabled, or disabled with the reason shown under it (``refusal``)."""
        self.open.disabled = refusal is not None
        self.msg.content = "" if refusal is None else f"**Open is disabled:** {refusal}"

    def open_episode(self) -> None:
        key = self._keys.get(self.cell.value)
        if self.lib is None or key is None:
            self.msg.content = "Pick a study and a cell first."
            return
        self.msg.content = f"opening episode {int(self.index.value)} of {self.cell.value} ..."
        try:
            out = self.lib.open_episode(self.v.session, self.study.value, key, int(self.index.value))
        except SessionError as e:
            self.msg.content = f"**cannot open:** {e}"
            return
        self.v.app.refresh_all()
        self.v.request("lists")
        self.v.switch(policy=out["policy"], episode=out["episode"])
        how = "recorded again now" if out["rerun"] else "recorded"
        same = "" if out["outcome_matches"] else " (**its outcome differs from the study's record**)"
        link = self.v.view_link(policy=out["policy"], episode=out["episode"], frame=0)
        self.msg.content = (f"opened **{out['episode']}** with policy **{out['policy']}** ({how}{same}); "
                            f"see the Attention, Swaps and Support tabs · [link to this view]({link})")

    def update(self, v: "PanelContext", part: str, st: "ViewState") -> None:  # no per-frame drawing
        pass
