import dataclasses
import warnings

import numpy as np
import pytest
import torch

from stereopatch.core.config import compact_perception
from stereopatch.data.cache import FeatureCache, compute_episode_features, perception_key
from stereopatch.data.store import EpisodeMeta, EpisodeWriter, open_episode
from stereopatch.model.perception import Perception


def _episode(path, frames=6, seed=0):
    rng = np.random.default_rng(seed)
    with EpisodeWriter(path, EpisodeMeta(fps=10, task="synthetic")) as w:
        for _ in range(frames):
            w.append({"rgb": rng.integers(0, 256, (160, 320, 3), dtype=np.uint8),
                      "depth": rng.uniform(0.8, 1.0, (160, 320)).astype(np.float32),
                      "wrist": np.zeros((64, 64, 3), np.uint8),
                      "state": rng.normal(size=4).astype(np.float32),
                      "action": rng.normal(size=4).astype(np.float32)})
        w.close({"success": True})
    return open_episode(path)


@pytest.fixture
def perception():
    return Perception(compact_perception("stereopatch"))


def test_cached_features_equal_direct_computation(tmp_path, perception):
    ep = _episode(tmp_path / "ep0")
    cache = FeatureCache(tmp_path / "cache", perception, batch_size=4)
    a = cache.get(ep)
    b = cache.get(ep)
    assert cache.stats == {"hits": 1, "misses": 1, "rebuilt_corrupt": 0, "stale_removed": 0}
    direct = perception.features(torch.from_numpy(ep.array("rgb")), torch.from_numpy(ep.array("depth")))
    for k in ("rgb", "depth"):
        assert a[k].shape == (6, 200, 64)
        np.testing.assert_array_equal(a[k], b[k])
        np.testing.assert_allclose(a[k], direct[k].numpy(), atol=1e-5)


def test_corrupted_cache_file_is_detected_and_rebuilt(tmp_path, perception):
    ep = _episode(tmp_path / "ep0")
    cache = FeatureCache(tmp_path / "cache", perception)
    good = cache.get(ep)
    path = cache.path_for(ep)
    raw = bytearray(path.read_bytes())
    raw[-100] ^= 0xFF  # flip bits inside the tensor data
    path.write_bytes(bytes(raw))
    with pytest.warns(UserWarning, match="corrupt"):
        again = cache.get(ep)
    assert cache.stats["rebuilt_corrupt"] == 1
    np.testing.assert_array_equal(again["rgb"], good["rgb"])
    path.write_bytes(b"garbage")  # not even a safetensors file
    with pytest.warns(UserWarning, match="corrupt"):
        cache.get(ep)
    assert cache.stats["rebuilt_corrupt"] == 2


def test_cache_is_never_stale(tmp_path, perception):
    ep = _episode(tmp_path / "ep0", seed=0)
    cache = FeatureCache(tmp_path / "cache", perception)
    first = cache.get(ep)
    p0 = cache.path_for(ep)
    # re-record the same episode name with other content: new fingerprint, recomputed features
    import shutil

    shutil.rmtree(tmp_path / "ep0")
    ep2 = _episode(tmp_path / "ep0", seed=1)
    assert cache.path_for(ep2) != p0
    second = cache.get(ep2)
    assert not np.array_equal(first["rgb"], second["rgb"])
    # another encoder seed or grid is another perception key
    other = Perception(compact_perception("stereopatch"))
    assert perception_key(other) == perception_key(perception)
    import dataclasses

    cfg = compact_perception("stereopatch")
    reseeded = Perception(dataclasses.replace(cfg, rgb=dataclasses.replace(cfg.rgb, seed=99)))
    assert perception_key(reseeded) != perception_key(perception)
    assert perception_key(Perception(compact_perception("stereopatch", (20, 40)))) != perception_key(perception)
    # the trainable part does not enter the key: training never invalidates the cache
    with torch.no_grad():
        for prm in perception.fusion.parameters():
            prm.add_(1.0)
    assert perception_key(perception) == perception_key(other)


def test_raw_rgbd_variant_caches_raw_patches(tmp_path):
    p = Perception(compact_perception("rgbd"))
    ep = _episode(tmp_path / "ep0", frames=3)
    feats = compute_episode_features(p, ep)
    assert set(feats) == {"raw"} and feats["raw"].shape == (3, 200, 80)


# ----------------------------------------------------------------------------------------------
# keys follow weights, preprocessing and precision; one-frame reads; stale entries


@pytest.fixture
def tiny_paper_dir(tmp_path):
    pytest.importorskip("transformers")
    from stereopatch.encoders.testing import tiny_paper_perception

    return tiny_paper_perception(tmp_path / "enc", grid=(10, 20))


