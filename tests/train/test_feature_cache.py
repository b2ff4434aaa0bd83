import warnings

import numpy as np
import pytest
import torch

from stereopatch.config import compact_perception
from stereopatch.data.cache import FeatureCache, compute_episode_features, perception_key
from stereopatch.data.store import EpisodeMeta, EpisodeWriter, open_episode
from stereopatch.perception import Perception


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
    assert cache.stats == {"hits": 1, "misses": 1, "rebuilt_corrupt": 0}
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
