"""A mixed load of loopback clients against a running ``workbench serve``, with the server's resident
memory sampled meanwhile (for the memory soak test and ``bench/app.py``).

Half the clients are viewer tabs (``workbench.viewer.wsclient.HeadlessViewer`` on viser's port):
each picks a policy and an episode, walks frames (the model runs for each uncached one), and
closes and opens its tab again every ``reconnect_s`` seconds. The other half are HTTP clients:
frames with a policy's prediction, their PNG images, attention and saliency of random frames. All
of them ask for frames no one asked for before, so every cache fills and keeps turning over.
"""

from __future__ import annotations

import asyncio
import random
import threading
import time
from typing import Any

import httpx
from websockets.exceptions import ConnectionClosed


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS")


class Sampler:
    """RSS of ``pid`` (and, every ``health_every`` samples, ``/api/health``'s cache report) every
    ``every`` seconds in a thread: ``samples`` = [(seconds since start, rss MB, cache dict or None)]."""

    def __init__(self, pid: int, api: str, every: float = 0.5, health_every: int = 4, headers: dict | None = None):
        self.pid, self.api, self.every, self.health_every = pid, api, every, health_every
        self.headers = headers or {}
        self.samples: list[tuple[float, float, Any]] = []
        self._stop = threading.Event()
        self._t0 = time.monotonic()
        self._th = threading.Thread(target=self._run, daemon=True, name="rss-sampler")

    def __enter__(self) -> "Sampler":
        self._th.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._th.join(10)

    def _run(self) -> None:
        i = 0
        with httpx.Client(timeout=30, headers=self.headers) as c:
            while not self._stop.is_set():
                cache = None
                if i % self.health_every == 0:
                    try:
                        cache = c.get(self.api + "/api/health").json()["cache"]
                    except (httpx.HTTPError, ValueError, KeyError):
                        cache = None
                self.samples.append((time.monotonic() - self._t0, rss_mb(self.pid), cache))
                i += 1
                self._stop.wait(self.every)

    def peak_after(self, t: float) -> float:
        return max((r for s, r, _ in self.samples if s >= t), default=float("nan"))

    def last_cache(self) -> Any:
        return next((c for _, _, c in reversed(self.samples) if c is not None), None)


async def _viewer_client(url: str, rng: random.Random, policies: list[str], episodes: list[dict], end: float,
                         reconnect_s: float, counts: dict[str, int]) -> None:
    from workbench.viewer.wsclient import HeadlessViewer, _ready

    while time.monotonic() < end:
        ep = rng.choice(episodes)
        stop_tab = min(end, time.monotonic() + reconnect_s)
        try:
            async with HeadlessViewer(url) as v:
                first = max(15.0, end - time.monotonic() + 15.0)  # a loaded machine draws the first frame late
                await v.wait(lambda v: any("ready t=" in c for c in v.markdown.values()), first)
                await v.set("Policy", rng.choice(policies))
                await v.set("Episode", ep["id"])
                while time.monotonic() < stop_tab:
                    t = rng.randrange(ep["frames"])
                    await v.set("Frame", t)
                    try:
                        await v.wait(lambda v, t=t: _ready(v, t), max(1.0, stop_tab - time.monotonic()))
                        counts["viewer_frames"] += 1
                    except TimeoutError:
                        break
        except (TimeoutError, asyncio.TimeoutError):
            counts["viewer_slow"] += 1  # not drawn in time: slow, not wrong
        except (OSError, ConnectionClosed) as e:
            counts["errors"] += 1
            counts.setdefault("error_text", f"{type(e).__name__}: {e}")
        counts["viewer_tabs"] += 1


async def _http_client(api: str, rng: random.Random, policies: list[str], episodes: list[dict], end: float,
                       counts: dict[str, int], headers: dict) -> None:
    async with httpx.AsyncClient(base_url=api, timeout=120, headers=headers) as c:
        while time.monotonic() < end:
            ep, pol = rng.choice(episodes), rng.choice(policies)
            t = rng.randrange(ep["frames"])
            kind = rng.choice(("frame", "png", "attention", "saliency"))
            try:
                r = await _http_one(c, kind, ep, pol, t, rng)
            except httpx.HTTPError as e:
                counts["errors"] += 1
                counts.setdefault("error_text", f"{kind}: {type(e).__name__}: {e}")
                continue
            if r.status_code == 200:
                counts["http_ok"] += 1
            elif not (kind == "attention" and r.status_code == 422):  # a control variant lacks attention capture
                counts["errors"] += 1
                counts.setdefault("error_text", f"{r.status_code} {r.text[:200]}")


async def _http_one(c: httpx.AsyncClient, kind: str, ep: dict, pol: str, t: int, rng: random.Random) -> httpx.Response:
    """One request of the given kind for frame ``t`` of episode ``ep`` under policy ``pol``."""
    if kind == "frame":
        return await c.get(f"/api/episodes/{ep['id']}/frames/{t}", params={"policy": pol})
    if kind == "png":
        return await c.get(f"/api/episodes/{ep['id']}/frames/{t}/{rng.choice(('rgb', 'depth_color', 'wrist'))}.png")
    if kind == "attention":
        return await c.post("/api/diagnostics/attention",
                            json={"policy": pol, "episode": ep["id"], "frame": t, "maps": True, "points": True})
    return await c.post("/api/diagnostics/saliency", json={"policy": pol, "episode": ep["id"], "frame": t, "maps": True})


def run_load(api: str, viewer_url: str, seconds: float, clients: int = 8, *, seed: int = 0,
             reconnect_s: float = 12.0, headers: dict | None = None) -> dict[str, int]:
    """``clients`` loopback clients (half viewer tabs, half HTTP) for ``seconds``; returns counts."""
    headers = headers or {}
    with httpx.Client(base_url=api, timeout=60, headers=headers) as c:
        policies = [p["name"] for p in c.get("/api/policies").json()["policies"] if p["loadable"]]
        episodes = c.get("/api/episodes").json()["episodes"]
    counts = {"viewer_frames": 0, "viewer_tabs": 0, "viewer_slow": 0, "http_ok": 0, "errors": 0}
    end = time.monotonic() + seconds

    async def main() -> None:
        n_view = clients // 2
        jobs = [_viewer_client(viewer_url, random.Random(seed * 100 + i), policies, episodes, end, reconnect_s, counts)
                for i in range(n_view)]
        jobs += [_http_client(api, random.Random(seed * 100 + 50 + i), policies, episodes, end, counts, headers)
                 for i in range(clients - n_view)]
        await asyncio.gather(*jobs)

    asyncio.run(main())
    return counts
