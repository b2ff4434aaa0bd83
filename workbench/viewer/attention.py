"""Attention panel: for the clicked RGB patch, the cross-attention maps of every block and head over
the depth cells (with a colour bar of the attention weight; one scale shared across heads, blocks
and the Compare tab's policies, each map its own, or fixed 0 to 1), the chosen block/head drawn over
the RGB and depth images, head statistics (normalised entropy, mean distance, self and 3x3 mass,
peak), the relative-bias maps and tables (plotly); the attended depth cells are highlighted in 3-D
(scene3d)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .. import imaging
from . import relay
from .panel import BLANK, Panel, md_table

if TYPE_CHECKING:
    from .app import ClientViewer
    from .state import ViewState

MEAN = "mean over heads"
SHARED, OWN, FIXED = "shared: heads, blocks, policies", "each map its own", "fixed: 0 to 1"
SCALES = (SHARED, OWN, FIXED)
ATT_UNIT = "attention weight (sums to 1)"
OVER_LABEL = "Attention over the RGB and depth images (click to pick a patch)"
OVER_SCALE, OVER_GAP, OVER_TOP = 2, 8, 18  # layout of that picture (the click mapping uses it)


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
    H, W = hw
    rows = np.minimum((np.arange(H) * m.shape[0]) // H, m.shape[0] - 1)
    cols = np.minimum((np.arange(W) * m.shape[1]) // W, m.shape[1] - 1)
    return m[rows][:, cols]


class AttentionPanel(Panel):
    parts = frozenset({"analysis", "patch"})

    def __init__(self, v: "ClientViewer"):
        gui = v.gui
        self.v = v
        self.where = gui.add_markdown("Click the RGB image (Images tab, or the camera's image plane in 3-D).")
        self.scale = gui.add_dropdown("Colour scale", list(SCALES), initial_value=v.state.scale)
        self.maps = gui.add_image(BLANK, label="Attention maps", format="png")
        self.sel = gui.add_dropdown("Highlight", ["block 0, " + MEAN], initial_value="block 0, " + MEAN)
        self.over = gui.add_image(BLANK, label=OVER_LABEL, format="png")  # exact colours of the bar
        v.pickable(OVER_LABEL, self._over_pixel)
        self.stats = gui.add_markdown("")
        self.bias = gui.add_image(BLANK, label="Relative-bias maps B[p, :]", format="png")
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
            self.maps.image = self.bias.image = self.over.image = BLANK
            v.plots.clear(self.tables)
            self.stats.content = ""
            return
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
            self.maps.image = BLANK
            self.stats.content = ""
            return
        r, c = patch
        pa = b.patch(r, c)
        labels = [f"block {l} head {h}" for l in range(b.blocks) for h in range(b.heads)]
        maps = [pa.maps]
        other = v.compare.analysis if st.compare and st.scale == SHARED else None
        if other is not None and other.attention is not None and st.pixel is not None:
            from stereopatch.geometry import pixel_to_cell

            rr, cc = pixel_to_cell(st.pixel[0], st.pixel[1], v.obs.rgb.shape[:2], other.attention.grid)
            maps.append(other.attention.maps(int(rr), int(cc)))  # one scale with the compared policy
        vr = scale_range(st.scale, maps)
        cols = b.heads
        cell = max(2, (640 - (50 * cols if vr is None else 80)) // (cols * b.grid[1]))
        self.maps.image = imaging.mosaic(pa.maps.reshape(-1, *b.grid), labels, cell_px=cell, cols=cols,
                                         marker=(r, c), title=f"patch ({r}, {c}) -> depth cells", unit=ATT_UNIT,
                                         vrange=vr)
        block = min(st.attn_block, b.blocks - 1)
        m = pa.maps[block].mean(0) if st.attn_head is None else pa.maps[block, min(st.attn_head, b.heads - 1)]
        self.over.image = self.overlay_picture(v.obs, m, vr, f"block {block}, " + (
            MEAN if st.attn_head is None else f"head {st.attn_head}"), (r, c), b.grid)
        if self._bias_key != (st.policy, r, c):  # the bias depends on the patch, not on the frame
            self.bias.image = imaging.mosaic(pa.bias, [f"block {l}" for l in range(b.blocks)],
                                             cell_px=max(2, (620 - 80) // (b.blocks * b.grid[1])), cols=b.blocks,
                                             cmap="turbo", marker=(r, c), shared_scale=True, unit="bias (logit)")
            self._bias_key = (st.policy, r, c)
        rows = [[s.block, s.head, s.entropy, s.mean_distance, s.self_mass, s.neighbourhood_mass,
                 f"({s.peak_cell[0]}, {s.peak_cell[1]})", s.peak_weight] for s in pa.stats]
        self.stats.content = md_table(["block", "head", "entropy", "dist", "self", "3x3", "peak", "w"], rows) + \
            "\n\nentropy normalised (1 = uniform); dist = mean attention distance in cells"
        px = f" at pixel ({st.pixel[0]:.0f}, {st.pixel[1]:.0f})" if st.pixel else ""
        self.where.content = f"RGB patch **({r}, {c})**{px} on the {b.grid[0]}x{b.grid[1]} grid, frame {st.frame}."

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
            o = imaging.overlay(base, heat, 0.75, "viridis")
            pics.append(imaging.patch_grid(o, grid, scale=OVER_SCALE, highlight=patch))
        img = imaging.stacked(pics, axis=0, pad=OVER_GAP)[:-OVER_GAP]
        lab = np.full((OVER_TOP, img.shape[1], 3), 255, np.uint8)
        imaging.text(lab, f"{what}: over RGB (top), over depth (bottom; grey, near = light)", (2, 13), 0.42)
        return imaging.with_colorbar(np.concatenate([lab, img], 0), lo, hi, "viridis", ATT_UNIT)

    def empty(self, v: "ClientViewer") -> None:
        self._tables_key = self._bias_key = None
        self.maps.image = self.bias.image = self.over.image = BLANK
        v.plots.clear(self.tables)
        self.stats.content = ""
