"""Data panel: load further policies / episodes (paths inside the data roots), export the episode to a
rerun ``.rrd`` recording, links to the landing page, the API docs and rerun's web viewer."""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

from ..errors import SessionError
from .panel import Panel

if TYPE_CHECKING:
    from .context import PanelContext
    from .state import ViewState


class DataPanel(Panel):
    parts = frozenset({"lists"})

    def __init__(self, v: "PanelContext"):
        gui = v.gui
        self.v = v
        self.links = gui.add_markdown("")
        self.path = gui.add_text("Path (inside a data root)", "")
        self.load_policy = gui.add_button("Load policy checkpoint")
        self.load_eps = gui.add_button("Load episode folder")
        self.msg = gui.add_markdown("")
        self.unloadable = gui.add_markdown("")  # policies listed but not loadable, with the reason
        self.export = gui.add_button("Export this episode to rerun (.rrd)")
        self.export_msg = gui.add_markdown("")

        @self.load_policy.on_click
        def _(_) -> None:
            self._load("policy")

        @self.load_eps.on_click
        def _(_) -> None:
            self._load("episodes")

        @self.export.on_click
        def _(_) -> None:
            threading.Thread(target=self._export, daemon=True, name="viewer-export").start()

    def _load(self, what: str) -> None:
        p = self.path.value.strip()
        try:
            if what == "policy":
                n = self.v.session.add_policy(p)
                self.msg.content = f"policy **{n}** registered (it loads on first use)"
            else:
                ids = self.v.session.add_episodes(p)
                self.msg.content = f"{len(ids)} episode(s) registered"
        except SessionError as e:
            self.msg.content = f"**cannot load:** {e}"
            return
        self.v.app.refresh_all()

    def _export(self) -> None:
        st = self.v.state
        if st.episode is None:
            self.export_msg.content = "No episode loaded."
            return
        self.export.disabled = True
        self.export_msg.content = "exporting ..."
        try:
            rec = self.v.session.export_recording(st.policy, st.episode, patch=st.patch)
            ln = self.v.app.links()
            base, q = ln.get("api", ""), ln.get("query", "")
            self.export_msg.content = (f"wrote {rec['frames']} frames ({rec['bytes'] / 1e6:.2f} MB): "
                                       f"[download {rec['id']}.rrd]({base}/api/recordings/{rec['id']}.rrd{q}) · "
                                       f"[open in rerun's web viewer]({base}/api/recordings/{rec['id']}/viewer{q})")
        except Exception as e:  # noqa: BLE001 - shown in the panel
            self.export_msg.content = f"**export failed:** {e}"
        finally:
            self.export.disabled = False

    def update(self, v: "PanelContext", part: str, st: "ViewState") -> None:
        bad = [v.session.policy_entry(n) for n in v.session.policy_names()
               if n not in v.session.loadable_policy_names()]
        self.unloadable.content = "\n\n".join(f"**{e.name}** cannot be loaded: {e.error}" for e in bad)
        ln = v.app.links()
        if not ln:
            self.links.content = ""
            return
        q = ln.get("query", "")
        roots = ", ".join(f"`{r}`" for r in v.session.data_roots)
        self.links.content = (f"[landing page]({ln['api']}/{q}) · [API docs]({ln['api']}/docs{q}) · "
                              f"[recordings]({ln['api']}/api/recordings{q})\n\nData roots: {roots}")

    def empty(self, v: "PanelContext") -> None:
        self.update(v, "lists", v.state)
