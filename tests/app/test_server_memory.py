"""Memory of a real ``workbench serve`` on the sample data under 8 loopback clients (half viewer tabs
that close and open again, half HTTP clients asking for uncached frames, attention and saliency):
``/api/health`` accounts for every cache within the configured bound, and the resident memory
after warm-up stays within that bound plus a stated margin instead of growing without end."""

from __future__ import annotations

import time
from pathlib import Path

import httpx
import pytest
from servers import Served
from soak_load import Sampler, rss_mb, run_load

from workbench.session import CACHE_SHARES, repo_root

pytestmark = pytest.mark.slow

CACHE_MB = 64  # small, so that every cache fills and turns over within the test
# What may come on top of the caches over the server with its policies loaded: the GUI state of
# up to 4 open tabs and of tabs closed less than a collection ago (workbench.server.MemoryKeeper),
# one frame analysis in flight (its autograd buffers), and malloc's slack in its arenas. Measured
# here (2-core VM): +114 MB at the peak; without the keeper and the arena cap, +242 MB and rising.
MARGIN_MB = 120
WARM_S, SOAK_S = 15.0, 40.0


def test_rss_stays_within_the_cache_bound_under_8_clients():
    if not Path("/proc/self/status").is_file():
        pytest.skip("resident memory is read from /proc (Linux)")
    pols = repo_root() / "sample_data" / "policies"
    eps = repo_root() / "sample_data" / "episodes"
    if not (pols / "stereopatch_act").is_dir() or not (eps / "stack_extract").is_dir():
        pytest.skip("no sample data")
    with Served(["--no-warm", "--cache-mb", str(CACHE_MB)], timeout=180) as s:
        pid, api = s.info["pid"], s.api
        viewer = f"ws://127.0.0.1:{s.info['viewer_port']}"
        with httpx.Client(base_url=api, timeout=120) as c:
            ep = c.get("/api/episodes").json()["episodes"][0]["id"]
            for p in c.get("/api/policies").json()["policies"]:  # every policy loaded before the baseline
                assert c.get(f"/api/episodes/{ep}/frames/0", params={"policy": p["name"]}).status_code == 200
        run_load(api, viewer, 3.0, 2, seed=0)  # one tab and one HTTP client: every code path imported
        time.sleep(3.0)
        base = rss_mb(pid)  # the server with its policies loaded, nothing cached to speak of
        warm = run_load(api, viewer, WARM_S, 8, seed=1, reconnect_s=8.0)
        warm_rss = rss_mb(pid)
        with Sampler(pid, api, every=0.5, health_every=4) as smp:
            counts = run_load(api, viewer, SOAK_S, 8, seed=2, reconnect_s=8.0)
        with httpx.Client(base_url=api, timeout=60) as c:
            cache = c.get("/api/health").json()["cache"]
        log = "".join(s.lines)
    assert warm["errors"] == 0 and counts["errors"] == 0, (warm, counts)
    assert counts["viewer_tabs"] >= 8 and counts["http_ok"] >= 20, counts  # the load really ran
    # /api/health names every cache, each within its share of the bound
    assert set(cache["caches"]) == set(CACHE_SHARES)
    assert cache["bound_mb"] == CACHE_MB
    for name, c in cache["caches"].items():
        assert c["max_mb"] == pytest.approx(CACHE_MB * CACHE_SHARES[name] / sum(CACHE_SHARES.values()), abs=0.1)
        assert 0 <= c["mb"] <= c["max_mb"] + 1e-6, (name, c)
    assert sum(c["max_mb"] for c in cache["caches"].values()) == pytest.approx(CACHE_MB, abs=0.2)
    assert cache["total_mb"] == pytest.approx(sum(c["mb"] for c in cache["caches"].values()), abs=0.3)
    assert cache["mb"] == cache["caches"]["analysis"]["mb"] and cache["frames"] == cache["caches"]["analysis"]["entries"]
    assert cache["caches"]["observations"]["evictions"] > 0  # caches filled and turned over
    assert cache["rss_mb"] > 0
    peak = smp.peak_after(0.0)
    print(f"\nRSS with policies loaded {base:.0f} MB, after warm-up {warm_rss:.0f} MB, peak {peak:.0f} MB")
    assert peak <= base + CACHE_MB + MARGIN_MB, (
        f"resident memory {peak:.0f} MB over {base:.0f} MB with the policies loaded: more than the {CACHE_MB} MB cache bound + "
        f"{MARGIN_MB} MB margin; samples (s, MB): {[(round(t), round(r)) for t, r, _ in smp.samples[::4]]}")
    assert "Traceback" not in log
