"""Pictures of numbers: colour maps, colour bars, patch grids, heat-map mosaics, overlays, line and
bar charts, drawn with numpy + OpenCV into ``(H, W, 3) uint8`` RGB images.

Pure functions (numpy and OpenCV only, no viser, rerun or web library), so every layer above may
use them: the viewer panels show their output as GUI images, the API serves them as PNGs and the
rerun export logs them. They only draw what they are given; every number drawn comes from the
diagnostics engine or the Policy.
"""

from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

FONT = cv2.FONT_HERSHEY_SIMPLEX
BG = (255, 255, 255)
INK = (40, 40, 40)
GRIDC = (225, 225, 225)
# distinguishable series colours (RGB)
PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]
_CMAPS = {"turbo": cv2.COLORMAP_TURBO, "viridis": cv2.COLORMAP_VIRIDIS, "inferno": cv2.COLORMAP_INFERNO,
          "magma": cv2.COLORMAP_MAGMA, "jet": cv2.COLORMAP_JET}

# -- text sizes ------------------------------------------------------------------------------------
# Sizes are given as font sizes in CSS pixels, as the browser's own text: a font of size s has
# capitals CAP_FRACTION * s tall. FONT's capitals are HERSHEY_CAP px tall (ink) at scale 1.
CAP_FRACTION = 0.72
HERSHEY_CAP = 21.0
TITLE_PX = 14.0  # picture titles and map labels
LABEL_PX = 13.0  # colour-bar titles, legends
TICK_PX = 12.0  # colour-bar tick labels
DISPLAY_W = 720  # px: the widest a GUI picture is shown in the viewer's control column (wider ones are shrunk)
ELLIPSIS = "..."  # FONT has no ellipsis glyph


def font_scale(px: float) -> float:
    """The OpenCV scale of ``FONT`` whose capitals are as tall as those of a ``px``-pixel font."""
    return float(px) * CAP_FRACTION / HERSHEY_CAP


def font_px(scale: float) -> float:
    """The font size (px) that ``FONT`` at ``scale`` reads as (inverse of :func:`font_scale`)."""
    return float(scale) * HERSHEY_CAP / CAP_FRACTION


def text_width(s: str, scale: float) -> int:
    return int(cv2.getTextSize(s, FONT, scale, 1)[0][0])


def line_height(scale: float) -> int:
    """Pixels from one text line's baseline to the next (capitals, descenders and a gap)."""
    return int(np.ceil(scale * HERSHEY_CAP * 1.6)) + 2


def fit_text(s: str, max_w: int, scale: float) -> str:
    """``s``, or its longest head that fits ``max_w`` px followed by :data:`ELLIPSIS`."""
    if text_width(s, scale) <= max_w:
        return s
    for n in range(len(s) - 1, 0, -1):
        t = s[:n].rstrip() + ELLIPSIS
        if text_width(t, scale) <= max_w:
            return t
    return ""


def wrap_text(s: str, max_w: int, scale: float, lines: int = 2) -> list[str]:
    """``s`` broken at spaces into at most ``lines`` lines of at most ``max_w`` px (the last one
    truncated with an ellipsis when the text does not fit)."""
    words, out, cur = s.split(), [], ""
    for i, w in enumerate(words):
        t = f"{cur} {w}".strip()
        if text_width(t, scale) <= max_w or not cur:
            cur = t
            continue
        out.append(cur)
        cur = w
        if len(out) == lines - 1:
            cur = " ".join(words[i:])
            break
    out.append(cur)
    return [fit_text(x, max_w, scale) for x in out[:lines]]


# -- colour maps -----------------------------------------------------------------------------------

def _diverging_lut() -> np.ndarray:
    """A blue - white - red map (256 RGB entries): entries 127 and 128, where 0 falls on a range
    symmetric about 0, are the neutral colour :data:`NEUTRAL`."""
    neg = np.array([(33, 102, 172), (67, 147, 195), (146, 197, 222), (209, 229, 240), NEUTRAL], np.float64)
    pos = np.array([NEUTRAL, (253, 219, 199), (244, 165, 130), (214, 96, 77), (178, 24, 43)], np.float64)

    def ramp(ctrl: np.ndarray, n: int) -> np.ndarray:
        t = np.linspace(0.0, len(ctrl) - 1, n)
        i = np.minimum(t.astype(int), len(ctrl) - 2)
        f = (t - i)[:, None]
        return ctrl[i] * (1 - f) + ctrl[i + 1] * f

    return np.round(np.concatenate([ramp(neg, 128), ramp(pos, 128)])).astype(np.uint8)


