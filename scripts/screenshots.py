"""Refresh the README's screenshots: every tab of the viewer at 1600x1000 in headless Chromium.

Starts ``workbench serve`` on the bundled sample data (127.0.0.1, free ports), opens the viewer in
Debian's Chromium (Playwright), waits until the status line says ``ready t=<frame>``, then for each
tab clicks it, runs what the tab needs to show something (the timeline over the episode, a swap, a
support box, a profile, a second policy) and writes ``docs/screenshots/<tab>.png``. The server is
stopped by its own handle at the end, whatever happens.

    .venv/bin/python scripts/screenshots.py [--out docs/screenshots] [--tabs Images Attention ...]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CHROMIUM_ARGS = ["--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--no-first-run", "--no-sandbox"]


def start_server(args: list[str], timeout: float = 120.0) -> tuple[subprocess.Popen, dict]:
    exe = Path(sys.executable).parent / "workbench"
    cmd = [str(exe), "serve", "--port", "0", "--viewer-port", "0", "--quiet", *args]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        line = proc.stdout.readline()
        if line.startswith("WORKBENCH "):
            return proc, json.loads(line[len("WORKBENCH "):])
        if not line and proc.poll() is not None:
            break
    stop(proc)
    raise RuntimeError("workbench serve did not start")


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


def body_has(page, text: str, timeout_ms: int) -> bool:
    try:
        page.wait_for_function("(t) => document.body.innerText.includes(t)", arg=text, timeout=timeout_ms)
        return True
    except Exception:  # noqa: BLE001 - a tab that shows less still gets its screenshot
        return False


def prepare(page, tab: str) -> None:
    """What each tab needs before its screenshot (bounded waits)."""
    if tab == "Timeline":
        page.get_by_role("button", name="Compute predictions and saliency over the whole episode").click()
        body_has(page, "Predictions of", 60_000)
        page.wait_for_timeout(2500)
    elif tab == "Swaps":
        page.get_by_role("button", name="Swap with the donor frame").click()
        body_has(page, "d_depth = RMS", 60_000)
    elif tab == "Saliency":
        page.get_by_role("button", name="Compute the saliency timeline of this episode").click()
        page.wait_for_timeout(4000)
    elif tab == "Support":
        page.get_by_role("button", name="Draw a target box (click two corners on the RGB image)").click()
        page.get_by_role("tab", name="Images").click()
        box = page.evaluate("""() => { const p = [...document.querySelectorAll('p')].find(e =>
              e.textContent.trim().startsWith('Reference RGB + patch grid')); const i = p && p.nextElementSibling &&
              p.nextElementSibling.querySelector('img'); if (!i) return null; const r = i.getBoundingClientRect();
              return [r.x, r.y, r.width, r.height]; }""")
        if box:
            x, y, w, h = box
            page.mouse.click(x + w * 0.40, y + h * 0.27)  # around the stack of the default frame
            page.wait_for_timeout(800)
            page.mouse.click(x + w * 0.47, y + h * 0.45)
        page.get_by_role("tab", name="Support").click()
        body_has(page, "N_eff", 60_000)
    elif tab == "Latency":
        page.get_by_role("button", name="Profile the policy on this frame").click()
        body_has(page, "headroom", 90_000)
    elif tab == "Studies":  # a cell's episodes and Open: disabled, with the reason, for a study without policies
        body_has(page, "successes", 60_000)
        body_has(page, "Open is disabled", 30_000)
        page.get_by_role("button", name="Open this episode with the cell's policy").scroll_into_view_if_needed()
    elif tab == "Compare":
        sel = page.locator("label", has_text="Second policy")
        if sel.count():
            sel.first.click()
            opt = page.get_by_role("option", name="patch_mlp_act")
            if opt.count():
                opt.first.click()
                body_has(page, "RMS difference", 60_000)
    page.wait_for_timeout(1500)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "docs" / "screenshots"), help="folder for <tab>.png")
    ap.add_argument("--tabs", nargs="*", default=None, help="tabs to take (default: every tab the viewer has)")
    ap.add_argument("--serve-args", nargs=argparse.REMAINDER, default=[],
                    help="arguments for workbench serve (default: the bundled sample data)")
    a = ap.parse_args()
    exe = shutil.which("chromium")
    if exe is None:
        print("Debian's chromium is not installed (scripts/setup.sh dev installs it)", file=sys.stderr)
        return 2
    from playwright.sync_api import sync_playwright

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    proc, info = start_server(a.serve_args)
    try:
        with sync_playwright() as p:
            b = p.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)
            try:
                page = b.new_page(viewport={"width": 1600, "height": 1000})
                page.goto(info["viewer"])
                page.wait_for_selector("canvas", timeout=60_000)
                body_has(page, "ready t=", 180_000)
                page.wait_for_timeout(2000)
                # the browser's note about software WebGL is not part of the workbench
                page.evaluate("() => document.querySelectorAll('.mantine-Notification-closeButton')"
                              ".forEach(b => b.click())")
                page.wait_for_timeout(500)
                tabs = a.tabs or [t.strip() for t in page.get_by_role("tab").all_inner_texts() if t.strip()]
                for tab in tabs:
                    page.get_by_role("tab", name=tab).click()
                    page.wait_for_timeout(800)
                    prepare(page, tab)
                    path = out / f"{tab.lower()}.png"
                    page.screenshot(path=str(path))
                    print(f"wrote {path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}")
            finally:
                b.close()
    finally:
        stop(proc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
