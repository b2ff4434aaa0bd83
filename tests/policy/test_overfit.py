"""A real learning check: tiny ACT and DP policies overfit one small synthetic batch (the training loss,
evaluated with fixed randomness, falls at least 10x; the predicted chunks approach the targets)."""

from __future__ import annotations

import dataclasses

import torch
from policy_toys import actions_for, obs_list, tiny_cfg, tiny_policy


def _batch(p, n=8):
    obs = obs_list(n, seed=21)
    t, _ = p.to_tensors(obs)
    return p.features(t["rgb"], t["depth"]), t["wrist"], t["state"], actions_for(p, n, seed=21)


def _eval_loss(p, feats, wrist, state, actions, reps=1):
    """The loss with fixed randomness (CVAE eps / DP steps and noise): comparable before and after."""
    g = torch.Generator().manual_seed(123)
    rep = lambda x: x.repeat(reps, *([1] * (x.ndim - 1)))  # noqa: E731
    with torch.no_grad():
        out = p.loss({k: rep(v) for k, v in feats.items()}, rep(wrist), rep(state), rep(actions), generator=g)
    return {k: float(v) for k, v in out.items()}


def _train(p, batch, steps, lr, reps=1):
    feats, wrist, state, actions = batch
    rep = lambda x: x.repeat(reps, *([1] * (x.ndim - 1)))  # noqa: E731
    f, w, s, a = {k: rep(v) for k, v in feats.items()}, rep(wrist), rep(state), rep(actions)
    opt = torch.optim.AdamW(p.trainable_parameters(), lr=lr, weight_decay=0.0, foreach=True)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda i: max(0.05, 1 - i / steps))
    p.train()
    g = torch.Generator().manual_seed(0)
    for _ in range(steps):
        loss = p.loss(f, w, s, a, generator=g)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        p.ema_update()
    p.eval()


def _chunk_error(p, batch, noise=None):
    feats, wrist, state, actions = batch
    target = p.normalizer.normalize_action(actions)[:, p.action_offset:p.action_offset + p.chunk]
    A, _ = p.forward_from_features(feats, wrist, state, noise=noise, steps=10)
    return float((A - target).abs().mean())


def test_act_overfits_a_small_batch():
    p = tiny_policy("act")
    batch = _batch(p)
    before, err0 = _eval_loss(p, *batch), _chunk_error(p, batch)
    _train(p, batch, steps=200, lr=1e-3)
    after, err1 = _eval_loss(p, *batch), _chunk_error(p, batch)
    assert after["loss"] < before["loss"] / 10, (before, after)
    assert after["l1"] < before["l1"] / 10, (before, after)  # reconstruction, not only the KL term
    assert err1 < err0 / 5 and err1 < 0.15, (err0, err1)  # z = 0 inference reproduces the chunks


def test_dp_overfits_a_small_batch():
    # x0 clipping on, as in Chi et al. (the default): at t = 99 the squared-cosine schedule leaves
    # alpha_bar ~ 2e-7, so without the clip any eps error is amplified ~2000x in the first x0 estimate
    p = tiny_policy("dp", dp=dataclasses.replace(tiny_cfg("dp").dp, clip_sample=True))
    batch = _batch(p)
    before = _eval_loss(p, *batch, reps=8)
    _train(p, batch, steps=300, lr=3e-3, reps=4)
    after = _eval_loss(p, *batch, reps=8)
    assert after["loss"] < before["loss"] / 10, (before, after)
    noise = p.sample_noise(8, seed=9)
    err = _chunk_error(p, batch, noise)  # EMA weights, 10 DDIM steps from fixed noise
    assert err < 0.3, err