NEUTRAL = (247, 247, 247)  # the diverging map's colour of 0
_LUTS = {"diverging": _diverging_lut()}
DIVERGING = frozenset(_LUTS)  # colour maps centred on 0: their range is always symmetric


def symmetric_range(values: np.ndarray) -> tuple[float, float]:
    """``(-m, m)`` with ``m = max |values|`` over the finite values (a diverging map's range: 0 in the
    middle, the neutral colour)."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    m = float(np.abs(v).max()) if v.size else 0.0
    m = m if m > 0 else 1e-12
    return -m, m


def colormap(values: np.ndarray, vmin: float | None = None, vmax: float | None = None,
             cmap: str = "viridis", invalid: tuple[int, int, int] = (0, 0, 0)) -> np.ndarray:
    """``values (h, w)`` -> ``(h, w, 3) uint8`` RGB through ``cmap`` (an OpenCV map: turbo, viridis,
    inferno, magma, jet; or ``"diverging"``, blue - white - red, for signed values: give it a range
    symmetric about 0, :func:`symmetric_range`); non-finite values get ``invalid``."""
    v = np.asarray(values, dtype=np.float64)
    ok = np.isfinite(v)
    lo = float(np.min(v[ok])) if vmin is None and ok.any() else (0.0 if vmin is None else float(vmin))
    hi = float(np.max(v[ok])) if vmax is None and ok.any() else (1.0 if vmax is None else float(vmax))
    scale = 255.0 / (hi - lo) if hi > lo else 0.0
    u8 = np.clip((np.where(ok, v, lo) - lo) * scale, 0, 255).astype(np.uint8)
    if cmap in _LUTS:
        rgb = _LUTS[cmap][u8]
    else:
        rgb = cv2.applyColorMap(u8, _CMAPS.get(cmap, cv2.COLORMAP_VIRIDIS))[..., ::-1].copy()
    rgb[~ok] = invalid
    return rgb


def png_bytes(img: np.ndarray) -> bytes:
    """``img`` (``(H, W, 3)`` RGB or ``(H, W)`` grey, uint8 or uint16) encoded as a PNG file."""
    a = np.asarray(img)
    if a.ndim == 3:
        a = a[..., ::-1]  # RGB -> BGR for OpenCV
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(a))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def depth_millimetres(depth: np.ndarray) -> np.ndarray:
    """Metric depth as ``uint16`` millimetres (0 = invalid), the 16-bit PNG convention."""
    d = np.where(np.isfinite(depth) & (depth > 0), depth, 0)
    return np.clip(np.round(d * 1000.0), 0, 65535).astype(np.uint16)


def text(img: np.ndarray, s: str, xy: tuple[int, int], scale: float = 0.4, color=INK, thick: int = 1) -> None:
    """Draw ``s`` with its baseline-left corner at ``xy`` (in place)."""
    cv2.putText(img, s, (int(xy[0]), int(xy[1])), FONT, scale, color, thick, cv2.LINE_AA)


BAR_W = 14  # px of the colour strip of every colour bar (the browser tests look for it)


def _ticks(vmin: float, vmax: float, ticks: int, unit: str) -> list[str]:
    return [f"{vmax - i * (vmax - vmin) / max(ticks - 1, 1):.3g}{unit}" for i in range(ticks)]


def colorbar_width(vmin: float, vmax: float, *, unit: str = "", ticks: int = 5, title: str = "", height: int = 200,
                   k: float = 1.0) -> int:
    """The width :func:`colorbar` needs for these labels (fonts ``k`` times their size)."""
    ts = font_scale(TICK_PX * k)
    w = 2 + BAR_W + 6 + max(text_width(t, ts) for t in _ticks(vmin, vmax, max(ticks, 2), unit)) + 4
    if title:
        ls = font_scale(LABEL_PX * k)
        w += line_height(ls) * len(wrap_text(title, max(height - 4, 20), ls)) + 4
    return w


def colorbar(height: int, vmin: float, vmax: float, cmap: str = "viridis", unit: str = "", width: int = 64,
             ticks: int = 5, title: str = "", *, k: float = 1.0) -> np.ndarray:
    """A vertical colour bar ``(height, width', 3)`` (``width'`` at least ``width``, as wide as its
    labels need) with ``ticks`` labelled values (top = vmax) in :data:`TICK_PX` type; ``title`` (the
    quantity and its unit) runs up its right side in :data:`LABEL_PX` type (on two lines, or
    truncated, when longer than the bar). ``k`` scales the fonts (a picture shown shrunk)."""
    if not vmax > vmin:  # a constant map: the bar still shows the colour map, every tick reads the value
        vmax = vmin + max(abs(vmin) * 1e-6, 1e-12)
    ts = font_scale(TICK_PX * k)
    cap = int(np.ceil(ts * HERSHEY_CAP))
    h = int(height)
    ticks = max(2, min(ticks, h // (2 * cap + 2) + 1))
    labels = _ticks(vmin, vmax, ticks, unit)
    xl = 2 + BAR_W + 6
    lw = max(text_width(t, ts) for t in labels)
    lines: list[str] = []
    if title:
        ls = font_scale(LABEL_PX * k)
        lines = wrap_text(title, max(h - 4, 20), ls)
    lh = line_height(font_scale(LABEL_PX * k)) if lines else 0
    width = max(width, xl + lw + 4 + lh * len(lines) + (4 if lines else 0))
    out = np.full((h, width, 3), 255, np.uint8)
    out[:, 2:2 + BAR_W] = colormap(np.linspace(vmax, vmin, h)[:, None].repeat(BAR_W, 1), vmin, vmax, cmap)
    out[:, 1] = out[:, 2 + BAR_W] = (150, 150, 150)  # a frame: a light end of the map stays a bar on white
    for i, lab in enumerate(labels):
        y = int(round(i * (h - 1) / max(ticks - 1, 1)))
        cv2.line(out, (2 + BAR_W, y), (5 + BAR_W, y), INK, 1)
        text(out, lab, (xl, min(max(y + cap // 2, cap + 1), h - 2)), ts)
    if lines:
        ls = font_scale(LABEL_PX * k)
        side = np.full((lh * len(lines), h, 3), 255, np.uint8)  # drawn across, then turned to run upwards
        for j, ln in enumerate(lines):  # centred along the bar
            text(side, ln, (max(2, (h - text_width(ln, ls)) // 2), lh * j + int(np.ceil(ls * HERSHEY_CAP)) + 2), ls)
        out[:, xl + lw + 4:xl + lw + 4 + side.shape[0]] = np.rot90(side, 1)
    return out


def with_colorbar(img: np.ndarray, vmin: float, vmax: float, cmap: str, title: str, *, gap: int = 6,
                  k: float = 1.0) -> np.ndarray:
    """``img`` with a colour bar of ``[vmin, vmax]`` through ``cmap`` on its right, ``title`` (the
    quantity and its unit) along it; the bar spans the image's height."""
    bar = colorbar(max(img.shape[0], 48), vmin, vmax, cmap, width=64, title=title, k=k)
    H = max(img.shape[0], bar.shape[0])
    out = np.full((H, img.shape[1] + gap + bar.shape[1], 3), 255, np.uint8)
    out[:img.shape[0], :img.shape[1]] = img[..., :3]
    out[:bar.shape[0], img.shape[1] + gap:] = bar
    return out


