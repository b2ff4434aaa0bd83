"""The ``paper`` preset follows the paper (800 head tokens at 20x40, 7 ACT decoder layers, standard DP),
old checkpoints keep their meaning, and the DP guards (execution mode, clip_sample vs normalisation)."""

from __future__ import annotations

import copy
import dataclasses
import json
from pathlib import Path

import pytest
import torch
from policy_toys import actions_for, tiny_cfg, tiny_policy, tiny_stats

from stereopatch.core.config import LEGACY_VALUES, DPConfig, PolicyConfig, from_dict, get_preset, to_dict, with_head
from stereopatch.core.executor import ChunkExecutor, default_mode
from stereopatch.heads.diffusion import SpatialSoftmax
from stereopatch.model.policy import build_policy

ROOT = Path(__file__).resolve().parents[2]
BUNDLED = ROOT / "sample_data" / "policies"


def test_paper_preset_values_follow_the_paper():
    act = get_preset("paper", head="act")
    dp = get_preset("paper", head="dp")
    assert act.perception.grid == (20, 40) and act.perception.image_size == (320, 640)
    assert act.act.token_pool == 1 and act.act.dec_layers == 7 and act.n_obs_steps == 1
    assert act.temporal_ensemble is not None  # ACT executes with temporal ensembling
    assert dp.dp.down_dims == (256, 512, 1024) and dp.dp.token_pool == 1
    assert dp.dp.obs_encoder == "spatial_softmax" and dp.dp.step_embed_dim == 256
    assert dp.n_obs_steps == 2 and dp.temporal_ensemble is None
    from stereopatch.training.train import TRAIN_RECIPES

    assert TRAIN_RECIPES["paper"] == {"steps": 80_000, "batch_size": 32}
    # the compact preset is the CPU default and keeps its pooled head tokens
    assert get_preset("compact") == PolicyConfig() and get_preset("compact").act.token_pool == 2


@pytest.fixture(scope="module")
def tiny_paper(tmp_path_factory):
    pytest.importorskip("transformers")
    from stereopatch.encoders.testing import tiny_paper_perception

    return tiny_paper_perception(tmp_path_factory.mktemp("enc"))


@pytest.mark.parametrize("head", ["act", "dp"])
def test_the_paper_head_sees_all_800_tokens(tiny_paper, head):
    cfg = dataclasses.replace(get_preset("paper", head=head), perception=tiny_paper)
    cfg = dataclasses.replace(cfg, dp=dataclasses.replace(cfg.dp, down_dims=(32, 64, 128), step_embed_dim=32),
                              act=dataclasses.replace(cfg.act, d_model=64, ffn_dim=128))
    p = build_policy(cfg, seed=0)
    assert p.head_tokens == 800
    assert p.obs.n_tokens == cfg.n_obs_steps * (800 + p.wrist.n_tokens + 1)
    if head == "act":
        assert len(p.head.decoder) == 7
    else:
        assert p.horizon == 12  # n_obs_steps - 1 + chunk = 11, rounded up to a multiple of 4
        assert p.head.global_dim == 2 * (64 + 64 + cfg.dp.token_dim)  # per step: keypoints, wrist, state
    B = 2
    feats = {k: torch.randn(B, cfg.n_obs_steps, 800, 32) for k in ("rgb", "depth")}
    wrist = torch.randint(0, 256, (B, cfg.n_obs_steps, 64, 64, 3), dtype=torch.uint8)
    state = torch.randn(B, cfg.n_obs_steps, cfg.state_dim)
    A, _ = p.forward_from_features(feats, wrist, state)
    assert A.shape == (B, cfg.chunk, cfg.action_dim) and torch.isfinite(A).all()
    loss = p.loss(feats, wrist, state, torch.randn(B, p.horizon, cfg.action_dim))["loss"]
    loss.backward()
    assert p.perception.proj_rgb.weight.grad is not None and torch.isfinite(loss)


