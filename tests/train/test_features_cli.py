"""``stereopatch features`` fills the feature cache that training reads (one cache, one key)."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
POLICY = ROOT / "sample_data" / "policies" / "stereopatch_act"
EPISODES = ROOT / "sample_data" / "episodes" / "stack_extract"


def _run(argv, capsys):
    from stereopatch.cli import main

    n = torch.get_num_threads()
    try:
        assert main([*argv, "--threads", "1"]) == 0  # one thread: steadiest on a shared CPU
    finally:
        torch.set_num_threads(n)
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_features_then_training_reads_them(tmp_path, capsys):
    from stereopatch.checkpoint.store import load_policy, save_policy
    from stereopatch.data.cache import FeatureCache
    from stereopatch.data.episode import list_episodes, open_episode
    from stereopatch.model.policy import build_policy
    from stereopatch.training.train import TrainConfig, train

    # the bundled policy's config, built here as training builds it: its frozen compact encoders are
    # drawn from their seed by torch's kernels, which differ in the last ulps between CPU kernel sets,
    # so the bundled weights (drawn on another machine) need not be the ones a training here draws
    bundled = load_policy(POLICY)
    fresh = tmp_path / "fresh"
    save_policy(build_policy(bundled.cfg, bundled.stats, seed=0), fresh)
    cache = tmp_path / "cache"
    argv = ["features", "--policy", str(fresh), "--episodes", str(EPISODES), "--cache-dir", str(cache), "--quiet",
            "--device", "cpu"]
    first = _run(argv, capsys)
    n_eps = len(list_episodes(EPISODES))
    frames = sum(len(open_episode(p)) for p in list_episodes(EPISODES))
    assert (first["episodes"], first["frames"], first["frames_encoded"]) == (n_eps, frames, frames)
    assert first["misses"] == n_eps and first["precision"] == {"rgb": "float32", "depth": "float32"}
    again = _run(argv, capsys)
    assert again["hits"] == n_eps and again["frames_encoded"] == 0 and again["perception_key"] == first["perception_key"]
    # the stored features are the policy's own
    pol = load_policy(fresh)
    ep = open_episode(list_episodes(EPISODES)[0])
    got = FeatureCache(cache, pol.perception).frame(ep, 3)
    want = pol.features(torch.from_numpy(ep.array("rgb", 3, 4)), torch.from_numpy(ep.array("depth", 3, 4)))
    for k in ("rgb", "depth"):
        np.testing.assert_allclose(got[k], want[k][0].numpy(), atol=1e-5)
    # a training run of the same perception reads them instead of encoding
    cfg = dataclasses.replace(pol.cfg, name="reads_cache")
    res = train(cfg, [str(EPISODES)], str(tmp_path / "run"), TrainConfig(steps=1, batch_size=4, val_fraction=0.0),
                cache_dir=str(cache), progress=False)
    assert res["cache"]["hits"] == n_eps and res["cache"]["misses"] == 0
    # the run folder names its data relative to its run.json (it moves between machines whole)
    run = json.loads((tmp_path / "run" / "run.json").read_text())
    assert run["data"] == [os.path.relpath(EPISODES, tmp_path / "run")]
    assert str(tmp_path) not in (tmp_path / "run" / "run.json").read_text()