def depth_with_colorbar(depth: np.ndarray, depth_range: tuple[float, float] | None = None,
                        cmap: str = "turbo") -> tuple[np.ndarray, tuple[float, float]]:
    """Colourised depth (metres; invalid pixels black) with a colour bar on the right, and the range."""
    d = np.asarray(depth, dtype=np.float64)
    ok = np.isfinite(d) & (d > 0)
    if depth_range is None:
        depth_range = (float(np.percentile(d[ok], 1)), float(np.percentile(d[ok], 99))) if ok.any() else (0.0, 1.0)
    lo, hi = depth_range
    img = colormap(np.where(ok, d, np.nan), lo, hi, cmap)
    bar = colorbar(img.shape[0], lo, hi, cmap, " m", width=70)
    return np.concatenate([img, bar], axis=1), (lo, hi)


def depth_picture(depth: np.ndarray, depth_range: tuple[float, float], cmap: str = "turbo") -> np.ndarray:
    """Colourised depth (metres, invalid pixels black) without a bar."""
    d = np.asarray(depth, dtype=np.float64)
    ok = np.isfinite(d) & (d > 0)
    return colormap(np.where(ok, d, np.nan), depth_range[0], depth_range[1], cmap)


_RESIZABLE = {np.dtype(t) for t in (np.uint8, np.int8, np.uint16, np.int16, np.int32, np.float32, np.float64)}


