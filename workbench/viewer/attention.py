"""Attention panel: for the clicked RGB patch, the cross-attention maps of every block and head over
the depth cells (with a colour bar of the attention weight; one scale shared across heads, blocks
and the Compare tab's policies, each map its own, or fixed 0 to 1), the chosen block/head drawn over
the RGB and depth images, head statistics (normalised entropy, mean distance, self and 3x3 mass,
peak), the relative-bias maps (a diverging blue - white - red map centred on 0, limits +-max|bias|)
and tables (plotly); the attended depth cells are highlighted in 3-D (scene3d). The 3-D cloud shows
its RGB colours unless *Attention on the point cloud* is ticked: then every point takes its depth
cell's weight of the chosen block/head in the colours and on the scale of the picture over RGB and
depth (:func:`highlight` is that one definition, for this panel and the scene), with the colour bar
and legend of that overlay under the box; the three most attended cells are listed with their
weight and depth."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .. import imaging
from . import relay, saving
from .panel import BLANK, Panel, md_table

if TYPE_CHECKING:
    from .context import PanelContext
    from .state import ViewState

MEAN = "mean over heads"
SHARED, OWN, FIXED = "shared: heads, blocks, policies", "each map its own", "fixed: 0 to 1"
SCALES = (SHARED, OWN, FIXED)
ATT_UNIT = "attention weight (sums to 1)"
OVER_LABEL = "Attention over the RGB and depth images (click to pick a patch)"
OVER_FONT = imaging.font_scale(imaging.TITLE_PX)
OVER_SCALE, OVER_GAP = 2, 8  # layout of that picture (the click mapping uses it): two title lines on top
OVER_TOP = 2 * imaging.line_height(OVER_FONT) + 4
CMAP = "viridis"  # the attention weight's colour map: maps, the picture over RGB/depth, the point cloud
CLOUD_LABEL = "Attention on the point cloud"
CLOUD_NOTE = ("Off: the 3-D cloud shows its RGB colours. On: each point takes the weight of its depth cell "
              "(the cell its pixel lies in) for the highlighted block/head, in the colours and on the scale "
              "of the picture above (colour bar below).")
CLOUD_LEGEND = "3-D point cloud colours (attention on the point cloud)"
BIAS_CMAP = "diverging"  # the relative bias is signed: blue < 0 < red, white at 0
BIAS_UNIT = "bias (logit)"
NO_CLOUD_NOTE = "This policy has no cross-attention: there is no attention to colour the point cloud with."


def scale_range(mode: str, maps: list[np.ndarray]) -> tuple[float, float] | None:
    """The colour range of ``mode`` over ``maps`` (None: each map its own)."""
    if mode == FIXED:
        return 0.0, 1.0
    if mode == OWN:
        return None
    hi = max((float(np.nanmax(m)) for m in maps if np.size(m)), default=1.0)
    return 0.0, hi if hi > 0 else 1.0


def upsample_cells(m: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """A ``(H_p, W_p)`` cell map as an ``(H, W)`` image (each pixel its cell's value)."""
    rows, cols = pixel_cells(np.arange(hw[0]), np.arange(hw[1]), hw, m.shape)
    return m[rows][:, cols]


def pixel_cells(v: np.ndarray, u: np.ndarray, hw: tuple[int, int],
                grid: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The cell ``(row, col)`` of integer pixels ``(u, v)`` of an ``hw`` image on ``grid``, as the
    pictures of this panel draw cells: ``row = v H_p // H``, ``col = u W_p // W``."""
    H, W = hw
    rows = np.minimum((np.asarray(v, np.int64) * grid[0]) // H, grid[0] - 1)
    cols = np.minimum((np.asarray(u, np.int64) * grid[1]) // W, grid[1] - 1)
    return rows, cols


@dataclass
class Highlight:
    """The attention the panel highlights: ``weights (H_p, W_p)`` of query patch ``patch`` over the
    depth cells for ``block`` and ``head`` (None: the mean over the block's heads), drawn through
    :data:`CMAP` from ``lo`` to ``hi`` (the colour bar of the picture over RGB and depth); ``vrange``
    is the scale mode's range (None: each map its own)."""

    patch: tuple[int, int]
    grid: tuple[int, int]
    block: int
    head: int | None
    weights: np.ndarray
    lo: float
    hi: float
    vrange: tuple[float, float] | None
    maps: np.ndarray  # (L, heads, H_p, W_p) of the patch

    @property
    def what(self) -> str:
        return f"block {self.block}, " + (MEAN if self.head is None else f"head {self.head}")

    def colors(self, weights: np.ndarray) -> np.ndarray:
        """``weights (N,)`` as ``(N, 3) uint8`` colours of this highlight's colour bar."""
        return imaging.colormap(np.asarray(weights, np.float64)[None, :], self.lo, self.hi, CMAP)[0]


def highlight(v: "PanelContext", st: "ViewState") -> Highlight | None:
    """The highlighted attention of the selected patch for the client's state, or None (no analysis,
    no cross-attention, no patch on the grid)."""
    a = v.analysis
    b = None if a is None else a.attention
    patch = st.patch
    if b is None or patch is None or not (0 <= patch[0] < b.grid[0] and 0 <= patch[1] < b.grid[1]):
        return None
    r, c = patch
    own = b.maps(r, c)
    maps = [own]
    other = v.compare.analysis if st.compare and st.scale == SHARED else None
    if other is not None and other.attention is not None and st.pixel is not None and v.obs is not None:
        from stereopatch.core.geometry import pixel_to_cell

        rr, cc = pixel_to_cell(st.pixel[0], st.pixel[1], v.obs.rgb.shape[:2], other.attention.grid)
        maps.append(other.attention.maps(int(rr), int(cc)))  # one scale with the compared policy
    vr = scale_range(st.scale, maps)
    block = min(st.attn_block, b.blocks - 1)
    head = None if st.attn_head is None else min(st.attn_head, b.heads - 1)
    m = own[block].mean(0) if head is None else own[block, head]
    lo, hi = vr if vr is not None else (0.0, max(float(m.max()), 1e-12))
    return Highlight(patch=(r, c), grid=b.grid, block=block, head=head, weights=m, lo=float(lo), hi=float(hi),
                     vrange=vr, maps=own)


class AttentionPanel(Panel):
    parts = frozenset({"analysis", "patch"})

    def __init__(self, v: "PanelContext"):
        gui = v.gui
        self.v = v
        self.where = gui.add_markdown("Click the RGB image (Images tab, or the camera's image plane in 3-D).")
        self.scale = gui.add_dropdown("Colour scale", list(SCALES), initial_value=v.state.scale)
        pics = v.pictures  # drawn when the tab is shown (panel.Pictures)
        self.maps = pics.add(gui, label="Attention maps", format="png")
        self.save = pics.add_text(gui)  # the highlighted map and the head table as files (saving.py)
        self.sel = gui.add_dropdown("Highlight", ["block 0, " + MEAN], initial_value="block 0, " + MEAN)
        self.over = pics.add(gui, label=OVER_LABEL, format="png")  # exact colours of the bar
        v.pickable(OVER_LABEL, self._over_pixel)
        self.cloud = gui.add_checkbox(CLOUD_LABEL, v.state.attn_cloud)
        self.cloud_note = gui.add_markdown(CLOUD_NOTE)
        self.cloud_key = pics.add(gui, label=CLOUD_LEGEND, format="png")  # the overlay's colour bar and legend
        self.cloud_key.visible = bool(v.state.attn_cloud)
        self.top = pics.add_text(gui)  # built when the tab is shown, like the pictures
        self._depth_key: tuple | None = None
        self._depths: np.ndarray | None = None
        self.stats = pics.add_text(gui)
        self.bias = pics.add(gui, label="Relative-bias maps B[p, :]", format="png")
        self.tables = v.plots.add("Bias tables b_row / b_col", aspect=0.75)
        self.pop = gui.add_button("Pop out the maps at full size")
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

        @self.cloud.on_update
        def _(_) -> None:
            v.update_state(attn_cloud=bool(self.cloud.value))
            self.cloud_key.visible = bool(self.cloud.value)
            v.request("patch")

        @self.scale.on_update
        def _(_) -> None:
            v.update_state(scale=self.scale.value)
            v.request("patch", "compare")

        @self.pop.on_click
        def _(_) -> None:
            v.popout("Attention", [("Attention maps", self.maps.image), ("Attention over RGB and depth", self.over.image),
                                   ("Relative-bias maps", self.bias.image)])

    def _over_pixel(self, p) -> tuple[float, float] | None:
        obs = self.v.obs
        if obs is None:
            return None
        hw = obs.rgb.shape[:2]
        top = OVER_TOP + (0 if p.y < OVER_TOP + hw[0] * OVER_SCALE + OVER_GAP / 2 else hw[0] * OVER_SCALE + OVER_GAP)
        return relay.image_pixel(p.x, p.y, (0, top), OVER_SCALE, hw)

    def on_pixel(self, px: tuple[float, float], where: str = "3-D image plane") -> None:
        self.v.select_pixel(px, note=f"clicked on the {where}")

    def update(self, v: "PanelContext", part: str, st: "ViewState") -> None:
        a = v.analysis
        if a is None:
            self.empty(v)
            return
        b = a.attention
        if b is None:
            from workbench.diagnostics.contract import Capability  # the contract's one line: why it has none

            d = v.session.diagnosable(st.policy)
            why = ("its forward pass captured no attention map on this frame" if Capability.ATTENTION in d.capabilities()
                   else d.lacks(Capability.ATTENTION))
            self.where.content = f"Policy **{st.policy}** lacks {Capability.ATTENTION.value}: {why}."
            self._blank(v, self.maps, self.bias, self.over)
            v.plots.clear(self.tables)
            self._no_text(v)
            self.cloud.disabled = True
            self.cloud_note.content = NO_CLOUD_NOTE
            self.cloud_key.visible = False
            return
        self.cloud.disabled = False
        self.cloud_note.content = CLOUD_NOTE
        self.cloud_key.visible = bool(st.attn_cloud)
        if part == "analysis":
            choices = [(l, None) for l in range(b.blocks)] + [(l, h) for l in range(b.blocks) for h in range(b.heads)]
            labels = [f"block {l}, {MEAN}" if h is None else f"block {l}, head {h}" for l, h in choices]
            if labels != list(self.sel.options):
                self._choices = choices
                self.sel.options = labels
            if self._tables_key != st.policy:
                v.plots.bias_tables(self.tables, b.b_row, b.b_col)
                self._tables_key = st.policy
            return
        patch = st.patch
        if patch is None or not (0 <= patch[0] < b.grid[0] and 0 <= patch[1] < b.grid[1]):
            self.where.content = "No patch selected: click the RGB image (Images tab or the 3-D image plane)."
            self._blank(v, self.maps)
            self._no_text(v)
            return
        r, c = patch
        pa = b.patch(r, c)
        labels = [f"block {l} head {h}" for l in range(b.blocks) for h in range(b.heads)]
        hl = highlight(v, st)
        vr = hl.vrange
        cols = b.heads
        # the mosaic as wide as the column shows it (tiles, their bars or one bar on the right)
        cell = max(2, (imaging.DISPLAY_W - 12 - (76 * cols if vr is None else 110)) // (cols * b.grid[1]))
        obs = v.obs
        v.pictures.show(self.maps, lambda: imaging.mosaic(
            pa.maps.reshape(-1, *b.grid), labels, cell_px=cell, cols=cols, marker=(r, c),
            title=f"patch ({r}, {c}) -> depth cells", unit=ATT_UNIT, vrange=vr))
        v.pictures.show(self.over, lambda: self.overlay_picture(obs, hl.weights, vr, hl.what, (r, c), b.grid))
        if st.attn_cloud:
            v.pictures.show(self.cloud_key, lambda: self.cloud_legend(hl))
        v.pictures.text(self.top, lambda: self.top_cells(obs, st, hl))
        v.pictures.text(self.save, lambda: self.save_links(v, st, hl))
        if self._bias_key != (st.policy, r, c):  # the bias depends on the patch, not on the frame
            v.pictures.show(self.bias, lambda: imaging.mosaic(
                pa.bias, [f"block {l}" for l in range(b.blocks)],
                cell_px=max(2, (imaging.DISPLAY_W - 12 - 110) // (b.blocks * b.grid[1])),
                cols=b.blocks, cmap=BIAS_CMAP, marker=(r, c), shared_scale=True, unit=BIAS_UNIT))
            self._bias_key = (st.policy, r, c)
        v.pictures.text(self.stats, lambda: self.stats_table(pa.stats))
        px = f" at pixel ({st.pixel[0]:.0f}, {st.pixel[1]:.0f})" if st.pixel else ""
        self.where.content = f"RGB patch **({r}, {c})**{px} on the {b.grid[0]}x{b.grid[1]} grid, frame {st.frame}."

    @staticmethod
    def save_links(v: "PanelContext", st: "ViewState", hl: Highlight) -> str:
        """Links that save the highlighted map (PNG / SVG with its bar, CSV) and the head table (CSV)."""
        q = dict(policy=st.policy, episode=st.episode, frame=st.frame, row=hl.patch[0], col=hl.patch[1])
        what = f"block {hl.block}, " + (MEAN if hl.head is None else f"head {hl.head}")
        maps = saving.markdown(v, f"the highlight ({what})", "attention", block=hl.block, head=hl.head,
                               vmin=f"{hl.lo:.6g}", vmax=f"{hl.hi:.6g}", **q)  # on the scale shown
        table = saving.urls(v, "attention_heads", ("csv",), **q)
        return maps + (f" · [head table CSV]({table['csv']})" if table else "")

    @staticmethod
    def stats_table(stats) -> str:
        """The head statistics of the patch as a markdown table."""
        rows = [[s.block, s.head, s.entropy, s.mean_distance, s.self_mass, s.neighbourhood_mass,
                 f"({s.peak_cell[0]}, {s.peak_cell[1]})", s.peak_weight] for s in stats]
        return md_table(["block", "head", "entropy", "dist", "self", "3x3", "peak", "w"], rows) + \
            "\n\nentropy normalised (1 = uniform); dist = mean attention distance in cells"

    def cell_depths(self, obs, st: "ViewState", grid: tuple[int, int]) -> np.ndarray:
        """Median valid depth (metres, camera z) of every depth cell of frame ``st.frame`` (its
        observation ``obs``; NaN: none valid)."""
        key = (st.episode, st.frame, grid)
        if self._depth_key != key or self._depths is None:
            from stereopatch.core.geometry import cell_depths

            self._depths = cell_depths(np.asarray(obs.depth, np.float64), grid)
            self._depth_key = key
        return self._depths

    def top_cells(self, obs, st: "ViewState", hl: Highlight, k: int = 3) -> str:
        """The ``k`` most attended depth cells of the highlight, with weight and depth (of frame
        ``st.frame``, observation ``obs``), as markdown."""
        flat = hl.weights.ravel()
        z = self.cell_depths(obs, st, hl.grid)
        rows = []
        for i, j in enumerate(np.argsort(-flat, kind="stable")[:k]):
            rr, cc = divmod(int(j), hl.grid[1])
            d = float(z[rr, cc])
            rows.append([i + 1, f"({rr}, {cc})", float(flat[j]), f"{d:.3f}" if np.isfinite(d) else "no valid depth"])
        return (f"**Most attended depth cells** of patch ({hl.patch[0]}, {hl.patch[1]}), {hl.what}:\n\n"
                + md_table(["#", "cell", "weight", "depth (m)"], rows)
                + "\n\ndepth: the cell's median valid depth along the camera axis")

    @staticmethod
    def overlay_picture(obs, m: np.ndarray, vr: tuple[float, float] | None, what: str, patch: tuple[int, int],
                        grid: tuple[int, int]) -> np.ndarray:
        """The attention map ``m (H_p, W_p)`` of one block/head over the RGB image and over the depth image
        (side by side, scale 2, the query patch outlined), with a colour bar of the attention weight."""
        H, W = obs.rgb.shape[:2]
        lo, hi = vr if vr is not None else (0.0, max(float(m.max()), 1e-12))
        heat = np.clip((upsample_cells(m, (H, W)) - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
        d = np.asarray(obs.depth, np.float64)
        ok = np.isfinite(d) & (d > 0)
        rng = (float(np.percentile(d[ok], 1)), float(np.percentile(d[ok], 99))) if ok.any() else (0.0, 1.0)
        grey = np.repeat(((1.0 - np.clip((np.where(ok, d, rng[1]) - rng[0]) / max(rng[1] - rng[0], 1e-9), 0, 1))
                          * 200 + 30).astype(np.uint8)[..., None], 3, -1)
        pics = []
        for base in (obs.rgb, grey):
            o = imaging.overlay(base, heat, 0.75, CMAP)
            pics.append(imaging.patch_grid(o, grid, scale=OVER_SCALE, highlight=patch))
        img = imaging.stacked(pics, axis=0, pad=OVER_GAP)[:-OVER_GAP]
        lab = np.full((OVER_TOP, img.shape[1], 3), 255, np.uint8)
        lh = imaging.line_height(OVER_FONT)
        for i, line in enumerate((f"{what}", "top: over RGB; bottom: over depth (grey, near = light)")):
            imaging.text(lab, imaging.fit_text(line, img.shape[1] - 4, OVER_FONT), (2, lh * (i + 1) - 4), OVER_FONT)
        return imaging.with_colorbar(np.concatenate([lab, img], 0), lo, hi, CMAP, ATT_UNIT)

    @staticmethod
    def cloud_legend(hl: Highlight) -> np.ndarray:
        """The legend of the point cloud's attention colours: what a point's colour means, with the
        colour bar of the highlight (its colours and scale)."""
        fs = imaging.font_scale(imaging.LABEL_PX)
        lh = imaging.line_height(fs)
        lines = (f"point colour = attention weight of RGB patch ({hl.patch[0]}, {hl.patch[1]})",
                 f"{hl.what}, on the depth cell under the point",
                 "untick the box for the RGB colours")
        pic = np.full((max(lh * len(lines) + 8, 72), 470, 3), 255, np.uint8)
        for i, line in enumerate(lines):
            imaging.text(pic, imaging.fit_text(line, pic.shape[1] - 4, fs), (2, lh * (i + 1)), fs)
        return imaging.with_colorbar(pic, hl.lo, hl.hi, CMAP, "weight")

    @staticmethod
    def _blank(v: "PanelContext", *handles) -> None:
        for h in handles:
            v.pictures.show(h, BLANK)

    def empty(self, v: "PanelContext") -> None:
        self._tables_key = self._bias_key = None
        self._blank(v, self.maps, self.bias, self.over, self.cloud_key)
        v.plots.clear(self.tables)
        self._no_text(v)

    def _no_text(self, v: "PanelContext") -> None:
        for h in (self.stats, self.top, self.save):
            v.pictures.text(h, "")
