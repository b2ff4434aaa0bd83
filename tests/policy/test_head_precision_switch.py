"""Policy.set_head_precision can be switched back and forth on one policy: the ACT fast path's folded
constants (the first decoder layer's zero-input state and queries, the positional terms, the fused
projections) are kept per autocast state, so float32 after bfloat16 is the float32 policy again
(within 1e-5 of a fresh one) and bfloat16 after float32 the bfloat16 one; weight changes still
invalidate every entry."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from policy_toys import obs_list, tiny_policy, tiny_stats

from stereopatch.core.config import get_preset
from stereopatch.model.policy import build_policy

TOL = 1e-5
BF16_REL_RMS_BOUND = 0.03  # the option's stated bound (tests/policy/test_act_fast.py)


@pytest.fixture(scope="module")
def paper_cfg(tmp_path_factory):
    pytest.importorskip("transformers")
    from stereopatch.encoders.testing import tiny_paper_perception

    per = tiny_paper_perception(tmp_path_factory.mktemp("enc"), grid=(10, 20))
    cfg = dataclasses.replace(get_preset("paper", head="act"), perception=per)
    cfg = dataclasses.replace(cfg, act=dataclasses.replace(cfg.act, d_model=64, ffn_dim=128), state_dim=3, action_dim=2)
    assert cfg.act.dec_layers == 7
    return cfg


def _with_biases(p):
    """Non-zero biases, as after training: the first decoder layer's constants use b_v, b_o, b_q."""
    with torch.no_grad():
        for name, t in p.head.named_parameters():
            if t.ndim == 1 and not name.startswith(("norm", "dec_norm")):
                t.normal_(0.0, 0.2, generator=torch.Generator().manual_seed(len(name)))
    return p


def _make(kind, paper_cfg=None, seed=0):
    if kind == "toy_act":
        return _with_biases(tiny_policy("act", seed=seed))
    if kind == "toy_dp":
        return tiny_policy("dp", seed=seed)
    return _with_biases(build_policy(paper_cfg, tiny_stats(), seed=seed).eval())


@pytest.fixture(params=["toy_act", "paper_act", "toy_dp"])
def make(request):
    cfg = request.getfixturevalue("paper_cfg") if request.param == "paper_act" else None
    return lambda seed=0: _make(request.param, cfg, seed)


@pytest.fixture(scope="module")
def inputs():
    """Two observations as the policy's frozen features are computed per policy (the encoders are
    frozen and seeded by the config); only the head's precision varies."""
    return obs_list(2, seed=5)


def _obs_for(policy, obs):
    H, W = policy.cfg.perception.image_size
    if obs[0].rgb.shape[:2] == (H, W):
        return obs
    rng = np.random.default_rng(11)
    return [dataclasses.replace(o, rgb=rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
                                depth=(0.8 + 0.2 * rng.random((H, W))).astype(np.float32),
                                camera=dataclasses.replace(o.camera, width=W, height=H)) for o in obs]


def _run(policy, obs, precision):
    policy.set_head_precision(precision)
    policy.reset()  # DP (n_obs_steps > 1) would otherwise pad from the observations earlier calls saw
    noise = policy.sample_noise(len(obs), generator=torch.Generator().manual_seed(0))
    return policy.infer(obs, noise=noise).actions_normalized.astype(np.float64)


def _rel(a, b):
    return float(np.sqrt(((a - b) ** 2).mean() / (b ** 2).mean()))


def test_float32_after_bfloat16_equals_a_fresh_float32_policy(make, inputs):
    p = make()
    obs = _obs_for(p, inputs)
    low = _run(p, obs, "bfloat16")  # the first call folds the constants under bfloat16 autocast
    got = _run(p, obs, "float32")
    ref = _run(make(), obs, "float32")
    np.testing.assert_allclose(got, ref, rtol=0, atol=TOL)
    assert 0 < _rel(low, ref) < BF16_REL_RMS_BOUND


def test_switching_back_and_forth_keeps_each_precision_its_own_numbers(make, inputs):
    p = make()
    obs = _obs_for(p, inputs)
    ref32 = _run(make(), obs, "float32")
    ref16 = _run(make(), obs, "bfloat16")  # a fresh policy that only ever ran bfloat16
    for _ in range(3):
        np.testing.assert_allclose(_run(p, obs, "float32"), ref32, rtol=0, atol=TOL)
        np.testing.assert_allclose(_run(p, obs, "bfloat16"), ref16, rtol=0, atol=TOL)


def test_new_weights_invalidate_the_constants_of_both_precisions(make, inputs):
    p = make(seed=0)
    obs = _obs_for(p, inputs)
    _run(p, obs, "bfloat16")
    _run(p, obs, "float32")
    other = make(seed=1)
    p.load_state_dict(other.state_dict())  # in place: the version counters move, the storages stay
    if p.has_ema:  # DP infers with its EMA weights (not part of state_dict)
        p.load_ema_state_dict(other.ema_state_dict())
    np.testing.assert_allclose(_run(p, obs, "bfloat16"), _run(make(seed=1), obs, "bfloat16"), rtol=0, atol=TOL)
    np.testing.assert_allclose(_run(p, obs, "float32"), _run(other, obs, "float32"), rtol=0, atol=TOL)