def upscale(img: np.ndarray, factor: int) -> np.ndarray:
    """Nearest-neighbour upscaling by an integer factor (keeps cell edges sharp): every pixel becomes an
    ``f x f`` block, equal to ``np.repeat`` along both axes (OpenCV's exact nearest resize, about 10x
    faster, for the images it takes)."""
    f = max(1, int(factor))
    if f == 1:
        return img
    a = np.asarray(img)
    if a.ndim in (2, 3) and a.size and a.dtype in _RESIZABLE and (a.ndim == 2 or a.shape[2] <= 4) \
            and max(a.shape[0], a.shape[1]) * f < 2 ** 15:
        out = cv2.resize(np.ascontiguousarray(a), (a.shape[1] * f, a.shape[0] * f), interpolation=cv2.INTER_NEAREST_EXACT)
        return out.reshape((a.shape[0] * f, a.shape[1] * f) + a.shape[2:])
    return np.repeat(np.repeat(a, f, axis=0), f, axis=1)


def patch_grid(rgb: np.ndarray, grid: tuple[int, int], *, scale: int = 2, highlight: tuple[int, int] | None = None,
               box: Sequence[float] | None = None, cells: np.ndarray | None = None,
               color=(255, 255, 255)) -> np.ndarray:
    """The reference image upscaled by ``scale`` with the ``grid = (H_p, W_p)`` patch lattice drawn,
    an optional highlighted cell (row, col), a pixel box ``(u0, v0, u1, v1)`` (edge coordinates) and a
    boolean ``cells (H_p, W_p)`` mask outlined."""
    H, W = rgb.shape[:2]
    out = upscale(np.ascontiguousarray(rgb[..., :3]), scale).copy()
    H_p, W_p = grid
    ch, cw = H * scale / H_p, W * scale / W_p
    lines = out.copy()
    for r in range(1, H_p):
        cv2.line(lines, (0, int(round(r * ch))), (W * scale - 1, int(round(r * ch))), color, 1)
    for c in range(1, W_p):
        cv2.line(lines, (int(round(c * cw)), 0), (int(round(c * cw)), H * scale - 1), color, 1)
    out = cv2.addWeighted(lines, 0.35, out, 0.65, 0)
    if cells is not None:
        for r, c in zip(*np.nonzero(cells)):
            cv2.rectangle(out, (int(c * cw), int(r * ch)), (int((c + 1) * cw) - 1, int((r + 1) * ch) - 1),
                          (255, 220, 0), 1)
    if highlight is not None:
        r, c = highlight
        cv2.rectangle(out, (int(c * cw), int(r * ch)), (int((c + 1) * cw) - 1, int((r + 1) * ch) - 1),
                      (255, 0, 255), 2)
    if box is not None:
        u0, v0, u1, v1 = (float(x) for x in box)
        cv2.rectangle(out, (int((u0 + 0.5) * scale), int((v0 + 0.5) * scale)),
                      (int((u1 + 0.5) * scale), int((v1 + 0.5) * scale)), (0, 255, 255), 2)
    return out


def overlay(rgb: np.ndarray, heat: np.ndarray, alpha: float = 0.55, cmap: str = "inferno") -> np.ndarray:
    """``heat (H, W)`` in [0, 1] blended over ``rgb (H, W, 3)`` (weight grows with the heat)."""
    h = np.clip(np.asarray(heat, dtype=np.float64), 0.0, 1.0)
    col = colormap(h, 0.0, 1.0, cmap).astype(np.float64)
    w = (alpha * np.sqrt(h))[..., None]
    return np.clip(rgb[..., :3].astype(np.float64) * (1 - w) + col * w, 0, 255).astype(np.uint8)