def test_a_changed_encoder_weight_file_is_another_key(tmp_path, tiny_paper_dir):
    from stereopatch.encoders.testing import save_random_defm

    ep = _episode(tmp_path / "ep0", frames=3)
    a = Perception(tiny_paper_dir)
    cache_a = FeatureCache(tmp_path / "cache", a)
    fa = cache_a.get(ep)
    save_random_defm(tiny_paper_dir.depth.path, variant="tiny14", seed=7)  # the same file, other weights
    b = Perception(tiny_paper_dir)
    cache_b = FeatureCache(tmp_path / "cache", b)
    assert cache_b.key != cache_a.key
    fb = cache_b.get(ep)
    assert cache_b.stats["misses"] == 1 and cache_b.stats["hits"] == 0  # never served the old entry
    np.testing.assert_array_equal(fa["rgb"], fb["rgb"])  # the RGB encoder did not change
    assert not np.allclose(fa["depth"], fb["depth"])
    direct = b.features(torch.from_numpy(ep.array("rgb")), torch.from_numpy(ep.array("depth")))
    np.testing.assert_allclose(fb["depth"], direct["depth"].numpy(), atol=1e-5)
    # the weights, not where they live: the same weights elsewhere are the same key
    import shutil

    moved = tmp_path / "moved.pth"
    shutil.copy(tiny_paper_dir.depth.path, moved)
    c = Perception(dataclasses.replace(tiny_paper_dir, depth=dataclasses.replace(tiny_paper_dir.depth, path=str(moved))))
    assert perception_key(c) == cache_b.key


def test_a_changed_preprocessing_is_another_key(tmp_path, tiny_paper_dir, monkeypatch):
    import stereopatch.encoders.defm as defm
    from stereopatch.encoders.compact import CompactDepthEncoder

    ep = _episode(tmp_path / "ep0", frames=2)
    base = Perception(tiny_paper_dir)
    key0 = perception_key(base)
    f0 = FeatureCache(tmp_path / "cache", base).get(ep)
    monkeypatch.setattr(defm, "DEFM_MEAN", (0.3, 0.5, 0.5))  # another depth normalisation
    other = Perception(tiny_paper_dir)
    assert perception_key(other) != key0
    f1 = FeatureCache(tmp_path / "cache", other).get(ep)
    assert not np.allclose(f0["depth"], f1["depth"])
    monkeypatch.undo()
    assert perception_key(Perception(tiny_paper_dir)) == key0
    # compact encoders: their preprocessing parameters and a version bump of the class
    cfg = compact_perception("stereopatch")
    k = perception_key(Perception(cfg))
    assert perception_key(Perception(dataclasses.replace(cfg, depth=dataclasses.replace(cfg.depth, depth_scale=0.1)))) != k
    monkeypatch.setattr(CompactDepthEncoder, "preprocess_version", 99)
    assert perception_key(Perception(cfg)) != k


def test_the_precision_used_is_part_of_the_key(tiny_paper_dir):
    p = Perception(tiny_paper_dir)
    k32 = perception_key(p)
    p.depth_encoder.precision = "bfloat16"
    assert perception_key(p) != k32
    p.depth_encoder.precision = "auto"
    assert perception_key(p) == k32
    assert perception_key(p, device="cpu") == k32


def test_one_frame_reads_are_verified(tmp_path, perception):
    ep = _episode(tmp_path / "ep0", frames=5)
    cache = FeatureCache(tmp_path / "cache", perception)
    assert cache.frame(ep, 2) is None and not cache.has(ep)  # nothing stored: never computes
    full = cache.get(ep)
    for t in (0, 2, 4):
        one = cache.frame(ep, t)
        assert set(one) == {"rgb", "depth"}
        for k in one:
            np.testing.assert_array_equal(one[k], full[k][t])
    path = cache.path_for(ep)
    raw = bytearray(path.read_bytes())
    raw[-8] ^= 0xFF  # inside the last frame of the last tensor
    path.write_bytes(bytes(raw))
    with pytest.warns(UserWarning, match="cannot serve frame 4"):
        assert cache.frame(ep, 4) is None
    assert cache.frame(ep, 0) is not None  # other frames still verify


