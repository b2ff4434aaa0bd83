"""The Policy API on tiny policies: every perception variant with both heads, capture vs fast path,
batched inference, DP noise semantics, token-level differentiability, EMA, observation history."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from policy_toys import ACTION, CHUNK, STATE, actions_for, obs_list, tiny_cfg, tiny_policy

from stereopatch.core.config import PERCEPTION_VARIANTS
from stereopatch.model.policy import TIMING_KEYS, Policy, validate_config
from stereopatch.core.types import ObservationBatch, ShapeError


@pytest.mark.parametrize("head", ["act", "dp"])
@pytest.mark.parametrize("variant", PERCEPTION_VARIANTS)
def test_every_variant_infers_and_trains_with_both_heads(variant, head):
    p = tiny_policy(head, variant)
    obs = obs_list(3, seed=1)
    out1 = p.infer(obs[0], capture=True)
    assert out1.actions.shape == (CHUNK, ACTION) and out1.actions_normalized.shape == (CHUNK, ACTION)
    assert np.isfinite(out1.actions).all()
    assert out1.trace is not None and out1.trace.wrist.shape == (1, p.wrist.n_tokens, p.obs.width)
    assert out1.trace.T_sp.shape == (1, p.perception.n_tokens, p.perception.out_dim)
    assert set(TIMING_KEYS) <= set(out1.timing)
    outB = p.infer(obs)
    assert outB.actions.shape == (3, CHUNK, ACTION)
    # one optimiser step on the trainable parts moves the loss and keeps everything finite
    p.train()
    opt = torch.optim.Adam(p.trainable_parameters(), lr=1e-3, foreach=True)
    g = torch.Generator().manual_seed(0)
    loss = p.loss(obs, actions=actions_for(p, 3), generator=g)["loss"]
    assert torch.isfinite(loss)
    opt.zero_grad()
    loss.backward()
    trained = [q for q in p.trainable_parameters() if q.grad is not None and q.grad.abs().sum() > 0]
    assert len(trained) > 0.8 * len(p.trainable_parameters())
    opt.step()
    p.ema_update()
    assert all(not q.requires_grad for n, q in p.named_parameters() if "_encoder." in n)


@pytest.mark.parametrize("head", ["act", "dp"])
@pytest.mark.parametrize("variant", ["stereopatch", "late_concat"])
def test_capture_and_fast_paths_give_the_same_actions(head, variant):
    p = tiny_policy(head, variant)
    obs = obs_list(2, seed=2)
    noise = p.sample_noise(2, seed=5)
    fast = p.infer(obs, noise=noise)
    cap = p.infer(obs, noise=noise, capture=True)
    np.testing.assert_allclose(cap.actions_normalized, fast.actions_normalized, rtol=1e-4, atol=1e-5)
    assert fast.trace is None and cap.trace is not None
    if variant == "stereopatch":
        a = cap.trace.alpha[0]
        torch.testing.assert_close(a.sum(-1), torch.ones_like(a.sum(-1)))


@pytest.mark.parametrize("head", ["act", "dp"])
def test_batched_inference_matches_one_by_one(head):
    p = tiny_policy(head)
    obs = obs_list(4, seed=3)
    noise = p.sample_noise(4, seed=1)
    batch = p.infer(ObservationBatch.stack(obs), noise=noise)
    for i, o in enumerate(obs):
        one = p.infer(o, noise=None if noise is None else noise[i])
        np.testing.assert_allclose(one.actions, batch.actions[i], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("head", ["act", "dp"])
def test_actions_are_robot_units_of_the_normalised_ones(head):
    p = tiny_policy(head)
    out = p.infer(obs_list(1)[0], noise=p.sample_noise(1, seed=0))
    back = p.unnormalize_actions(torch.from_numpy(out.actions_normalized)).numpy()
    np.testing.assert_allclose(out.actions, back, atol=1e-5)
    assert p.normalizer.mode == ("meanstd" if head == "act" else "minmax")


def test_dp_noise_fixes_the_sample_and_act_is_deterministic():
    dp = tiny_policy("dp")
    o = obs_list(1, seed=4)[0]
    n1, n2 = dp.sample_noise(1, seed=1)[0], dp.sample_noise(1, seed=2)[0]
    a = dp.infer(o, noise=n1).actions
    np.testing.assert_array_equal(a, dp.infer(o, noise=n1.clone()).actions)
    np.testing.assert_array_equal(a, dp.infer(o, noise=n1.numpy()).actions)
    assert np.abs(a - dp.infer(o, noise=n2).actions).max() > 1e-4
    assert np.abs(dp.infer(o).actions - dp.infer(o).actions).max() > 1e-4  # fresh noise when none is given
    assert dp.infer(o, noise=n1, steps=10).actions.shape == (CHUNK, ACTION)
    act = tiny_policy("act")
    np.testing.assert_array_equal(act.infer(o).actions, act.infer(o).actions)
    assert act.sample_noise(1) is None


@pytest.mark.parametrize("head", ["act", "dp"])
def test_actions_are_a_differentiable_function_of_the_tokens(head):
    p = tiny_policy(head)
    obs = obs_list(2, seed=5)
    t, _ = p.to_tensors(obs)
    feats = p.features(t["rgb"], t["depth"])
    noise = p.sample_noise(2, seed=3)
    ref, _ = p.forward_from_features(feats, t["wrist"], t["state"], noise=noise)
    with torch.no_grad():
        T, _ = p.perception_tokens(feats)
        W = p.wrist_tokens(t["wrist"])
    u, w = T.clone().requires_grad_(True), W.clone().requires_grad_(True)
    A = p.actions_from_tokens(u, w, t["state"], noise=noise)
    torch.testing.assert_close(A.detach(), ref, atol=1e-5, rtol=1e-5)
    (0.5 * A.pow(2).sum()).backward()
    s_T = (u * u.grad).abs().sum(-1).detach()  # action-response saliency of every T_sp token
    s_W = (w * w.grad).abs().sum(-1).detach()
    assert s_T.shape == (2, p.perception.n_tokens) and s_W.shape == (2, p.wrist.n_tokens)
    assert float(s_T.sum()) > 0 and float(s_W.sum()) > 0
    # grad=True keeps the graph down to the trainable (live) weights; EMA weights are never trained
    A2, _ = p.forward_from_features(feats, t["wrist"], t["state"], noise=noise, grad=True, use_ema=False)
    assert A2.requires_grad


def test_dp_inference_uses_the_ema_weights():
    p = tiny_policy("dp")
    o = obs_list(1, seed=6)[0]
    n = p.sample_noise(1, seed=0)[0]
    before = p.infer(o, noise=n).actions
    with torch.no_grad():
        for q in p.head.parameters():
            q.add_(0.05 * torch.randn_like(q))
    np.testing.assert_array_equal(before, p.infer(o, noise=n).actions)  # live weights changed, EMA did not
    live = p.forward_from_features(*_feats_wrist_state(p, o), noise=n[None], use_ema=False)[0]
    assert np.abs(live.numpy()[0] - p.infer(o, noise=n).actions_normalized).max() > 1e-4
    assert p.ema_update() == 0.0  # first update: a plain copy (warm-up decay 0)
    np.testing.assert_allclose(p.infer(o, noise=n).actions_normalized, live.numpy()[0], atol=1e-5)
    assert 0 < p.ema_update() <= p.cfg.dp.ema_decay
    assert tiny_policy("act").has_ema is False


def _feats_wrist_state(p, o):
    t, _ = p.to_tensors(o)
    return p.features(t["rgb"], t["depth"]), t["wrist"], t["state"]


def test_dp_with_two_observation_steps_uses_history():
    p = tiny_policy("dp", n_obs_steps=2)
    assert p.horizon == 8 and p.action_offset == 1  # (2 - 1 + 6) rounded up to a multiple of 2
    o1, o2 = obs_list(2, seed=7)
    n = p.sample_noise(1, seed=0)[0]
    a_pad = p.infer(o2, noise=n, history=[]).actions  # no history: the current step is repeated
    a_hist = p.infer(o2, noise=n, history=[o1]).actions
    assert np.abs(a_pad - a_hist).max() > 1e-5
    p.reset()
    p.infer(o1, noise=n)  # remembered ...
    np.testing.assert_allclose(p.infer(o2, noise=n).actions, a_hist, atol=1e-5)  # ... and used
    p.reset()
    np.testing.assert_allclose(p.infer(o2, noise=n).actions, a_pad, atol=1e-5)
    # training inputs carry the step axis
    t1, _ = p.to_tensors([o1, o2])
    f = p.features(t1["rgb"], t1["depth"])
    feats = {k: torch.stack([v, v], 1) for k, v in f.items()}
    loss = p.loss(feats, torch.stack([t1["wrist"]] * 2, 1), torch.stack([t1["state"]] * 2, 1), actions_for(p, 2))
    assert torch.isfinite(loss["loss"])
    with pytest.raises(ShapeError, match="n_obs_steps=2"):
        p.loss(f, t1["wrist"], t1["state"], actions_for(p, 2))


def test_config_and_input_errors_are_clear():
    with pytest.raises(ValueError, match="n_obs_steps must be 1"):
        validate_config(tiny_cfg("act", n_obs_steps=2))
    with pytest.raises(ValueError, match="n_action_steps"):
        Policy(tiny_cfg("act", n_action_steps=99))
    p = tiny_policy("act")
    o = obs_list(1)[0]
    with pytest.raises(ShapeError, match="state"):
        p.infer(o.replace(state=np.zeros(STATE + 1, np.float32)))
    with pytest.raises(ShapeError, match="horizon"):
        p.loss([o], actions=torch.zeros(1, CHUNK + 1, ACTION))
    with pytest.raises(ValueError, match="no EMA"):
        p.forward_from_features(*_feats_wrist_state(p, o), use_ema=True)


def test_forward_from_features_runs_in_eval_mode_even_while_training():
    p = tiny_policy("act", act=tiny_cfg("act").act.__class__(**{**tiny_cfg("act").act.__dict__, "dropout": 0.5}))
    o = obs_list(1)[0]
    ref = p.infer(o).actions
    p.train()
    np.testing.assert_allclose(p.infer(o).actions, ref, atol=1e-6)  # no dropout at inference
    assert p.training and p.head.training  # mode restored


def test_eval_switch_keeps_a_valid_module_list_through_copies_and_changes():
    import copy

    p = tiny_policy("dp")  # DP keeps an EMA copy of the nets, made by deepcopy
    for nets in (p._live(), p._nets(True)):
        mods = nets.module_list()
        assert mods == tuple(nets.modules()) and mods[0] is nets
    frozen = {id(m) for e in (p.perception.rgb_encoder, p.perception.depth_encoder) for m in e.modules()}
    live_ids = {id(m) for m in p._live().module_list()} - frozen
    assert live_ids and not live_ids & {id(m) for m in p._nets(True).module_list()}  # the EMA switches its own
    assert p._live() is p._live()  # one live nets object, so its list is kept
    c = copy.deepcopy(p._live())
    assert c.module_list()[0] is c and all(a is not b for a, b in zip(c.module_list(), p._live().module_list()))
    c.wrist = copy.deepcopy(c.wrist)  # replacing a child refreshes the list
    assert any(m is c.wrist for m in c.module_list())
    p.head = copy.deepcopy(p.head)  # replacing a part of the policy refreshes the live nets
    assert p._live().head is p.head
    # inference inside training: dropout off during the call, the training flags back afterwards
    q = tiny_policy("act")
    q.train()
    seen = []
    hook = q.head.register_forward_pre_hook(lambda m, a: seen.append(m.training))
    q.infer(obs_list(1)[0])
    hook.remove()
    assert seen and not any(seen) and q.head.training and q.training


def test_indexed_perception_tokens_equal_tokens_of_gathered_features():
    p = tiny_policy("act")
    obs = obs_list(3, seed=9)
    t, _ = p.to_tensors(obs)
    f = p.features(t["rgb"], t["depth"])
    ri, di = np.array([0, 2, 1, 1]), np.array([1, 1, 0, 2])
    want, _ = p.perception_tokens({"rgb": f["rgb"][ri], "depth": f["depth"][di]})
    with torch.no_grad():
        got = p.perception_tokens_indexed(f, ri, di)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    with pytest.raises(ShapeError, match="one observation step"):
        p.perception_tokens_indexed({k: v[:, None] for k, v in f.items()}, ri, di)
