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
