"""Benchmark of the viewer: frame change -> every panel updated, through websocket clients that speak
viser's protocol like the browser (``workbench.viewer.wsclient``).

Starts ``workbench serve`` (127.0.0.1, ephemeral ports) on the given policy and episodes, connects
one client, waits for the first frame, then changes the frame slider to frames it has not seen
(uncached: the model runs) and measures until the status line says ``ready t=<frame>``; then the
same with 4 clients changing frames at the same time. Prints one JSON line with p50/p95 in ms.

Two more figures of the server's limits:

- ``p95_ms_while_heavy_request``: frame requests (``GET .../frames/{t}?policy=``, uncached: the model
  runs) while a maximal profile (100 reps, 10 warm-up per stage) runs in another request; the
  requests sent while the profile still ran count (goal < 1000 ms);
- ``playback_fps_achieved``: one client presses play at 10 fps; the frames it sees drawn per second
  (status ``playing t=<frame>``; goal >= 9.5);
- ``memory_growth_mb_chunked_300mb``: the server's resident memory growth (peak, sampled every 10 ms)
  while a 300 MB request body arrives with ``Transfer-Encoding: chunked`` (goal < 16 MB);
- ``rss_growth_mb_8_clients``: a second server with ``--cache-mb 64`` under 8 loopback clients (4 viewer
  tabs that close and reopen, 4 HTTP clients asking for uncached frames, attention, saliency;
  ``tests/app/soak_load.py``) for 20 s of warm-up and 40 s (15 s with --quick): the peak resident memory
  over the server with its policies loaded (goal <= the 64 MB budget + 120 MB, docs/app.md "Memory");
- ``estop_banner_ms_p95``: e-stop latched during a live rollout -> the viewer's banner reaches a
  client (``bench/estop_banner.py``; 5 latches with --quick, else 10; goal < 200 ms);
- ``deep_link_restore_ms_p50``: a deep link opened -> the status line says ``ready t=<frame>`` of the
  linked episode and frame: a new client connects and sends the page's query as the browser's script
  does (``workbench/viewer/links.py``), on frames no client has asked for (the model runs); 3 links
  with --quick, else 6;
- ``gallery_open_ms_p50``: the Gallery on a campaign of 100 recorded episodes (tiny 64x128 frames,
  ``tests/app/gallery_toys.py``) registered with a third server: one open = its failed episodes listed,
  sorted (``GET /api/gallery/episodes``), and the first page's 12 thumbnails drawn
  (``GET /api/gallery/thumb.png``, each the episode's failure frame); 5 opens: the first one
  (``cold_ms``) reads the results file and the recordings, the others find the rows, failure frames
  and thumbnails cached (``workbench/triage.py``) as a reopened gallery does;
- ``closed_loop_probe_overhead``: a closed-loop probe's paired run over two plain campaigns, from
  ``bench/closed_loop_probe.py`` (its whole line under ``closed_loop_probe``; --quick passed on).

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
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from workbench.viewer.wsclient import HeadlessViewer, frame_change_ms  # noqa: E402


def _defaults() -> tuple[str, str]:
    pol = ROOT / "sample_data" / "policies" / "stereopatch_act"
    eps = ROOT / "sample_data" / "episodes" / "stack_extract"
    return str(pol), str(eps)


async def one_client(url: str, frames: list[int]) -> list[float]:
    """Frame-change-to-every-panel milliseconds of one headless client (``wsclient.frame_change_ms``)."""
    return await frame_change_ms(url, frames)


async def playback(url: str, fps: float = 10.0, seconds: float = 6.0) -> dict:
    """Press play at ``fps`` and count the frames the client sees drawn (status ``playing t=<frame>``)
    over ``seconds``: ``fps_achieved`` = (distinct frames shown - 1) / time from the first to the last."""
    import re

    from workbench.viewer.controls import PAUSE, PLAY

    async with HeadlessViewer(url) as v:
        await v.wait_markdown("ready t=", timeout=180)
        await v.set("Play fps", float(fps))
        v.log = []
        await v.set("Playback", PLAY)
        await asyncio.sleep(seconds)
        await v.set("Playback", PAUSE)
        log = list(v.log)
        await v.wait_markdown("ready t=", timeout=120)
    shown: list[tuple[float, int]] = []
    for ts, text in log:
        m = re.search(r"\*\*playing\*\* t=(\d+)", text)
        if m and (not shown or shown[-1][1] != int(m.group(1))):
            shown.append((ts, int(m.group(1))))
    span = shown[-1][0] - shown[0][0] if len(shown) > 1 else 0.0
    steps = [(b[1] - a[1]) for a, b in zip(shown, shown[1:])]
    skipped = sum(max(d - 1, 0) for d in steps if d > 0)
    return {"fps_requested": fps, "fps_achieved": round((len(shown) - 1) / span, 2) if span > 0 else 0.0,
            "frames_shown": len(shown), "frames_skipped": skipped, "seconds": round(span, 2)}


async def deep_link_ms(url: str, views: list[tuple[str, str, int]]) -> list[float]:
    """For each ``(policy, episode, frame)``: connect a new client, send the link's query the way the
    page's script does, and time until the status line says ``ready t=<frame>`` of that episode."""
    from workbench.viewer import links
    from workbench.viewer.relay import RELAY_LABEL

    out = []
    for pol, eid, t in views:
        t0 = time.monotonic()
        async with HeadlessViewer(url) as v:
            await v.set(RELAY_LABEL, f"url|{time.time_ns()}|?" + links.query(policy=pol, episode=eid, frame=t))
            end = f"ready t={t}"
            t1 = await v.wait(lambda v: any(c.rstrip().endswith(end) and c.startswith(f"{eid} frame {t} ")
                                            for c in v.markdown.values()), 180.0)
        out.append((t1 - t0) * 1e3)
    return out


