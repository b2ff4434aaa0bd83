"""Session: registering, path confinement, caches and their lock."""

from __future__ import annotations

import os
import threading

import numpy as np
import pytest

from workbench.session import NotFound, PathNotAllowed, Session, SessionError


def test_registry(session, app_data):
    assert session.policy_names() == ["tiny_mlp", "tiny_sp", "tiny_sp_g2"]
    assert session.episode_ids() == ["stack_extract:ep0", "stack_extract:ep1", "stack_extract:ep2"]
    d = session.policy_entry("tiny_sp").to_dict()
    assert d["grid"] == [4, 8] and d["has_attention"] and d["chunk"] == 6
    assert session.frames("stack_extract:ep1") == 4
    with pytest.raises(NotFound, match="unknown policy"):
        session.policy_entry("nope")
    with pytest.raises(SessionError, match="out of range"):
        session.observation("stack_extract:ep0", 4)


def test_paths_are_confined(session, app_data, tmp_path):
    root = app_data["root"]
    assert session.resolve("episodes/stack_extract") == (root / "episodes" / "stack_extract").resolve()
    assert session.resolve(str(root / "policies" / "tiny_sp")) == (root / "policies" / "tiny_sp").resolve()
    for bad in ("../../etc", "/etc", str(tmp_path), "episodes/../../.."):
        with pytest.raises(PathNotAllowed):
            session.resolve(bad)
    link = root / "escape"
    if not link.exists():
        os.symlink(tmp_path, link)
    with pytest.raises(PathNotAllowed):
        session.resolve("escape")
    with pytest.raises(NotFound):
        session.resolve("policies/missing")
    with pytest.raises(SessionError):
        session.resolve("")


def test_analysis_is_cached_and_computed_once(app_data):
    s = Session([app_data["policies"] / "tiny_sp"], [app_data["stack"]], data_roots=[app_data["root"]])
    calls = []
    import workbench.diagnostics.engine as engine

    real = engine.analyze_frame

    def counting(*a, **k):
        calls.append(1)
        return real(*a, **k)

    engine.analyze_frame = counting
    try:
        out = []
        ths = [threading.Thread(target=lambda: out.append(s.analysis("tiny_sp", "stack_extract:ep0", 2)))
               for _ in range(4)]
        for t in ths:
            t.start()
        for t in ths:
            t.join()
    finally:
        engine.analyze_frame = real
    assert len(calls) == 1 and len(out) == 4 and all(o is out[0] for o in out)
    assert s.cached_analysis("tiny_sp", "stack_extract:ep0", 2) is out[0]
    assert out[0].actions.shape == (6, 4) and out[0].attention.grid == (4, 8)


def test_prediction_is_the_forward_pass_cached_until_the_full_analysis(app_data):
    s = Session([app_data["policies"] / "tiny_sp"], [app_data["stack"]], data_roots=[app_data["root"]])
    eid = "stack_extract:ep0"
    assert s.cached_prediction("tiny_sp", eid, 1) is None
    p = s.prediction("tiny_sp", eid, 1)
    assert p.saliency is None and s.prediction("tiny_sp", eid, 1) is p
    assert s.cached_prediction("tiny_sp", eid, 1) is p and s.cached_analysis("tiny_sp", eid, 1) is None
    full = s.analysis("tiny_sp", eid, 1)  # the backward too; it replaces the prediction
    assert full.saliency is not None
    np.testing.assert_allclose(full.actions, p.actions, rtol=0, atol=1e-5)  # ACT's no-autograd fast path: rounding
    np.testing.assert_array_equal(full.attention.alpha, p.attention.alpha)
    assert s.cached_prediction("tiny_sp", eid, 1) is full and s.prediction("tiny_sp", eid, 1) is full
    assert ("prediction", "tiny_sp", eid, 1) not in s._analysis.data


def test_empty_session_and_bad_registrations(tmp_path):
    empty = tmp_path / "nothing"
    empty.mkdir()
    s = Session([tmp_path / "missing_policy"], [empty], data_roots=[tmp_path])
    assert s.policy_names() == [] and s.episode_ids() == []
    assert len(s.messages) == 2
    assert s.summary()["episodes"] == 0


def test_swap_support_profile(session):
    out = session.swap("tiny_sp", ("stack_extract:ep0", 1), ("stack_extract:ep1", 1), k=4)
    r = out["result"]
    assert r.k == 4 and r.d_depth >= 0 and r.d_rgb > 0
    assert set(out["chunks"]) == {"base", "depth_swapped", "rgb_swapped"}
    self_swap = session.swap("tiny_sp", ("stack_extract:ep0", 1), ("stack_extract:ep0", 1))["result"]
    assert self_swap.d_depth == 0 and self_swap.d_rgb == 0
    res = session.support(["tiny_sp", "tiny_sp_g2"], "stack_extract:ep0", 0, (19.5, 19.5, 39.5, 39.5))
    assert [r.footprint.grid for r in res] == [(4, 8), (2, 4)]
    assert res[0].footprint.rho == pytest.approx(20 * 20 * 32 / (64 * 128))
    with pytest.raises(SessionError):
        session.support(["tiny_sp"], "stack_extract:ep0", 0, (500, 500, 600, 600))
    bud = session.profile("tiny_sp", "stack_extract:ep0", 0, reps=2, warmup=0)
    assert bud[0].label == "act" and bud[0].serial_p50_ms > 0


def test_small_results_and_file_hashes_are_bounded(tmp_path, monkeypatch):
    """The session's cache of small results (timelines, profiles, automatic swaps) and the
    checkpoint hash memo keep only their newest entries."""
    import stereopatch.checkpoint.store as ck
    from workbench import session as S

    s = S.Session()
    for i in range(S.MISC_ENTRIES + 10):
        s._cached(s._misc, ("k", i), lambda i=i: i)
    assert len(s._misc.data) == S.MISC_ENTRIES
    assert s._misc.get(("k", 0)) is None and s._misc.get(("k", S.MISC_ENTRIES + 9)) == S.MISC_ENTRIES + 9
    monkeypatch.setattr(ck, "_HASH_CACHE", {})
    monkeypatch.setattr(ck, "_HASH_CACHE_ENTRIES", 3)
    for i in range(5):
        f = tmp_path / f"w{i}.bin"
        f.write_bytes(bytes([i]) * 10)
        ck.sha256_file(f, cache=True)
    assert len(ck._HASH_CACHE) == 3 and all(k[0].endswith(("w2.bin", "w3.bin", "w4.bin")) for k in ck._HASH_CACHE)
