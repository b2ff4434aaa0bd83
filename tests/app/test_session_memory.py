"""The Session's memory: what ``nbytes`` counts, every cache byte-bounded within one budget and
reported, cached analyses without the raw capture, the server's memory keeper."""

from __future__ import annotations

import dataclasses
import gc
import weakref

import numpy as np
import pytest
import torch

from workbench.session import CACHE_SHARES, Session, _LRU, nbytes


@dataclasses.dataclass
class _Holder:
    a: np.ndarray
    b: object = None
    c: dict = dataclasses.field(default_factory=dict)


def test_nbytes_counts_each_buffer_once_and_views_by_their_base():
    big = np.zeros((1000, 250), np.float32)  # 1,000,000 bytes
    assert nbytes(big) == 1_000_000
    row = big[3]  # a view keeps the whole base alive
    assert nbytes(row) == 1_000_000
    h = _Holder(a=big, b=[row, big[:10], (big,)], c={"x": big.T, "s": "abcd"})
    n = nbytes(h)
    assert 1_000_000 + 4 <= n <= 1_000_000 + 4 + 64 * 8  # one buffer, the string, a few objects
    t = torch.zeros(1000, 100)  # 400,000 bytes
    assert nbytes([t, t[5], t.view(-1)]) == 400_000 + 64
    assert nbytes({"k": np.ones(10, np.float64), "t": torch.ones(3, dtype=torch.float64)}) == 80 + 24 + 64 + 1 + 1
    assert nbytes(None) == 0 and nbytes(3.5) == 0
    cyc: list = []
    cyc.append(cyc)
    assert nbytes(cyc) == 64


def test_lru_is_bounded_by_bytes_and_by_entries():
    lru = _LRU(10_000, nbytes, max_entries=3)
    for i in range(5):
        lru.put(i, np.zeros(100, np.float64))  # 800 bytes each
    assert len(lru) == 3 and lru.get(0) is None and lru.get(4) is not None and lru.evictions == 2
    assert lru.bytes == 2400
    lru.put("big", np.zeros(1000, np.float64))  # 8000 bytes: the oldest go until it fits
    assert lru.bytes <= 10_000 and lru.get("big") is not None
    info = lru.info()
    assert info["max_entries"] == 3 and info["entries"] == len(lru) and info["mb"] == round(lru.bytes / 2 ** 20, 1)


def test_every_cache_has_its_share_of_one_budget_and_is_reported(app_data):
    s = Session(sorted(app_data["policies"].iterdir()), [app_data["stack"]], data_roots=[app_data["root"]],
                cache_mb=32)
    eid = "stack_extract:ep0"
    for t in range(4):
        s.analysis("tiny_sp", eid, t)
    s.saliency_timeline("tiny_sp", eid)
    rep = s.summary()["cache"]
    assert rep["bound_mb"] == 32 and set(rep["caches"]) == set(CACHE_SHARES)
    total = sum(CACHE_SHARES.values())
    for name, c in rep["caches"].items():
        assert c["max_mb"] == pytest.approx(32 * CACHE_SHARES[name] / total, abs=0.05)
    assert sum(c["max_mb"] for c in rep["caches"].values()) == pytest.approx(32, abs=0.1)
    a, o, r = rep["caches"]["analysis"], rep["caches"]["observations"], rep["caches"]["results"]
    assert a["entries"] == 4 and rep["frames"] == 4 and o["entries"] == 4 and r["entries"] == 1
    # the reported sizes are what the cached values hold
    want_obs = sum(nbytes(v) for v, _ in s._obs.data.values())
    assert s._obs.bytes == want_obs and o["mb"] == round(want_obs / 2 ** 20, 1)
    assert s._misc.bytes == nbytes(s.cached_timeline("tiny_sp", eid)) > 4 * 8 * 5
    assert rep["total_mb"] == pytest.approx(sum(c["mb"] for c in rep["caches"].values()), abs=0.2)
    assert rep["rss_mb"] is None or rep["rss_mb"] > 50
    with pytest.raises(ValueError, match="at least 16"):
        Session(cache_mb=8)


def test_cached_analysis_keeps_no_raw_capture_and_its_size_covers_it(app_data):
    s = Session([app_data["policies"] / "tiny_sp"], [app_data["stack"]], data_roots=[app_data["root"]], cache_mb=16)
    a = s.analysis("tiny_sp", "stack_extract:ep1", 2)
    assert a.trace is None and a.attention is not None and a.saliency is not None
    (_, counted), = s._analysis.data.values()
    arrays = a.attention.alpha.nbytes + a.attention.depth.nbytes + a.actions.nbytes
    assert counted >= arrays + a.attention.b_row.nbytes
    a.attention.statistics()  # computed lazily: already counted
    assert nbytes(a) <= counted
    p = s.prediction("tiny_sp", "stack_extract:ep1", 3)
    assert p.trace is None and p.saliency is None


def test_analysis_cache_holds_its_bound(app_data):
    s = Session([app_data["policies"] / "tiny_sp"], [app_data["stack"]], data_roots=[app_data["root"]], cache_mb=16)
    one = s.analysis("tiny_sp", "stack_extract:ep0", 0)
    size = s._analysis.bytes
    s._analysis.max_bytes = int(size * 2.5)  # room for two analyses
    for e in ("stack_extract:ep0", "stack_extract:ep1", "stack_extract:ep2"):
        for t in range(4):
            s.analysis("tiny_sp", e, t)
            assert s._analysis.bytes <= s._analysis.max_bytes
    assert len(s._analysis) == 2 and s._analysis.evictions == 10
    assert s.cached_analysis("tiny_sp", "stack_extract:ep0", 0) is None
    ref = weakref.ref(one)
    del one
    gc.collect()
    assert ref() is None  # an evicted analysis is really gone


def test_memory_keeper_collects_cycles_after_a_poke():
    from workbench.server import MemoryKeeper

    class Node:
        pass

    gc.disable()
    try:
        n = Node()
        n.self = n
        n.payload = np.ones(1 << 16)
        ref = weakref.ref(n)
        del n
        assert ref() is not None  # a cycle: only the collector frees it
        k = MemoryKeeper(period_s=3600, settle_s=0.05).start()
        try:
            k.poke()
            for _ in range(200):
                if k.runs:
                    break
                import time

                time.sleep(0.02)
            assert k.runs == 1 and ref() is None and k.last_ms >= 0
        finally:
            k.stop()
        assert not k._thread.is_alive()
    finally:
        gc.enable()


def test_feature_memo_entries_hold_their_own_bytes_only():
    """A batch encoded at once is stored row by row: each entry keeps its own tokens, not the whole
    batch's buffer (else the memo's byte count understated what it kept alive by up to the batch size)."""
    from stereopatch.core.config import compact_perception
    from stereopatch.encoders.memo import FeatureMemo, attach_memo
    from stereopatch.model.perception import Perception

    p = Perception(compact_perception())
    memo = FeatureMemo()
    attach_memo(p, memo)
    g = torch.Generator().manual_seed(0)
    x = torch.randint(0, 256, (4, 160, 320, 3), generator=g, dtype=torch.uint8)
    out = p.rgb_encoder(x)
    assert len(memo) == 4
    stored = {v.untyped_storage().data_ptr(): v.untyped_storage().nbytes() for v in memo._data.values()}
    assert len(stored) == 4 and sum(stored.values()) == memo.bytes == out.numel() * 4
    assert torch.equal(p.rgb_encoder(x[[1]])[0], out[1])  # served from the memo, unchanged