def test_one_frame_reads_serve_copies_and_refuse_a_cut_or_rewritten_file(tmp_path, perception):
    import os

    ep = _episode(tmp_path / "ep0", frames=5)
    cache = FeatureCache(tmp_path / "cache", perception)
    full = cache.get(ep)
    one = cache.frame(ep, 3)
    assert all(a.flags.writeable and a.flags.c_contiguous and a.dtype == np.float32 for a in one.values())
    one["rgb"][:] = 0  # the caller's array: the next read is unaffected
    np.testing.assert_array_equal(cache.frame(ep, 3)["rgb"], full["rgb"][3])
    with pytest.warns(UserWarning, match="cannot serve frame 5"):
        assert cache.frame(ep, 5) is None  # past the stored frames
    path = cache.path_for(ep)
    raw = path.read_bytes()
    path.write_bytes(raw[:-1000])  # cut short: safetensors' header no longer matches the file
    with pytest.warns(UserWarning, match="cannot serve frame 4"):
        assert cache.frame(ep, 4) is None
    n = int.from_bytes(raw[:8], "little")
    bad = bytearray(raw)
    bad[8:8 + n] = bad[8:8 + n].replace(b'"data_offsets":[0,', b'"data_offsets":[9,', 1)  # same size, wrong offsets
    path.write_bytes(bytes(bad))
    os.utime(path, ns=(0, 123))  # another (size, mtime): the header is parsed again
    with pytest.warns(UserWarning, match="cannot serve frame 1"):
        assert cache.frame(ep, 1) is None
    path.write_bytes(raw)
    for t in range(5):
        np.testing.assert_array_equal(cache.frame(ep, t)["depth"], full["depth"][t])


def test_entries_of_an_earlier_version_of_an_episode_are_removed(tmp_path, perception):
    import shutil

    ep = _episode(tmp_path / "ep0", seed=0)
    cache = FeatureCache(tmp_path / "cache", perception)
    cache.get(ep)
    old = cache.path_for(ep)
    shutil.rmtree(tmp_path / "ep0")
    ep2 = _episode(tmp_path / "ep0", seed=3)  # re-recorded in the same folder
    cache.get(ep2)
    assert not old.exists() and cache.path_for(ep2).exists()
    assert cache.stats["stale_removed"] == 1
    # another episode of the same name elsewhere is not touched
    ep3 = _episode(tmp_path / "other" / "ep0", seed=4)
    cache.get(ep3)
    assert cache.path_for(ep2).exists() and cache.stats["stale_removed"] == 1


def test_default_root_follows_the_environment(monkeypatch, tmp_path):
    from stereopatch.data.cache import default_cache_dir

    monkeypatch.setenv("STEREOPATCH_FEATURE_CACHE", str(tmp_path / "x"))
    assert default_cache_dir() == tmp_path / "x"
    monkeypatch.delenv("STEREOPATCH_FEATURE_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_cache_dir() == tmp_path / "xdg" / "stereopatch" / "features"


def test_episode_fingerprint_memo_matches_a_fresh_computation_and_follows_changes(tmp_path, monkeypatch):
    from stereopatch.data import cache as cache_mod
    from stereopatch.data.cache import _episode_fingerprint_fresh, episode_fingerprint

    path = tmp_path / "ep0"
    meta = EpisodeMeta(fps=10, task="synthetic")
    frame = {"rgb": np.zeros((8, 8, 3), np.uint8), "action": np.zeros(2, np.float32)}
    w = EpisodeWriter(path, meta, flush_every=100, fsync=False)
    for _ in range(3):
        w.append(frame)
    w.flush()
    ep = open_episode(path)
    fp = episode_fingerprint(ep)
    assert fp == _episode_fingerprint_fresh(ep.path)
    assert ep in cache_mod._FINGERPRINTS  # memoised for this object
    calls = []
    orig = cache_mod._episode_fingerprint_fresh
    monkeypatch.setattr(cache_mod, "_episode_fingerprint_fresh", lambda root: calls.append(root) or orig(root))
    assert episode_fingerprint(ep) == fp and calls == []  # unchanged: served from the memo
    w.append(frame)  # the episode grows while the same object is held
    w.flush()
    fp2 = episode_fingerprint(ep)
    assert len(calls) == 1 and fp2 != fp and fp2 == orig(ep.path)
    w.event(3, "note", {"text": "hello"})  # an event only (the manifest is not rewritten)
    fp3 = episode_fingerprint(ep)
    assert len(calls) == 2 and fp3 != fp2 and fp3 == orig(ep.path)
    w.close({"success": True})
    fp4 = episode_fingerprint(ep)
    assert fp4 not in (fp, fp2, fp3) and fp4 == orig(ep.path)
    # re-recorded in the same folder: the old object gets the new content's fingerprint
    import shutil

    shutil.rmtree(path)
    with EpisodeWriter(path, meta, fsync=False) as w2:
        for _ in range(4):
            w2.append({"rgb": np.ones((8, 8, 3), np.uint8), "action": np.zeros(2, np.float32)})
    fp5 = episode_fingerprint(ep)
    assert fp5 != fp4 and fp5 == orig(ep.path) == episode_fingerprint(open_episode(path))
    ep_path = ep.path
    del ep
    import gc

    gc.collect()
    assert all(e.path != ep_path for e in list(cache_mod._FINGERPRINTS.keys()))  # no entry outlives its object
