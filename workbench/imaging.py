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


def colormap(values: np.ndarray, vmin: float | None = None, vmax: float | None = None,
             cmap: str = "viridis", invalid: tuple[int, int, int] = (0, 0, 0)) -> np.ndarray:
    """``values (h, w)`` -> ``(h, w, 3) uint8`` RGB through ``cmap``; non-finite values get ``invalid``."""
    v = np.asarray(values, dtype=np.float64)
    ok = np.isfinite(v)
    lo = float(np.min(v[ok])) if vmin is None and ok.any() else (0.0 if vmin is None else float(vmin))
    hi = float(np.max(v[ok])) if vmax is None and ok.any() else (1.0 if vmax is None else float(vmax))
    scale = 255.0 / (hi - lo) if hi > lo else 0.0
    u8 = np.clip((np.where(ok, v, lo) - lo) * scale, 0, 255).astype(np.uint8)
    bgr = cv2.applyColorMap(u8, _CMAPS.get(cmap, cv2.COLORMAP_VIRIDIS))
    rgb = bgr[..., ::-1].copy()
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


def colorbar(height: int, vmin: float, vmax: float, cmap: str = "viridis", unit: str = "", width: int = 64,
             ticks: int = 5, title: str = "") -> np.ndarray:
    """A vertical colour bar ``(height, width, 3)`` with ``ticks`` labelled values (top = vmax); ``title``
    (the quantity and its unit) is written above the strip."""
    if not vmax > vmin:  # a constant map: the bar still shows the colour map, every tick reads the value
        vmax = vmin + max(abs(vmin) * 1e-6, 1e-12)
    top = 14 if title else 0
    tw = int(cv2.getTextSize(title, FONT, 0.36, 1)[0][0]) + 4 if title else 0
    width = max(width, tw)
    out = np.full((height + top, width, 3), 255, np.uint8)
    if title:
        text(out, title, (2, 10), 0.36)
    h = height
    ticks = max(2, min(ticks, h // 14 + 1))
    out[top:, 2:2 + BAR_W] = colormap(np.linspace(vmax, vmin, h)[:, None].repeat(BAR_W, 1), vmin, vmax, cmap)
    for i in range(ticks):
        y = int(round(i * (h - 1) / max(ticks - 1, 1)))
        val = vmax - i * (vmax - vmin) / max(ticks - 1, 1)
        cv2.line(out, (2 + BAR_W, top + y), (6 + BAR_W, top + y), INK, 1)
        text(out, f"{val:.3g}{unit}", (8 + BAR_W, top + min(max(y + 4, 9), h - 2)), 0.33)
    return out


def with_colorbar(img: np.ndarray, vmin: float, vmax: float, cmap: str, title: str, *, gap: int = 6) -> np.ndarray:
    """``img`` with a colour bar of ``[vmin, vmax]`` through ``cmap`` on its right, ``title`` above it
    (the quantity and its unit); the bar spans the image's height."""
    bar = colorbar(max(img.shape[0] - 14, 24), vmin, vmax, cmap, width=64, title=title)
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


def upscale(img: np.ndarray, factor: int) -> np.ndarray:
    """Nearest-neighbour upscaling by an integer factor (keeps cell edges sharp)."""
    f = max(1, int(factor))
    return np.repeat(np.repeat(img, f, axis=0), f, axis=1) if f > 1 else img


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


def mosaic(maps: np.ndarray, labels: Sequence[str], *, cell_px: int = 8, cols: int | None = None,
           cmap: str = "viridis", shared_scale: bool = False, marker: tuple[int, int] | None = None,
           title: str = "", unit: str | None = None, vrange: tuple[float, float] | None = None) -> np.ndarray:
    """Tile ``maps (n, h, w)`` as heat maps, each labelled with its max; ``marker`` outlines one
    (row, col) cell in every tile. Scales: ``vrange`` (one given range for every tile), else
    ``shared_scale`` (the range of all tiles together), else each tile its own range. With ``unit``
    (the quantity and its unit) a colour bar is drawn: one on the right for a common range, else one
    beside every tile."""
    m = np.asarray(maps, dtype=np.float64)
    n, h, w = m.shape
    cols = cols or min(n, 4)
    rows = int(np.ceil(n / cols))
    common = vrange is not None or shared_scale
    tbar = 50 if unit is not None and not common else 0
    tw, th = w * cell_px, h * cell_px
    pad, lab = 6, 16
    top = 18 if title else 0
    out = np.full((top + rows * (th + lab + pad) + pad, cols * (tw + tbar + pad) + pad, 3), 255, np.uint8)
    if title:
        text(out, title, (pad, 13), 0.45)
    if vrange is not None:
        glo, ghi = float(vrange[0]), float(vrange[1])
    else:
        glo = min(0.0, float(np.nanmin(m))) if m.size else 0.0
        ghi = float(np.nanmax(m)) if m.size else 1.0
    for i in range(n):
        r, c = divmod(i, cols)
        x0, y0 = pad + c * (tw + tbar + pad), top + pad + r * (th + lab + pad) + lab
        if common:
            lo, hi = glo, ghi
        else:
            lo = 0.0 if np.nanmin(m[i]) >= 0 else float(np.nanmin(m[i]))
            hi = float(np.nanmax(m[i]))
        hi = hi if hi > lo else lo + 1e-12
        tile = upscale(colormap(m[i], lo, hi, cmap), cell_px)
        if marker is not None:
            mr, mc = marker
            cv2.rectangle(tile, (mc * cell_px, mr * cell_px), ((mc + 1) * cell_px - 1, (mr + 1) * cell_px - 1),
                          (255, 0, 255), 1)
        out[y0:y0 + th, x0:x0 + tw] = tile
        if tbar:
            out[y0:y0 + th, x0 + tw + 2:x0 + tw + 2 + tbar - 2] = colorbar(th, lo, hi, cmap, width=tbar - 2, ticks=3)
        text(out, f"{labels[i]}  max {float(np.nanmax(m[i])):.3g}", (x0, y0 - 4), 0.38)
    if unit is not None and common:
        out = with_colorbar(out, glo, ghi, cmap, unit)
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
