"""Attention panel: for the clicked RGB patch, the cross-attention maps of every block and head over
the depth cells, head statistics (normalised entropy, mean distance, self and 3x3 mass, peak), the
relative-bias tables and bias maps; the attended depth cells are highlighted in 3-D (scene3d)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .. import imaging
from .panel import BLANK, Panel, md_table

if TYPE_CHECKING:
    from .app import ClientViewer
    from .state import ViewState

MEAN = "mean over heads"


class AttentionPanel(Panel):
    parts = frozenset({"analysis", "patch"})

    def __init__(self, v: "ClientViewer"):
        gui = v.gui
        self.v = v
        self.where = gui.add_markdown("Click the RGB image in the 3-D view (on the camera's image plane).")
        self.maps = gui.add_image(BLANK, label="Attention maps", format="png")
        self.sel = gui.add_dropdown("3-D highlight", ["block 0, " + MEAN], initial_value="block 0, " + MEAN)
        self.stats = gui.add_markdown("")
        self.bias = gui.add_image(BLANK, label="Relative-bias maps B[p, :]", format="png")
        self.tables = gui.add_image(BLANK, label="Bias tables b_row / b_col", format="png")
        self._choices: list[tuple[int, int | None]] = [(0, None)]
        self._tables_key: str | None = None
        self._bias_key: tuple | None = None

        @self.sel.on_update
        def _(_) -> None:
            try:
                i = list(self.sel.options).index(self.sel.value)
            except ValueError:
                return
            block, head = self._choices[i]
            v.update_state(attn_block=block, attn_head=head)
            v.request("patch")

    def on_pixel(self, px: tuple[float, float]) -> None:
        grid = self.v.grid()
        if grid is None or self.v.obs is None:
            return
        self.v.update_state(patch=self.v.scene3d.patch_of(px, grid), pixel=px)
        self.v.request("patch")

    def update(self, v: "ClientViewer", part: str, st: "ViewState") -> None:
        a = v.analysis
        if a is None:
            self.empty(v)
            return
        b = a.attention
        if b is None:
            self.where.content = (f"Policy **{st.policy}** has no cross-attention (perception variant "
                                  f"`{v.session.policy_entry(st.policy).info.get('perception', {}).get('variant')}`): "
                                  "only StereoPatch fusion has attention maps.")
            self.maps.image = self.bias.image = self.tables.image = BLANK
            self.stats.content = ""
            return
        if part == "analysis":
            choices = [(l, None) for l in range(b.blocks)] + [(l, h) for l in range(b.blocks) for h in range(b.heads)]
            labels = [f"block {l}, {MEAN}" if h is None else f"block {l}, head {h}" for l, h in choices]
            if labels != list(self.sel.options):
                self._choices = choices
                self.sel.options = labels
            if self._tables_key != st.policy:
                self.tables.image = self.table_plot(b)
                self._tables_key = st.policy
            return
        patch = st.patch
        if patch is None:
            patch = (b.grid[0] // 2, b.grid[1] // 2)
            v.update_state(patch=patch)
        r, c = patch
        pa = b.patch(r, c)
        labels = [f"b{l} h{h}" for l in range(b.blocks) for h in range(b.heads)]
        self.maps.image = imaging.mosaic(pa.maps.reshape(-1, *b.grid), labels, cell_px=max(2, 160 // b.grid[1]),
                                         cols=b.heads, marker=(r, c), title=f"patch ({r}, {c}) -> depth cells")
        if self._bias_key != (st.policy, r, c):  # the bias depends on the patch, not on the frame
            self.bias.image = imaging.mosaic(pa.bias, [f"block {l}" for l in range(b.blocks)],
                                             cell_px=max(2, 160 // b.grid[1]), cols=b.blocks, cmap="turbo",
                                             marker=(r, c))
            self._bias_key = (st.policy, r, c)
        rows = [[s.block, s.head, s.entropy, s.mean_distance, s.self_mass, s.neighbourhood_mass,
                 f"({s.peak_cell[0]}, {s.peak_cell[1]})", s.peak_weight] for s in pa.stats]
        self.stats.content = md_table(["block", "head", "entropy", "dist", "self", "3x3", "peak", "w"], rows) + \
            "\n\nentropy normalised (1 = uniform); dist = mean attention distance in cells"
        px = f" at pixel ({st.pixel[0]:.0f}, {st.pixel[1]:.0f})" if st.pixel else ""
        self.where.content = f"RGB patch **({r}, {c})**{px} on the {b.grid[0]}x{b.grid[1]} grid, frame {st.frame}."

    @staticmethod
    def table_plot(b) -> np.ndarray:
        H_p, W_p = b.grid
        plots = []
        for name, tab, n in (("b_row[dy]", b.b_row, H_p), ("b_col[dx]", b.b_col, W_p)):
            x = np.arange(-(n - 1), n)
            series = [(f"block {l}", x, tab[l]) for l in range(len(tab))]
            plots.append(imaging.line_plot(series, size=(150, 380), title=name, xlabel="offset (cells)"))
        return imaging.stacked(plots)

    def empty(self, v: "ClientViewer") -> None:
        self._tables_key = self._bias_key = None
        self.maps.image = self.bias.image = self.tables.image = BLANK
        self.stats.content = ""
