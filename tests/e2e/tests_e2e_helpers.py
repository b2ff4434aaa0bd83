"""Helpers of the browser tests: Chromium flags, the request gate, pages with error capture."""

from __future__ import annotations

CHROMIUM_ARGS = ["--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--no-first-run", "--no-sandbox"]
LOCAL = ("http://127.0.0.1", "ws://127.0.0.1", "data:", "blob:")


class Gate:
    """Routes every request: 127.0.0.1 (and data:/blob:) passes, anything else is recorded and aborted."""

    def __init__(self) -> None:
        self.outside: list[str] = []
        self.seen: list[str] = []

    def __call__(self, route) -> None:
        url = route.request.url
        self.seen.append(url)
        if url.startswith(LOCAL):
            route.continue_()
        else:
            self.outside.append(url)
            route.abort()


def new_page(browser):
    """``(page, context)``: a fresh context and page with ``page.gate`` and ``page.errors``."""
    ctx = browser.new_context(viewport={"width": 1280, "height": 820})
    pg = ctx.new_page()
    gate = Gate()
    pg.route("**/*", gate)
    pg.gate = gate
    pg.errors = []
    pg.on("console", lambda m: pg.errors.append(m.text) if m.type == "error" else None)
    pg.on("pageerror", lambda e: pg.errors.append(f"pageerror: {e}"))
    return pg, ctx
