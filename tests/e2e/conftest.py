"""Browser end-to-end fixtures: one ``workbench serve`` for the session and one headless Debian
Chromium per module (Playwright's sync API runs an event loop that must not outlive the module).

Every request the page makes is routed through :class:`Gate`, which lets through the test's own
page loads (loopback), in-page data:/blob: URLs and requests to the very host and port that served
the page, and records and aborts anything else (websockets are checked as they open), so tests can
assert that no page asks another host."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "app"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from app_toys import make_data  # noqa: E402
from servers import Served  # noqa: E402

from tests_e2e_helpers import CHROMIUM_ARGS  # noqa: E402


@pytest.fixture(scope="session")
def e2e_data(tmp_path_factory):
    """Tiny policies and episodes, written once and only read by the browser tests."""
    return make_data(tmp_path_factory.mktemp("e2e_data"))


@pytest.fixture(scope="session")
def server(e2e_data):
    """One ``workbench serve`` for every module that uses it (each test opens its own page, so its
    own viewer tab and state); stopped by its handle when the session ends."""
    s = Served(["--policy", str(e2e_data["policies"] / "tiny_sp"), str(e2e_data["policies"] / "tiny_sp_g2"),
                "--episodes", str(e2e_data["stack"])])
    try:
        yield s
    finally:
        s.stop()


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    exe = shutil.which("chromium")
    if exe is None:
        pytest.fail("Debian's chromium is not installed (scripts/setup.sh dev installs it)")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture
def page(browser):
    """A fresh page with the request gate and console/page-error capture (``page.errors``)."""
    from tests_e2e_helpers import new_page

    pg, ctx = new_page(browser)
    try:
        yield pg
    finally:
        ctx.close()


@pytest.fixture(scope="module")
def study_server(e2e_data, tmp_path_factory):
    """``workbench serve --study DIR`` on a tiny finished study (tests/app/study_toys.py)."""
    from study_toys import make_study

    root = tmp_path_factory.mktemp("e2e_study") / "tiny"
    cells = make_study(root)
    s = Served(["--policy", str(e2e_data["policies"] / "tiny_sp"), "--episodes", str(e2e_data["stack"]),
                "--study", str(root)])
    s.study_cells = cells
    try:
        yield s
    finally:
        s.stop()
