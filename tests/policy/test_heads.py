"""ACT and DP heads on their own: the decoder uses every layer, DDIM noise semantics, schedule facts."""

from __future__ import annotations

import math

import pytest
import torch

from stereopatch.core.config import ACTConfig, DPConfig
from stereopatch.heads.act import ACTHead
from stereopatch.heads.diffusion import DiffusionHead, ddim_timesteps, squared_cosine_alphas_cumprod
from stereopatch.heads.observation import pool_token_groups, pooled_grid


def _act(dec_layers=3):
    torch.manual_seed(0)
    cfg = ACTConfig(d_model=32, nheads=2, enc_layers=1, dec_layers=dec_layers, cvae_layers=1, ffn_dim=64,
                    latent_dim=8, dropout=0.0)
    return ACTHead(cfg, state_dim=3, action_dim=2, chunk=5).eval()


def test_act_last_decoder_layer_changes_the_output():
    head = _act(dec_layers=3)
    O, pos = torch.randn(2, 7, 32), torch.randn(7, 32) * 0.1
    before = head.predict(O, pos)
    with torch.no_grad():
        for p in head.decoder[-1].parameters():
            p.add_(torch.randn_like(p) * 0.5)
    after = head.predict(O, pos)
    assert (after - before).abs().max() > 1e-3


def test_act_every_decoder_layer_gets_gradient():
    head = _act(dec_layers=3)
    O, pos = torch.randn(2, 7, 32), torch.randn(7, 32) * 0.1
    head.predict(O, pos).pow(2).sum().backward()
    for i, layer in enumerate(head.decoder):
        g = sum(float(p.grad.abs().sum()) for p in layer.parameters() if p.grad is not None)
        assert g > 0, f"decoder layer {i} receives no gradient"


def test_act_inference_is_deterministic_and_training_uses_the_posterior():
    head = _act()
    O, pos = torch.randn(2, 7, 32), torch.zeros(7, 32)
    assert torch.equal(head.predict(O, pos), head.predict(O, pos))
    pred, mu, logvar = head(O, pos, torch.randn(2, 3), torch.randn(2, 5, 2), generator=torch.Generator().manual_seed(0))
    assert pred.shape == (2, 5, 2) and mu.shape == (2, 8) and logvar.shape == (2, 8)
    out = {k: v.detach() for k, v in head.loss(O, pos, torch.randn(2, 3), torch.randn(2, 5, 2)).items()}
    assert set(out) == {"loss", "l1", "kl"}
    assert float(out["loss"]) == pytest.approx(float(out["l1"]) + 10.0 * float(out["kl"]), rel=1e-5)


def test_act_action_mask_ignores_padded_steps():
    head = _act()
    O, pos, s = torch.randn(2, 7, 32), torch.zeros(7, 32), torch.randn(2, 3)
    a = torch.randn(2, 5, 2)
    mask = torch.tensor([[1, 1, 1, 0, 0], [1, 1, 1, 1, 1]], dtype=torch.bool)
    g = lambda: torch.Generator().manual_seed(3)  # noqa: E731
    l1 = head.loss(O, pos, s, a, mask, g())["l1"].detach()
    a2 = a.clone()
    a2[0, 3:] += 100.0  # padded steps: the CVAE ignores them and L1 does not count them
    assert float(head.loss(O, pos, s, a2, mask, g())["l1"].detach()) == pytest.approx(float(l1), rel=1e-5)


def _dp(eta=0.0):
    torch.manual_seed(0)
    cfg = DPConfig(down_dims=(16, 32), n_groups=4, cond_dim=32, step_embed_dim=16, token_dim=16, token_code=4,
                   ddim_eta=eta)
    return DiffusionHead(cfg, n_obs_tokens=5, action_dim=2, horizon=8).eval()


def test_squared_cosine_schedule_and_trailing_ddim_steps():
    ac = squared_cosine_alphas_cumprod(100)
    assert ac.shape == (100,) and torch.all(ac[1:] < ac[:-1])
    assert float(ac[0]) > 0.999 and float(ac[-1]) < 1e-4
    assert ddim_timesteps(100, 4) == [99, 74, 49, 24]
    assert ddim_timesteps(100, 100) == list(range(99, -1, -1))
    assert len(ddim_timesteps(100, 10)) == 10 and ddim_timesteps(100, 10)[0] == 99
    with pytest.raises(ValueError):
        ddim_timesteps(100, 0)


def test_dp_same_noise_same_actions_different_noise_different_actions():
    head = _dp()
    O, pos = torch.randn(2, 5, 16), torch.zeros(5, 16)
    n1 = torch.randn(2, 8, 2, generator=torch.Generator().manual_seed(1))
    n2 = torch.randn(2, 8, 2, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        a = head.sample(O, pos, steps=4, noise=n1)
        b = head.sample(O, pos, steps=4, noise=n1.clone())
        c = head.sample(O, pos, steps=4, noise=n2)
    assert torch.equal(a, b)
    assert (a - c).abs().max() > 1e-3
    assert a.abs().max() <= 1.0 + 1e-6  # x0 clipped to the min/max-normalised range


def test_dp_eta_needs_per_step_noise():
    head = _dp(eta=1.0)
    O, pos = torch.randn(1, 5, 16), torch.zeros(5, 16)
    with pytest.raises(ValueError, match="per step|ddim_eta"):
        head.sample(O, pos, steps=3, noise=torch.randn(1, 8, 2))
    full = torch.randn(4, 1, 8, 2)
    with torch.no_grad():
        assert torch.equal(head.sample(O, pos, steps=3, noise=full), head.sample(O, pos, steps=3, noise=full))
    with pytest.raises(ValueError, match="noise must be"):
        head.sample(O, pos, steps=3, noise=torch.randn(1, 7, 2))


def test_dp_sampling_chain_is_differentiable():
    head = _dp()
    O = torch.randn(1, 5, 16, requires_grad=True)
    pos = torch.zeros(5, 16)
    A = head.sample(O, pos, steps=4, noise=torch.randn(1, 8, 2))
    (0.5 * A.pow(2).sum()).backward()
    assert O.grad is not None and float(O.grad.abs().sum()) > 0


def test_dp_horizon_must_fit_the_unet():
    with pytest.raises(ValueError, match="multiple"):
        DiffusionHead(DPConfig(down_dims=(16, 32, 64), n_groups=4), n_obs_tokens=3, action_dim=2, horizon=10)


def test_token_pooling_per_group():
    T = torch.arange(2 * 2 * 4 * 6, dtype=torch.float32).view(2, 2 * 24, 1)  # B=2, G=2 groups of a 4x6 grid
    P = pool_token_groups(T, (4, 6), groups=2, factor=2)
    assert P.shape == (2, 2 * 6, 1)
    assert float(P[0, 0, 0]) == pytest.approx((0 + 1 + 6 + 7) / 4)
    assert float(P[0, 6, 0]) == pytest.approx((24 + 25 + 30 + 31) / 4)  # the second group pooled on its own
    assert pooled_grid((10, 20), 2) == (5, 10) and pooled_grid((5, 5), 2) == (3, 3)
    assert math.prod(pooled_grid((20, 40), 4)) == 50