def test_spatial_softmax_returns_the_attended_cell_centre():
    ss = SpatialSoftmax(in_dim=1, grid=(3, 4), keypoints=1)
    with torch.no_grad():
        ss.score.weight.fill_(50.0)
        ss.score.bias.zero_()
    x = torch.zeros(1, 12, 1)
    x[0, 1 * 4 + 2] = 1.0  # row 1, column 2
    kp = ss(x)
    torch.testing.assert_close(kp, torch.tensor([[1.0 / 3.0, 0.0]]), atol=1e-4, rtol=0)  # x = linspace(-1,1,4)[2]


@pytest.mark.parametrize("name", ["stereopatch_act", "stereopatch_dp", "appearance_act", "patch_mlp_act"])
def test_old_checkpoints_without_the_new_fields_keep_their_meaning(name):
    stored = json.loads((BUNDLED / name / "config.json").read_text())["policy"]
    full = from_dict(PolicyConfig, stored)
    old = copy.deepcopy(stored)
    for f in LEGACY_VALUES[DPConfig]:
        old["dp"].pop(f, None)
    again = from_dict(PolicyConfig, old)
    assert again == full
    assert again.dp.obs_encoder == "token_code" and again.act.token_pool == 2  # what they were trained with
    assert to_dict(again)["dp"]["obs_encoder"] == "token_code"


def test_a_dp_policy_built_by_hand_executes_with_its_queue():
    cfg = tiny_cfg("dp", temporal_ensemble=0.01)  # ACT's default k left in a DP config
    assert default_mode(cfg) == "queue"
    pol = build_policy(cfg, tiny_stats())
    assert ChunkExecutor(pol).mode == "queue"
    assert ChunkExecutor(pol, mode="ensemble").mode == "ensemble"  # only when asked for
    assert ChunkExecutor(tiny_policy("act")).mode == "ensemble"
    switched = with_head(tiny_cfg("act"), "dp", n_obs_steps=2)
    assert switched.temporal_ensemble is None and switched.n_obs_steps == 2
    assert with_head(switched, "act").n_obs_steps == 1


def test_clip_sample_is_refused_with_mean_std_normalisation():
    dp = dataclasses.replace(tiny_cfg("dp").dp, clip_sample=True)
    with pytest.raises(ValueError, match=r"clip_sample .* minmax normalisation; with meanstd .* standard deviation"):
        build_policy(tiny_cfg("dp", dp=dp, normalization="meanstd"), tiny_stats())
    build_policy(tiny_cfg("dp", dp=dp, normalization="minmax"), tiny_stats())
    build_policy(tiny_cfg("dp", dp=dp, normalization="auto"), tiny_stats())  # auto = minmax for DP
    build_policy(tiny_cfg("dp", dp=dataclasses.replace(dp, clip_sample=False), normalization="meanstd"), tiny_stats())
    build_policy(tiny_cfg("act", normalization="meanstd"), tiny_stats())  # ACT never clips


@pytest.mark.parametrize("head", ["act", "dp"])
def test_pre_drawn_noise_gives_the_loss_drawn_inside(head):
    """``loss_noise`` draws what ``loss`` draws from the same generator: the trainer can draw a whole
    batch's noise once and slice it (data-parallel) without changing a single-process run."""
    p = tiny_policy(head).train()
    from policy_toys import obs_list

    obs = obs_list(4)
    a = actions_for(p, 4)
    l1 = p.loss(obs, actions=a, generator=torch.Generator().manual_seed(5))["loss"]
    noise = p.loss_noise(4, torch.Generator().manual_seed(5))
    l2 = p.loss(obs, actions=a, noise=noise)["loss"]
    assert torch.equal(l1, l2)
    # two halves with the whole batch's valid-step count average to the whole-batch loss
    mask = torch.ones(4, p.horizon, dtype=torch.bool)
    mask[0, -3:] = False
    whole = p.loss(obs, actions=a, noise=noise, action_mask=mask)
    n = float(mask.sum()) / 2
    halves = [p.loss(obs[s], actions=a[s], noise={k: v[s] for k, v in noise.items()}, action_mask=mask[s],
                     valid_steps=n) for s in (slice(0, 2), slice(2, 4))]
    torch.testing.assert_close((halves[0]["loss"] + halves[1]["loss"]) / 2, whole["loss"], rtol=1e-5, atol=1e-6)
