"""Hover read-outs: what lies under the mouse on the viewer's pictures (value, depth in metres, cell).

viser's GUI images have no hover events, and its point clouds none either; the browser script
(``relay.py``) sends ``hover:<label>`` with the picture coordinates when the mouse moves over a
pickable picture (the RGB and depth images, the attention and saliency overlays; at most one
message per 120 ms, the last position always sent). The picture's own mapping (the one clicks use)
gives the image pixel, and :func:`readout` the line shown under the selected patch's label:

    Hover (Depth (m)): pixel (u, v) · cell (r, c) of HxW · depth 0.734 m · RGB (r, g, b)
                       · attention 0.0123 (patch (1, 2), block 0, mean over heads) · saliency 0.41 of its max

``depth``: the frame's depth at that pixel along the camera axis (``invalid`` where the sensor gave
none); ``attention``: the weight of the highlighted block/head (Attention tab) of the selected patch
on the depth cell under the mouse; ``saliency`` (over the saliency overlay only, where it was drawn):
the StereoPatch tokens' saliency of the cell over the map's max.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .context import PanelContext

SALIENCY_PICTURE = "saliency"  # a label containing this word reads saliency too


def cell(px: tuple[float, float], hw: tuple[int, int], grid: tuple[int, int]) -> tuple[int, int]:
    """The grid cell of image pixel ``px`` (as the viewer picks cells: ``stereopatch.core.geometry``)."""
    from stereopatch.core.geometry import pixel_to_cell

    r, c = pixel_to_cell(px[0], px[1], hw, grid)
    return int(r), int(c)


def readout(v: "PanelContext", label: str, px: tuple[float, float]) -> str:
    """The hover line for reference-image pixel ``px`` on picture ``label`` (empty without a frame)."""
    obs = v.obs
    if obs is None:
        return ""
    H, W = obs.rgb.shape[:2]
    u, y = int(min(max(round(px[0]), 0), W - 1)), int(min(max(round(px[1]), 0), H - 1))
    parts = [f"pixel ({u}, {y})"]
    grid = v.grid()
    rc = cell((u, y), (H, W), grid) if grid is not None else None
    if rc is not None:
        parts.append(f"cell ({rc[0]}, {rc[1]}) of {grid[0]}x{grid[1]}")
    d = float(np.asarray(obs.depth)[y, u]) if obs.depth is not None else float("nan")
    parts.append(f"depth {d:.3f} m" if np.isfinite(d) and d > 0 else "depth invalid")
    parts.append("RGB ({}, {}, {})".format(*(int(x) for x in np.asarray(obs.rgb)[y, u, :3])))
    if rc is not None:
        parts += _attention(v, rc) + (_saliency(v, rc) if SALIENCY_PICTURE in label.lower() else [])
    short = label.split(" (click")[0]
    return f"**Hover** ({short}): " + " · ".join(parts)


def _attention(v: "PanelContext", rc: tuple[int, int]) -> list[str]:
    from .attention import MEAN, highlight

    a = v.analysis
    if a is None or getattr(a, "attention", None) is None:
        return []
    hl = highlight(v, v.state)
    if hl is None or hl.grid != tuple(np.asarray(hl.weights).shape):
        return []
    what = MEAN if hl.head is None else f"head {hl.head}"
    w = float(np.asarray(hl.weights)[rc])
    return [f"attention {w:.4g} (patch ({hl.patch[0]}, {hl.patch[1]}), block {hl.block}, {what})"]


def _saliency(v: "PanelContext", rc: tuple[int, int]) -> list[str]:
    a = v.analysis
    s = None if a is None else a.saliency
    if s is None:
        return []
    m = np.asarray(s.map, np.float64)
    if m.shape[:2] != tuple(v.grid() or ()):
        return []
    mx = float(m.max())
    return [f"saliency {m[rc] / mx:.3g} of its max" if mx > 0 else "saliency 0"]
