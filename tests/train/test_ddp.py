"""Data-parallel training: two gloo processes give the single process's loss curve at the same global
batch (the CLI path ``torchrun`` uses, started with ``stereopatch.core.distributed.launch_local``)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from stereopatch.core.config import ACTConfig, FusionConfig, WristConfig, get_preset, to_dict
from stereopatch.core.distributed import Dist, launch_local

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    from stereopatch.envs.collect import collect_episodes

    out = tmp_path_factory.mktemp("eps")
    collect_episodes("stack_extract", 3, str(out), seed=0, progress=False)
    return str(out)


def _config(tmp_path, head):
    cfg = get_preset("compact", head=head)
    per = dataclasses.replace(cfg.perception, fusion=FusionConfig(width=32, heads=2))
    # dropout 0: each process draws dropout masks for its own slice (the one stochastic difference)
    cfg = dataclasses.replace(cfg, perception=per, wrist=WristConfig(channels=(8, 16)),
                              act=ACTConfig(d_model=32, nheads=2, enc_layers=1, dec_layers=1, cvae_layers=1, ffn_dim=64,
                                            dropout=0.0),
                              dp=dataclasses.replace(cfg.dp, down_dims=(16, 32), cond_dim=32, step_embed_dim=16))
    p = tmp_path / f"{head}.json"
    p.write_text(json.dumps(to_dict(cfg)))
    return str(p)


def _curve(run):
    return np.array([json.loads(x)["loss"] for x in (run / "train_log.jsonl").read_text().splitlines()])


@pytest.mark.parametrize("head", ["act", "dp"])
def test_two_processes_give_the_single_process_loss_curve(episodes, tmp_path, head):
    from stereopatch.checkpoint.store import load_policy
    from stereopatch.cli import main

    argv = ["train", "--data", episodes, "--config", _config(tmp_path, head), "--head", head, "--steps", "5",
            "--batch-size", "8", "--val-fraction", "0", "--log-every", "1", "--cache-dir", str(tmp_path / "cache"),
            "--state-noise", "0.01", "--state-dropout", "0.2", "--quiet", "--device", "cpu"]
    n = torch.get_num_threads()
    try:
        assert main([*argv, "--out", str(tmp_path / "single"), "--threads", "1"]) == 0
    finally:
        torch.set_num_threads(n)
    res = launch_local(2, [*argv, "--out", str(tmp_path / "ddp"), "--threads", "1"], timeout_s=300)
    summary = json.loads(res[0].stdout.strip().splitlines()[-1])
    assert summary["processes"] == 2 and res[1].stdout.strip() == ""  # only the main process reports
    a, b = _curve(tmp_path / "single"), _curve(tmp_path / "ddp")
    assert len(a) == len(b) == 5
    np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)
    pa, pb = load_policy(tmp_path / "single"), load_policy(tmp_path / "ddp")
    for (ka, va), (kb, vb) in zip(pa.state_dict().items(), pb.state_dict().items()):
        assert ka == kb
        torch.testing.assert_close(vb, va, rtol=1e-4, atol=1e-5)


def test_the_global_batch_must_divide_over_the_processes():
    d = Dist(rank=1, world=2)
    assert d.shard(8) == slice(4, 8) and Dist().shard(7) == slice(0, 7)
    with pytest.raises(ValueError, match="global batch size 7 must be divisible by the number of data-parallel"):
        d.shard(7)