def _tile_ranges(m: np.ndarray, cmap: str, common: bool,
                 vrange: tuple[float, float] | None) -> list[tuple[float, float]]:
    """The colour range of every tile of ``m (n, h, w)`` (see :func:`mosaic`)."""
    if vrange is not None:
        return [(float(vrange[0]), float(vrange[1]))] * len(m)
    if cmap in DIVERGING:  # centred on 0: the neutral colour is 0
        return [symmetric_range(m)] * len(m) if common else [symmetric_range(t) for t in m]
    if common:
        lo = min(0.0, float(np.nanmin(m))) if m.size else 0.0
        hi = float(np.nanmax(m)) if m.size else 1.0
        return [(lo, hi if hi > lo else lo + 1e-12)] * len(m)
    out = []
    for t in m:
        lo = 0.0 if np.nanmin(t) >= 0 else float(np.nanmin(t))
        hi = float(np.nanmax(t))
        out.append((lo, hi if hi > lo else lo + 1e-12))
    return out


def mosaic_labels(label: str, tile: np.ndarray, cmap: str) -> tuple[str, str]:
    """The two label lines of a tile: its name, and its max (min and max on a diverging map)."""
    if cmap in DIVERGING:
        return label, f"min {float(np.nanmin(tile)):.3g}  max {float(np.nanmax(tile)):.3g}"
    return label, f"max {float(np.nanmax(tile)):.3g}"


def mosaic_label_band(k: float = 1.0) -> int:
    """The height (px) of the two label lines above every tile of :func:`mosaic` (fonts ``k``x)."""
    return 2 * line_height(font_scale(TITLE_PX * k)) + 2


def mosaic(maps: np.ndarray, labels: Sequence[str], *, cell_px: int = 8, cols: int | None = None,
           cmap: str = "viridis", shared_scale: bool = False, marker: tuple[int, int] | None = None,
           title: str = "", unit: str | None = None, vrange: tuple[float, float] | None = None,
           display_w: int = DISPLAY_W) -> np.ndarray:
    """Tile ``maps (n, h, w)`` as heat maps, each labelled on two lines above it (its name, its max),
    each line within its tile's width (truncated with an ellipsis); ``marker`` outlines one (row, col)
    cell in every tile. Scales: ``vrange`` (one given range for every tile), else ``shared_scale``
    (the range of all tiles together), else each tile its own range; a diverging ``cmap`` always gets
    a range symmetric about 0. With ``unit`` (the quantity and its unit) a colour bar is drawn: one on
    the right for a common range, else one beside every tile. Text is :data:`TITLE_PX` (title, names)
    and :data:`TICK_PX` (ticks) at the size the picture is shown: a picture wider than ``display_w``
    is shown shrunk, so its fonts grow in proportion."""
    m = np.asarray(maps, dtype=np.float64)
    n, h, w = m.shape
    cols = cols or min(n, 4)
    rows = int(np.ceil(n / cols))
    common = vrange is not None or shared_scale
    ranges = _tile_ranges(m, cmap, common, vrange)
    tw, th = w * cell_px, h * cell_px
    pad = 6
    k = 1.0
    for _ in range(4):  # the fonts, so that the shown picture reads TITLE_PX (wider bars -> wider picture)
        tbar = (max(colorbar_width(lo, hi, ticks=3, k=k) for lo, hi in ranges) + 2
                if unit is not None and not common and n else 0)
        W = pad + cols * (tw + tbar + pad)
        if unit is not None and common:
            W += 6 + colorbar_width(*ranges[0], title=unit, height=rows * th, k=k)
        k_new = max(1.0, W / max(display_w, 1))
        if abs(k_new - k) < 0.01:
            break
        k = k_new
    ls, ts = font_scale(TITLE_PX * k), font_scale(TITLE_PX * k)
    lh = line_height(ls)
    lab = mosaic_label_band(k)
    top = line_height(ts) + 4 if title else 0
    out = np.full((top + rows * (th + lab + pad) + pad, cols * (tw + tbar + pad) + pad, 3), 255, np.uint8)
    if title:
        text(out, fit_text(title, out.shape[1] - 2 * pad, ts), (pad, top - 6), ts)
    cap = int(np.ceil(ls * HERSHEY_CAP))
    for i in range(n):
        r, c = divmod(i, cols)
        x0, y0 = pad + c * (tw + tbar + pad), top + pad + r * (th + lab + pad) + lab
        lo, hi = ranges[i]
        tile = upscale(colormap(m[i], lo, hi, cmap), cell_px)
        if marker is not None:
            mr, mc = marker
            cv2.rectangle(tile, (mc * cell_px, mr * cell_px), ((mc + 1) * cell_px - 1, (mr + 1) * cell_px - 1),
                          (255, 0, 255), 1)
        out[y0:y0 + th, x0:x0 + tw] = tile
        if tbar:
            out[y0:y0 + th, x0 + tw + 2:x0 + tw + tbar] = colorbar(th, lo, hi, cmap, width=tbar - 2, ticks=3, k=k)
        span = tw + tbar - 2  # a label stays above its own tile and bar
        for j, line in enumerate(mosaic_labels(str(labels[i]), m[i], cmap)):
            text(out, fit_text(line, span, ls), (x0, y0 - lab + cap + 2 + j * lh), ls)
    if unit is not None and common:
        out = with_colorbar(out, *ranges[0], cmap, unit, k=k)
    return out


