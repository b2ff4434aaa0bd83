"""Helpers of the browser tests: Chromium flags, the request gate, pages with error capture."""

from __future__ import annotations

import functools
from urllib.parse import urlsplit

CHROMIUM_ARGS = ["--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--no-first-run", "--no-sandbox"]
LOOPBACK = ("127.0.0.1", "localhost", "::1")
IN_PAGE = ("data:", "blob:", "about:")


def _host_port(url: str) -> tuple[str, int | None]:
    u = urlsplit(url)
    port = u.port or {"http": 80, "ws": 80, "https": 443, "wss": 443}.get(u.scheme)
    return (u.hostname or "").lower(), port


def allowed(url: str, page_url: str | None, navigation: bool, hosts: tuple[str, ...] = LOOPBACK) -> bool:
    """Whether the browser may make this request: in-page URLs (data:, blob:) always; a page load
    (top-level navigation: the test's own ``goto``) only to a loopback host (or one of ``hosts``);
    anything else only to the very host and port that served the page asking for it (its own
    origin, http or ws), never to another host or another port."""
    if url.startswith(IN_PAGE):
        return True
    host, port = _host_port(url)
    if urlsplit(url).scheme not in ("http", "https", "ws", "wss"):
        return False
    if navigation or not page_url or page_url.startswith(IN_PAGE):
        return host in hosts
    return (host, port) == _host_port(page_url)


class Gate:
    """Routes every request of a context: what :func:`allowed` admits passes, anything else is
    recorded in ``outside`` and aborted. Websockets (which routing does not see) are checked the
    same way when they open (``socket``)."""

    def __init__(self, hosts: tuple[str, ...] = LOOPBACK) -> None:
        self.hosts = hosts
        self.outside: list[str] = []
        self.seen: list[str] = []

    def __call__(self, route) -> None:
        req = route.request
        url = req.url
        self.seen.append(url)
        try:
            page_url = req.frame.url
        except Exception:  # a worker's request: no frame; its page's origin is the worker's
            page_url = None
        nav = req.is_navigation_request() and req.frame.parent_frame is None if page_url is not None else False
        if allowed(url, page_url, nav, self.hosts):
            route.continue_()
        else:
            self.outside.append(url)
            route.abort()

    def socket(self, url: str, page_url: str) -> None:
        self.seen.append(url)
        if not allowed(url, page_url, False, self.hosts):
            self.outside.append(url)


def new_page(browser, hosts: tuple[str, ...] = LOOPBACK):
    """``(page, context)``: a fresh context and page with ``page.gate`` and ``page.errors``."""
    ctx = browser.new_context(viewport={"width": 1280, "height": 820})
    gate = Gate(hosts)
    ctx.route("**/*", gate)
    pg = ctx.new_page()
    pg.gate = gate
    pg.errors = []
    pg.on("console", lambda m: pg.errors.append(m.text) if m.type == "error" else None)
    pg.on("pageerror", lambda e: pg.errors.append(f"pageerror: {e}"))
    pg.on("websocket", lambda ws: gate.socket(ws.url, pg.url))
    pg.screenshot = retrying_screenshot(pg.screenshot)
    return pg, ctx


def retrying_screenshot(shot, tries: int = 3, wait_s: float = 1.0):
    """``page.screenshot`` that retries Chromium's "Unable to capture screenshot" (the compositor
    produced no frame in time, which a loaded machine causes) up to ``tries`` times; any other error,
    or the last try's, is raised."""

    @functools.wraps(shot)
    def screenshot(*args, **kwargs):
        import time

        for attempt in range(tries):
            try:
                return shot(*args, **kwargs)
            except Exception as e:  # playwright's Error
                if "Unable to capture screenshot" not in str(e) or attempt == tries - 1:
                    raise
                time.sleep(wait_s * (attempt + 1))

    return screenshot


def colorbar_strips(img, cmaps=("viridis", "inferno", "turbo", "magma", "diverging"), min_len: int = 40,
                    width: int = 8) -> list:
    """Colour bars found in an ``(H, W, 3)`` RGB picture: vertical strips at least ``width`` px wide and
    ``min_len`` px tall whose rows are each one colour of a colour map, running monotonically over most
    of the map (what :func:`workbench.imaging.colorbar` draws). Returns ``[(x, y0, y1, cmap), ...]``."""
    import numpy as np

    a = np.asarray(img, np.int32)[..., :3]
    H, W = a.shape[:2]
    if H < min_len or W < width:
        return []
    luts = {c: _nearest(c) for c in cmaps}
    q = (a[..., 0] >> 3) * 1024 + (a[..., 1] >> 3) * 32 + (a[..., 2] >> 3)  # 5-bit colour cube index
    # rows of a strip are flat across its width (JPEG noise tolerated)
    flat = np.abs(np.diff(a, axis=1)).sum(-1) <= 30  # (H, W - 1)
    win = np.lib.stride_tricks.sliding_window_view(flat, width - 1, axis=1).all(-1)  # (H, W - width + 1)
    found: list = []
    for x in range(0, win.shape[1], 2):
        ok = win[:, x]
        if ok.sum() < min_len:
            continue
        col = q[:, x + width // 2]
        for name, (near, err) in luts.items():
            idx, good = near[col], ok & (err[col] <= 45)
            y = 0
            while y < H:
                if not good[y]:
                    y += 1
                    continue
                y1 = y
                while y1 < H and good[y1]:
                    y1 += 1
                seg = idx[y:y1]
                if (y1 - y >= min_len and _narrow(flat, (y + y1) // 2, x, width)
                        and len(np.unique(seg // 4)) >= 20 and seg.max() - seg.min() >= 150):
                    moving = np.diff(seg)
                    moving = moving[moving != 0]
                    if moving.size and max((moving < 0).mean(), (moving > 0).mean()) > 0.9:  # monotone
                        found.append((x, y, y1, name))
                y = y1
        if found and found[-1][0] == x:
            return found
    return found


def _narrow(flat, y: int, x: int, width: int, widest: int = 40) -> bool:
    """The flat run through column ``x`` of row ``y`` is at most ``widest`` px wide (a bar, not a
    smooth region of a map)."""
    row = flat[y]
    lo = x
    while lo > 0 and row[lo - 1]:
        lo -= 1
    hi = x + width - 1
    while hi < len(row) and row[hi]:
        hi += 1
    return hi - lo <= widest


@functools.lru_cache(maxsize=None)
def _nearest(cmap: str):
    """For every colour of a 5-bit colour cube (cell centres): the nearest entry of ``cmap``'s 256
    colours and its L1 distance."""
    import numpy as np

    from workbench import imaging

    lut = imaging.colormap(np.arange(256.0)[None], 0, 255, cmap)[0].astype(np.int32)
    g = np.arange(32) * 8 + 4
    cube = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    near = np.empty(len(cube), np.int32)
    err = np.empty(len(cube), np.int32)
    for i in range(0, len(cube), 4096):
        d = np.abs(cube[i:i + 4096, None, :] - lut[None]).sum(-1)
        near[i:i + 4096], err[i:i + 4096] = d.argmin(1), d.min(1)
    return near, err