def pct(x: list[float]) -> dict:
    a = np.asarray(x)
    return {"p50_ms": round(float(np.percentile(a, 50)), 1), "p95_ms": round(float(np.percentile(a, 95)), 1),
            "n": int(a.size)}


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS")


def while_heavy(api: str, policy: str, episode: str, frames: list[int]) -> dict:
    """Frame requests while a maximal profile runs (see the module docstring)."""
    import threading

    import httpx

    done, prof = threading.Event(), {}

    def heavy() -> None:
        t0 = time.monotonic()
        r = httpx.post(api + "/api/diagnostics/profile", timeout=1800,
                       json={"policy": policy, "episode": episode, "reps": 100, "warmup": 10, "hz": 29.5})
        prof.update(status=r.status_code, seconds=round(time.monotonic() - t0, 1))
        done.set()

    th = threading.Thread(target=heavy, daemon=True)
    th.start()
    end = time.monotonic() + 120
    while "profiling" not in httpx.get(api + "/api/health", timeout=30).json()["progress"]["message"]:
        if done.is_set() or time.monotonic() > end:
            raise RuntimeError(f"the profile did not start: {prof}")
        time.sleep(0.05)
    lat = []
    for t in frames:
        if done.is_set():
            break  # only requests sent while the profile runs count
        t0 = time.monotonic()
        r = httpx.get(f"{api}/api/episodes/{episode}/frames/{t}", params={"policy": policy}, timeout=1800)
        assert r.status_code == 200, r.text
        lat.append((time.monotonic() - t0) * 1e3)
    th.join()
    return {**pct(lat), "profile_s": prof.get("seconds"), "profile_status": prof.get("status")}


def chunked_growth(port: int, pid: int, total: int = 300 << 20) -> dict:
    """Peak resident-memory growth of the server while a chunked body of ``total`` bytes arrives."""
    import threading

    from servers import chunked_upload

    base = rss_mb(pid)
    peak, stop = [base], threading.Event()

    def sample() -> None:
        while not stop.is_set():
            peak[0] = max(peak[0], rss_mb(pid))
            time.sleep(0.01)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    sent, answer = chunked_upload(port, total)
    time.sleep(1.0)  # whatever the server does with the body after reading it
    stop.set()
    th.join()
    return {"growth_mb": round(peak[0] - base, 1), "sent_mb": round(sent / 2 ** 20, 1),
            "answer": answer.split(b"\r\n", 1)[0].decode("latin-1")}


def soak_growth(policy_dirs: list[str], episodes: str, seconds: float, cache_mb: int = 64) -> dict:
    """Peak RSS growth of a fresh server under 8 clients (see the module docstring)."""
    import httpx
    from servers import Served
    from soak_load import Sampler, rss_mb, run_load

    args = ["--no-warm", "--cache-mb", str(cache_mb), "--episodes", episodes]
    for p in policy_dirs:
        args += ["--policy", p]
    with Served(args, timeout=180) as s:
        pid, api, viewer = s.info["pid"], s.api, f"ws://127.0.0.1:{s.info['viewer_port']}"
        with httpx.Client(base_url=api, timeout=120) as c:
            ep = c.get("/api/episodes").json()["episodes"][0]["id"]
            for p in c.get("/api/policies").json()["policies"]:
                c.get(f"/api/episodes/{ep}/frames/0", params={"policy": p["name"]})
        run_load(api, viewer, 3.0, 2, seed=0)
        time.sleep(3.0)
        base = rss_mb(pid)
        run_load(api, viewer, min(20.0, seconds), 8, seed=1, reconnect_s=8.0)
        with Sampler(pid, api, every=0.5) as smp:
            counts = run_load(api, viewer, seconds, 8, seed=2, reconnect_s=8.0)
        cache = httpx.get(api + "/api/health", timeout=60).json()["cache"]
    return {"growth_mb": round(smp.peak_after(0.0) - base, 1), "base_mb": round(base, 1), "cache_mb": cache_mb,
            "caches_total_mb": cache["total_mb"], "seconds": seconds, **counts}


