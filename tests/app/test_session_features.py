"""The Session reads stored frozen features (``stereopatch features``): after one pass over an episode no
panel of any frame runs an encoder, with the same numbers as encoding; every other frame is encoded once
at most (the shared memo); latency profiles still time the real encoders."""

import numpy as np
import pytest

from stereopatch.encoders.base import FrozenEncoder
from workbench.session import Session


def _session(app_data, cache):
    return Session([app_data["policies"] / "tiny_sp"], [app_data["stack"]], data_roots=[app_data["root"]],
                   feature_cache=cache)


def test_session_serves_frames_from_the_feature_cache(app_data, tmp_path, monkeypatch):
    from stereopatch.checkpoint.store import load_policy
    from stereopatch.training.features import precompute

    cache = tmp_path / "features"
    eid = next(e for e in _session(app_data, cache).episode_ids() if e.endswith("ep1"))
    plain = _session(app_data, False)  # no disk cache: every frame encoded (once)
    ref = [plain.analysis("tiny_sp", eid, t) for t in range(4)]
    ref_swap = plain.swap("tiny_sp", (eid, 0), (eid, 3))["result"]
    assert plain.features.summary()["memo_misses"] == 8  # 4 frames x (RGB + depth), each encoded once
    precompute(load_policy(app_data["policies"] / "tiny_sp"), [app_data["stack"] / "ep1"], str(cache), progress=False)

    calls = []
    real = FrozenEncoder.encode_raw
    monkeypatch.setattr(FrozenEncoder, "encode_raw", lambda self, raw: calls.append(raw.shape[0]) or real(self, raw))
    s = _session(app_data, cache)
    for t in (2, 0, 3, 1):
        a = s.analysis("tiny_sp", eid, t)
        np.testing.assert_allclose(a.actions, ref[t].actions, atol=1e-5)
        np.testing.assert_allclose(a.saliency.map, ref[t].saliency.map, rtol=1e-4, atol=1e-7)
    sw = s.swap("tiny_sp", (eid, 0), (eid, 3))["result"]
    assert sw.d_depth == pytest.approx(ref_swap.d_depth, abs=1e-6) and sw.d_rgb == pytest.approx(ref_swap.d_rgb, abs=1e-6)
    assert calls == []  # nothing encoded: every frame came from the cache
    summ = s.features.summary()  # 4 distinct frames read from disk (the swap found them in the memo)
    assert summ["frames_from_disk_cache"] == 4 and summ["frames_not_in_disk_cache"] == 0 and summ["memo_misses"] == 0

    other = next(e for e in s.episode_ids() if e.endswith("ep0"))  # not in the cache: encoded once, then memoised
    s.analysis("tiny_sp", other, 1)
    s.swap("tiny_sp", (other, 1), (eid, 2))
    assert calls == [1, 1] and s.features.summary()["frames_not_in_disk_cache"] >= 1

    calls.clear()
    s.profile("tiny_sp", eid, 0, reps=2, warmup=0)  # the profile times the real encoders, memo or not
    assert len(calls) >= 4


def test_read_ahead_reads_the_frame_and_its_features_and_computes_nothing(app_data, tmp_path, monkeypatch):
    """``Session.read_ahead`` (the viewer calls it for the next frame while idle): the observation and
    the stored features of a frame, no encoder, no model; then that frame's analysis reads neither
    again and equals the analysis without reading ahead. Nothing for a policy not loaded yet, a frame
    outside the episode or a frame already analysed."""
    from stereopatch.checkpoint.store import load_policy
    from stereopatch.training.features import precompute

    cache = tmp_path / "features"
    precompute(load_policy(app_data["policies"] / "tiny_sp"), [app_data["stack"] / "ep1"], str(cache), progress=False)
    s = _session(app_data, cache)
    eid = next(e for e in s.episode_ids() if e.endswith("ep1"))
    assert s.read_ahead("tiny_sp", eid, 1) is False  # not loaded: reading ahead never loads a policy
    ref = _session(app_data, cache).prediction("tiny_sp", eid, 1)
    s.prediction("tiny_sp", eid, 0)  # loads the policy
    calls, reads = [], []
    monkeypatch.setattr(FrozenEncoder, "encode_raw", lambda self, raw: calls.append(raw.shape[0]))
    real_obs = type(s.episode(eid)).observation
    monkeypatch.setattr(type(s.episode(eid)), "observation", lambda ep, t: reads.append(t) or real_obs(ep, t))
    n = s.features.summary()["frames_from_disk_cache"]
    assert s.read_ahead("tiny_sp", eid, 1) is True
    assert reads == [1] and calls == [] and s.cached_prediction("tiny_sp", eid, 1) is None  # read, not computed
    assert s.features.summary()["frames_from_disk_cache"] == n + 1
    a = s.prediction("tiny_sp", eid, 1)
    assert reads == [1] and calls == [] and s.features.summary()["frames_from_disk_cache"] == n + 1  # nothing re-read
    np.testing.assert_array_equal(a.actions, ref.actions)
    assert s.read_ahead("tiny_sp", eid, 1) is False  # analysed already
    assert s.read_ahead("tiny_sp", eid, s.frames(eid)) is False and s.read_ahead("tiny_sp", eid, -1) is False
    assert reads == [1]