def _nice_range(lo: float, hi: float) -> tuple[float, float]:
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return 0.0, 1.0
    if hi - lo < 1e-9:
        d = max(abs(hi) * 0.1, 1e-3)
        return lo - d, hi + d
    pad = 0.06 * (hi - lo)
    return lo - pad, hi + pad


def line_plot(series: Sequence[tuple[str, np.ndarray, np.ndarray]], *, size: tuple[int, int] = (180, 360),
              title: str = "", xlabel: str = "", vline: float | None = None, colors: Sequence | None = None,
              styles: Sequence[str] | None = None, ylim: tuple[float, float] | None = None) -> np.ndarray:
    """A line chart ``size = (H, W)`` of ``series = [(label, x, y), ...]`` with axes, ticks, legend and
    an optional vertical marker at ``x = vline``. ``styles``: "solid" | "dashed" | "dots" per series."""
    H, W = size
    out = np.full((H, W, 3), 255, np.uint8)
    L, R, T, B = 44, 8, 20 if title else 8, 22 if xlabel else 16
    pw, ph = W - L - R, H - T - B
    xs = [np.asarray(s[1], np.float64) for s in series]
    ys = [np.asarray(s[2], np.float64) for s in series]
    allx = np.concatenate(xs) if xs else np.zeros(1)
    ally = np.concatenate(ys) if ys else np.zeros(1)
    fx = allx[np.isfinite(allx)]
    fy = ally[np.isfinite(ally)]
    x0, x1 = (float(fx.min()), float(fx.max())) if fx.size else (0.0, 1.0)
    if x1 <= x0:
        x1 = x0 + 1.0
    y0, y1 = ylim if ylim is not None else _nice_range(float(fy.min()) if fy.size else 0.0,
                                                      float(fy.max()) if fy.size else 1.0)

    def px(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.stack([L + (x - x0) / (x1 - x0) * pw, T + (1 - (y - y0) / (y1 - y0)) * ph], -1)

    for i in range(5):
        yy = int(round(T + i * ph / 4))
        cv2.line(out, (L, yy), (L + pw, yy), GRIDC, 1)
        text(out, f"{y1 - i * (y1 - y0) / 4:.3g}", (2, yy + 4), 0.32)
    for i in range(5):
        xx = int(round(L + i * pw / 4))
        text(out, f"{x0 + i * (x1 - x0) / 4:.3g}", (xx - 8, T + ph + 12), 0.32)
    cv2.rectangle(out, (L, T), (L + pw, T + ph), (160, 160, 160), 1)
    if vline is not None and np.isfinite(vline):
        xv = int(round(px(np.array([vline]), np.array([y0]))[0, 0]))
        cv2.line(out, (xv, T), (xv, T + ph), (200, 0, 200), 1)
    colors = colors or [PALETTE[i % len(PALETTE)] for i in range(len(series))]
    styles = styles or ["solid"] * len(series)
    for (label, _, _), x, y, col, st in zip(series, xs, ys, colors, styles):
        ok = np.isfinite(x) & np.isfinite(y)
        pts = np.round(px(x[ok], y[ok])).astype(np.int32)
        if st == "dots" or len(pts) == 1:
            for p in pts:
                cv2.circle(out, tuple(int(v) for v in p), 2, col, -1, cv2.LINE_AA)
        elif st == "dashed":
            for a, b in zip(pts[:-1:2], pts[1::2]):
                cv2.line(out, tuple(int(v) for v in a), tuple(int(v) for v in b), col, 2, cv2.LINE_AA)
        else:
            cv2.polylines(out, [pts.reshape(-1, 1, 2)], False, col, 2, cv2.LINE_AA)
    lx = L + 6
    for (label, _, _), col in zip(series, colors):
        if not label:
            continue
        cv2.line(out, (lx, T + 9), (lx + 12, T + 9), col, 2)
        text(out, label, (lx + 15, T + 13), 0.32)
        lx += 22 + int(cv2.getTextSize(label, FONT, 0.32, 1)[0][0])
    if title:
        text(out, title, (L, 14), 0.4)
    if xlabel:
        text(out, xlabel, (L + pw // 2 - 20, H - 3), 0.32)
    return out


def stacked(images: Sequence[np.ndarray], axis: int = 0, pad: int = 4) -> np.ndarray:
    """Images stacked vertically (``axis=0``) or side by side, padded with white to a common size."""
    imgs = [np.asarray(i)[..., :3] for i in images if i is not None]
    if not imgs:
        return np.full((8, 8, 3), 255, np.uint8)
    if axis == 0:
        W = max(i.shape[1] for i in imgs)
        parts = []
        for i in imgs:
            p = np.full((i.shape[0] + pad, W, 3), 255, np.uint8)
            p[:i.shape[0], :i.shape[1]] = i
            parts.append(p)
        return np.concatenate(parts, 0)
    H = max(i.shape[0] for i in imgs)
    parts = []
    for i in imgs:
        p = np.full((H, i.shape[1] + pad, 3), 255, np.uint8)
        p[:i.shape[0], :i.shape[1]] = i
        parts.append(p)
    return np.concatenate(parts, 1)


def budget_chart(budgets: Sequence[dict], *, width: int = 420) -> np.ndarray:
    """Horizontal stacked bars of stage p50 latencies per configuration (``LatencyBudget.to_dict()``
    dicts), the p95 serial sum as a tick and the control budget as a red line."""
    rows = len(budgets)
    L, R, T, rh = 86, 10, 22, 26
    H = T + rows * rh + 56
    out = np.full((H, width, 3), 255, np.uint8)
    if not rows:
        text(out, "no profile yet", (10, 20))
        return out
    vmax = max(max(b["serial_p95_ms"], b["budget_ms"]) for b in budgets) * 1.1
    pw = width - L - R

    def xp(v: float) -> int:
        return int(round(L + v / vmax * pw))

    names: list[str] = []
    for b in budgets:
        for s in b["stages"]:
            if s["name"] not in names:
                names.append(s["name"])
    text(out, "p50 per stage (ms), | = serial p95, red = budget", (4, 14), 0.36)
    for i, b in enumerate(budgets):
        y = T + i * rh
        text(out, b["label"][:12], (4, y + 16), 0.36)
        acc = 0.0
        for s in b["stages"]:
            col = PALETTE[names.index(s["name"]) % len(PALETTE)]
            cv2.rectangle(out, (xp(acc), y + 4), (max(xp(acc + s["p50_ms"]), xp(acc) + 1), y + rh - 4), col, -1)
            acc += s["p50_ms"]
        xq = xp(b["serial_p95_ms"])
        cv2.line(out, (xq, y + 2), (xq, y + rh - 2), INK, 2)
        xb = xp(b["budget_ms"])
        cv2.line(out, (xb, y), (xb, y + rh), (220, 0, 0), 2)
        text(out, f"{b['serial_p50_ms']:.1f}/{b['serial_p95_ms']:.1f}", (min(xq + 4, width - 60), y + 16), 0.32)
    y = T + rows * rh + 10
    x = 4
    for i, n in enumerate(names):
        col = PALETTE[i % len(PALETTE)]
        tw = int(cv2.getTextSize(n, FONT, 0.32, 1)[0][0])
        if x + tw + 16 > width:
            x, y = 4, y + 14
        cv2.rectangle(out, (x, y), (x + 9, y + 9), col, -1)
        text(out, n, (x + 12, y + 9), 0.32)
        x += tw + 22
    return out


# -- exports: a map with its colour bar as PNG or SVG, its values as CSV -----------------------------


def map_png(values: np.ndarray, vmin: float, vmax: float, cmap: str, title: str, *, scale: int = 1) -> bytes:
    """A map (``(h, w)`` values, non-finite ones black) through ``cmap`` on ``[vmin, vmax]``, upscaled
    by ``scale``, with its colour bar (``title``: the quantity and its unit) on the right, as PNG."""
    img = upscale(colormap(values, vmin, vmax, cmap), scale)
    return png_bytes(with_colorbar(img, vmin, vmax, cmap, title))


def map_svg(values: np.ndarray, vmin: float, vmax: float, cmap: str, title: str, *, scale: int = 1,
            ticks: int = 5) -> str:
    """The same map as SVG: the map itself an embedded PNG (its cells exact), the colour bar in vector
    form (a gradient of the colour map's 256 colours top = vmax, tick lines and labels as text, the
    title along the bar), so it scales in a paper figure."""
    import base64
    from xml.sax.saxutils import escape

    img = upscale(colormap(values, vmin, vmax, cmap), scale)
    h, w = img.shape[:2]
    h_bar = max(h, 48)
    if not vmax > vmin:
        vmax = vmin + max(abs(vmin) * 1e-6, 1e-12)
    lut = colormap(np.linspace(vmax, vmin, 256)[:, None], vmin, vmax, cmap)[:, 0]
    stops = "".join(f'<stop offset="{i / 255:.4f}" stop-color="rgb({r},{g},{b})"/>'
                    for i, (r, g, b) in enumerate(lut.tolist()) if i % 8 == 0 or i == 255)
    x0 = w + 8
    labels = _ticks(vmin, vmax, ticks, "")
    tick_svg = "".join(
        f'<line x1="{x0 + BAR_W}" x2="{x0 + BAR_W + 4}" y1="{y:.1f}" y2="{y:.1f}" stroke="black"/>'
        f'<text x="{x0 + BAR_W + 7}" y="{y + 4:.1f}" font-size="{TICK_PX}" font-family="sans-serif">{escape(t)}</text>'
        for t, y in ((t, i * (h_bar - 1) / max(ticks - 1, 1)) for i, t in enumerate(labels)))
    tw = x0 + BAR_W + 7 + max(len(t) for t in labels) * TICK_PX * 0.62 + 8
    W = int(tw + LABEL_PX + 6)
    png = base64.b64encode(png_bytes(img)).decode("ascii")
    return (f'<svg xmlns="http://www.w3.org/2000/svg" xmlns:xlink="http://www.w3.org/1999/xlink" width="{W}" '
            f'height="{h_bar}" viewBox="0 0 {W} {h_bar}">'
            f'<defs><linearGradient id="bar" x1="0" y1="0" x2="0" y2="1">{stops}</linearGradient></defs>'
            f'<image x="0" y="0" width="{w}" height="{h}" image-rendering="pixelated" '
            f'xlink:href="data:image/png;base64,{png}"/>'
            f'<rect x="{x0}" y="0" width="{BAR_W}" height="{h_bar}" fill="url(#bar)" stroke="rgb(150,150,150)"/>'
            f'{tick_svg}<text transform="translate({W - 4},{h_bar / 2:.1f}) rotate(-90)" text-anchor="middle" '
            f'font-size="{LABEL_PX}" font-family="sans-serif">{escape(title)}</text></svg>')


def map_csv(values: np.ndarray, unit: str = "") -> str:
    """A map's values as CSV: a header ``row,col0,col1,...`` (and the unit), one line per row; NaN empty."""
    v = np.asarray(values, np.float64)
    head = "row\\col" + ("" if not unit else f" ({unit})") + "," + ",".join(str(c) for c in range(v.shape[1]))
    lines = [head] + [f"{r}," + ",".join("" if not np.isfinite(x) else f"{x:.6g}" for x in v[r]) for r in range(v.shape[0])]
    return "\n".join(lines) + "\n"
