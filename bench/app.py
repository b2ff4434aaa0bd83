"""Benchmark of the viewer: frame change -> every panel updated, through websocket clients that speak
viser's protocol like the browser (``workbench.viewer.wsclient``).

Starts ``workbench serve`` (127.0.0.1, ephemeral ports) on the given policy and episodes, connects
one client, waits for the first frame, then changes the frame slider to frames it has not seen
(uncached: the model runs) and measures until the status line says ``ready t=<frame>``; then the
same with 4 clients changing frames at the same time. Prints one JSON line with p50/p95 in ms.

    .venv/bin/python bench/app.py [--quick] [--policy DIR] [--episodes DIR]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests" / "app"))


def _defaults() -> tuple[str, str]:
    pol = ROOT / "sample_data" / "policies" / "stereopatch_act"
    eps = ROOT / "sample_data" / "episodes" / "stack_extract"
    return str(pol), str(eps)


async def one_client(url: str, frames: list[int], revisit: bool = False) -> list[float]:
    from workbench.viewer.wsclient import HeadlessViewer

    out = []
    async with HeadlessViewer(url) as v:
        await v.wait_markdown("ready t=", timeout=180)
        for t in frames:
            t0 = time.monotonic()
            await v.set("Frame", int(t))
            t1 = await v.wait_markdown(f"ready t={t}", timeout=120)
            out.append((t1 - t0) * 1e3)
    return out


def pct(x: list[float]) -> dict:
    a = np.asarray(x)
    return {"p50_ms": round(float(np.percentile(a, 50)), 1), "p95_ms": round(float(np.percentile(a, 95)), 1),
            "n": int(a.size)}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer frames")
    dp, de = _defaults()
    ap.add_argument("--policy", default=dp)
    ap.add_argument("--episodes", default=de)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    from servers import Served

    if not Path(a.policy).exists() or not Path(a.episodes).exists():
        print(json.dumps({"error": f"missing {a.policy} or {a.episodes}; pass --policy/--episodes"}))
        return 2
    n1, n4 = (8, 4) if a.quick else (24, 8)
    t0 = time.monotonic()
    with Served(["--policy", a.policy, "--episodes", a.episodes, "--threads", str(a.threads), "--no-warm"]) as s:
        startup = time.monotonic() - t0
        url = f"ws://127.0.0.1:{s.info['viewer_port']}"
        import httpx

        eps = httpx.get(s.api + "/api/episodes", timeout=30).json()["episodes"]
        frames0 = eps[0]["frames"]
        # frame 0 is drawn on connect; then unseen frames 1..n1 (each runs the model), then revisits (cached)
        single = asyncio.run(one_client(url, list(range(1, min(n1, frames0 - 1) + 1))))
        cached = asyncio.run(one_client(url, list(range(1, min(n1, frames0 - 1) + 1))))

        async def four() -> list[list[float]]:
            # every client walks its own unseen frames of the episode at the same time
            base = min(n1, frames0 - 1) + 1
            jobs = [one_client(url, [base + i + 4 * j for j in range(n4) if base + i + 4 * j < frames0])
                    for i in range(4)]
            return await asyncio.gather(*jobs)

        multi = [x for xs in asyncio.run(four()) for x in xs]
    out = {"bench": "app", "quick": a.quick, "policy": Path(a.policy).name, "episodes": Path(a.episodes).name,
           "threads": a.threads, "startup_s": round(startup, 2),
           "frame_change_1_client_uncached": pct(single), "frame_change_1_client_cached": pct(cached),
           "frame_change_4_clients_uncached": pct(multi) if multi else None,
           "target_p95_ms": 150}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