def gallery_open(policy: str, episodes: str, n: int = 100, reps: int = 5) -> dict:
    """``gallery_open_ms_p50`` (see the module docstring)."""
    import tempfile

    import httpx

    from gallery_toys import write_campaign
    from servers import Served

    with tempfile.TemporaryDirectory(prefix="bench-gallery-") as tmp:
        res = write_campaign(Path(tmp), Path(policy), n=n, frames=6, name="bench")
        with Served(["--policy", policy, "--episodes", episodes, "--no-warm", "--data-root", tmp, episodes]) as s:
            r = httpx.post(s.api + "/api/gallery/sources", json={"path": str(res)}, timeout=60)
            r.raise_for_status()
            sid = r.json()["id"]
            ms = []
            with httpx.Client(base_url=s.api, timeout=60) as c:  # one connection, as a browser keeps it
                for _ in range(reps):
                    t0 = time.perf_counter()
                    rows = c.get("/api/gallery/episodes", params={"source": sid, "outcome": "failed", "sort": "index",
                                                                  "limit": 100}).json()["rows"]
                    for row in rows[:12]:
                        c.get("/api/gallery/thumb.png", params={"source": sid, "index": row["index"]}).raise_for_status()
                    ms.append((time.perf_counter() - t0) * 1e3)
    return {**pct(ms), "cold_ms": round(ms[0], 1), "episodes": n, "listed": len(rows)}


def closed_loop_probe(quick: bool) -> dict:
    """bench/closed_loop_probe.py's JSON line (``closed_loop_probe_overhead``), or its error."""
    import subprocess

    p = subprocess.run([sys.executable, str(ROOT / "bench" / "closed_loop_probe.py"), *(["--quick"] if quick else [])],
                       capture_output=True, text=True, timeout=3600, cwd=ROOT)
    if p.returncode != 0 or not p.stdout.strip():
        return {"error": (p.stderr.strip().splitlines() or ["no output"])[-1]}
    return json.loads(p.stdout.strip().splitlines()[-1])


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
        play = asyncio.run(playback(url, 10.0, 4.0 if a.quick else 8.0))  # one client
        pname = httpx.get(s.api + "/api/policies", timeout=30).json()["policies"][0]["name"]
        ep_h = eps[1] if len(eps) > 1 else eps[0]  # frames no viewer client has asked for
        heavy = while_heavy(s.api, pname, ep_h["id"], list(range(ep_h["frames"]))[:8 if a.quick else 16])
        chunked = chunked_growth(s.info["api_port"], s.info.get("pid", s.proc.pid))
        from estop_banner import measure as banner_latency  # bench/estop_banner.py

        banner = banner_latency(url, s.api, 5 if a.quick else 10)
        ep_l = eps[-1]  # the last episode's last frames: no client has asked for them
        nl = 3 if a.quick else 6
        views = [(pname, ep_l["id"], ep_l["frames"] - 1 - 2 * i) for i in range(nl) if ep_l["frames"] - 1 - 2 * i > 16]
        deep = asyncio.run(deep_link_ms(url, views))
    soak = soak_growth([a.policy], a.episodes, 15.0 if a.quick else 40.0)
    gallery = gallery_open(a.policy, a.episodes)
    probe = closed_loop_probe(a.quick)
    out = {"bench": "app", "quick": a.quick, "policy": Path(a.policy).name, "episodes": Path(a.episodes).name,
           "threads": a.threads, "startup_s": round(startup, 2),
           "frame_change_1_client_uncached": pct(single), "frame_change_1_client_cached": pct(cached),
           "frame_change_4_clients_uncached": pct(multi) if multi else None,
           "target_p95_ms": 150,
           "playback_fps_achieved": play["fps_achieved"], "playback": play, "target_playback_fps_achieved": 9.5,
           "p95_ms_while_heavy_request": heavy["p95_ms"], "while_heavy_request": heavy,
           "target_p95_ms_while_heavy_request": 1000,
           "memory_growth_mb_chunked_300mb": chunked["growth_mb"], "chunked_300mb": chunked,
           "target_memory_growth_mb_chunked_300mb": 16,
           "rss_growth_mb_8_clients": soak["growth_mb"], "soak_8_clients": soak,
           "target_rss_growth_mb_8_clients": 64 + 120,
           "estop_banner_ms_p95": banner["p95_ms"], "estop_banner": banner, "target_estop_banner_ms_p95": 200,
           "deep_link_restore_ms_p50": pct(deep)["p50_ms"] if deep else None, "deep_link_restore": pct(deep) if deep else None,
           "gallery_open_ms_p50": gallery["p50_ms"], "gallery_open": gallery,
           "closed_loop_probe_overhead": probe.get("closed_loop_probe_overhead"), "closed_loop_probe": probe}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
