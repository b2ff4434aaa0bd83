"""E-stop banner latency of the viewer, for ``bench/app.py`` (key ``estop_banner_ms_p95``).

A headless viewer client (``workbench.viewer.wsclient``, viser's protocol as the browser speaks it)
watches a running ``workbench serve`` while a live rollout runs there (the task's scripted expert in
the embedded simulator, 1 Hz so it is still running at the first e-stop, which then holds it). Each
round latches the e-stop through the API, waits until the banner (the HTML element whose
``data-latched`` is that latch's time) reaches the client, and clears it again. Latency = the wall
time the client received the banner minus the latch's wall time (``estop.latched_at_ms``), ms.
What a browser adds to draw it is measured by ``tests/e2e/test_live_and_hosts.py``."""

from __future__ import annotations

import asyncio
import time

import httpx
import numpy as np

from workbench.viewer.wsclient import HeadlessViewer


async def estop_banner(url: str, api: str, rounds: int = 5, env: str = "sim:stack_extract") -> dict:
    def post(path: str, **body) -> dict:
        r = httpx.post(api + path, json=body or None, timeout=60)
        r.raise_for_status()
        return r.json()

    out: list[float] = []
    async with HeadlessViewer(url) as v:
        await v.wait_markdown("ready t=", timeout=180)
        v.html_log = []
        post("/api/rollout/start", env=env, policy="expert", rate=1)
        try:
            await v.wait_markdown(f"**LIVE** {env}", timeout=120)
            for _ in range(rounds):
                at = post("/api/rollout/estop")["estop"]["latched_at_ms"]
                mark = f'data-latched="{at}"'
                await v.wait(lambda c: any(mark in h for _, h in c.html_log), timeout=30)
                got = next(t for t, h in v.html_log if mark in h)
                out.append(got * 1e3 - at)
                post("/api/rollout/clear_estop")
                await v.wait(lambda c: not c.has_html("estop-banner"), timeout=30)
        finally:
            httpx.post(api + "/api/rollout/stop", timeout=60)
    a = np.asarray(out)
    return {"p50_ms": round(float(np.percentile(a, 50)), 1), "p95_ms": round(float(np.percentile(a, 95)), 1),
            "max_ms": round(float(a.max()), 1), "n": int(a.size)}


def measure(url: str, api: str, rounds: int = 5) -> dict:
    t0 = time.monotonic()
    r = asyncio.run(estop_banner(url, api, rounds))
    return {**r, "seconds": round(time.monotonic() - t0, 1)}
