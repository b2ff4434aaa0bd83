"""ACT's inference fast path (fused projections, the positional terms projected once, the first decoder
layer's constants) equals the plain forward within 1e-5, and its caches follow the weights."""

from __future__ import annotations

import pytest
import torch

from policy_toys import plain_actions, tiny_act_head

TOL = 1e-5


_head, _plain = tiny_act_head, plain_actions


@pytest.mark.parametrize("dec,batch", [(1, 1), (1, 3), (3, 1), (7, 2)])
def test_fast_path_equals_the_plain_forward(dec, batch):
    h = _head(dec=dec)
    O, pos = torch.randn(batch, 9, 32), torch.randn(9, 32) * 0.3
    ref = _plain(h, O, pos)
    with torch.no_grad():
        got = h.predict(O, pos)
    assert got.shape == (batch, 5, 4) and not got.is_inference()
    with torch.no_grad():
        assert torch.equal(h(O, pos)[0], got)  # forward without actions takes the same path
    assert float((got - ref).abs().max()) <= TOL
    with torch.inference_mode():  # also from inside inference mode (inputs made there: nothing cached)
        O_i, pos_i = O.clone(), pos.clone()
        assert float((h.predict(O_i, pos_i) - ref).abs().max()) <= TOL


def test_fast_path_at_lerobot_default_size():
    """d 512, 8 heads, FFN 3200, 4 encoder / 1 decoder layers, chunk 100, 302 memory tokens."""
    h = _head(d=512, heads=8, ffn=3200, enc=4, dec=1, chunk=100)
    O, pos = torch.randn(1, 301, 512), torch.randn(301, 512) * 0.1
    ref = _plain(h, O, pos)
    with torch.no_grad():
        got = h.predict(O, pos)
    assert float((got - ref).abs().max()) <= TOL


def test_caches_follow_the_weights():
    h = _head(dec=2)
    O, pos = torch.randn(2, 9, 32), torch.randn(9, 32) * 0.3
    with torch.no_grad():
        h.predict(O, pos)  # fills the caches
    opt = torch.optim.SGD(h.parameters(), lr=0.5)
    h.train()
    h.loss(O, pos, torch.randn(2, 3), torch.randn(2, 5, 4))["loss"].backward()
    opt.step()  # in-place updates bump every parameter's version
    h.eval()
    with torch.no_grad():
        assert float((h.predict(O, pos) - _plain(h, O, pos)).abs().max()) <= TOL
    other = _head(dec=2, seed=5)
    h.load_state_dict(other.state_dict())  # copy_ into the same storage
    with torch.no_grad():
        assert float((h.predict(O, pos) - _plain(other, O, pos)).abs().max()) <= TOL
    pos2 = pos + 1.0  # another positional table: its own projections
    with torch.no_grad():
        assert float((h.predict(O, pos2) - _plain(h, O, pos2)).abs().max()) <= TOL


def test_autograd_and_training_mode_take_the_plain_path():
    h = _head()
    O, pos = torch.randn(1, 9, 32, requires_grad=True), torch.randn(9, 32) * 0.3
    A = h.predict(O, pos)  # autograd on: differentiable (saliency)
    A.pow(2).sum().backward()
    assert O.grad is not None and float(O.grad.abs().sum()) > 0
    h.train()  # dropout 0.1 active: two calls differ, as the plain forward in training mode does
    with torch.no_grad():
        torch.manual_seed(1)
        a = h.predict(O.detach(), pos)
        torch.manual_seed(2)
        b = h.predict(O.detach(), pos)
    assert float((a - b).abs().max()) > 1e-4


def test_caches_stay_out_of_the_state_dict():
    h = _head()
    keys = set(h.state_dict())
    with torch.no_grad():
        h.predict(torch.randn(1, 9, 32), torch.randn(9, 32))
    assert set(h.state_dict()) == keys


# The bfloat16 head option (Policy.set_head_precision): an approximation with a stated bound, not the
# exact fast path above. bfloat16 keeps 8 mantissa bits; measured on the bundled policies' actions
# (normalised units): relative RMS 0.2-0.3% (ACT), 1.0% (DP), LeRobot-size ACT head 0.6%.
# Bound: 3%.
BF16_REL_RMS_BOUND = 0.03


@pytest.mark.parametrize("name", ["stereopatch_act", "stereopatch_dp"])
def test_bfloat16_head_option_stays_within_its_bound(name):
    from pathlib import Path

    import numpy as np

    from stereopatch.checkpoint.store import load_policy
    from stereopatch.data.store import list_episodes, open_episode

    root = Path(__file__).resolve().parents[2] / "sample_data"
    policy = load_policy(root / "policies" / name)
    ep = open_episode(list_episodes(root / "episodes" / "stack_extract")[0])
    obs = [ep.observation(t) for t in (0, len(ep) // 2)]
    noise = policy.sample_noise(len(obs), generator=torch.Generator().manual_seed(0))
    ref = policy.infer(obs, noise=noise)
    assert policy.set_head_precision("bfloat16") is policy and policy.head_precision == "bfloat16"
    try:
        got = policy.infer(obs, noise=noise)
        cap = policy.infer(obs, noise=noise, capture=True)  # capture stays float32: the exact actions
    finally:
        policy.set_head_precision("float32")
    a, b = got.actions_normalized.astype(np.float64), ref.actions_normalized.astype(np.float64)
    rel = float(np.sqrt(((a - b) ** 2).mean() / (b ** 2).mean()))
    assert got.actions.dtype == np.float32 and got.actions.shape == ref.actions.shape
    assert 0 < rel < BF16_REL_RMS_BOUND, rel
    np.testing.assert_allclose(cap.actions_normalized, ref.actions_normalized, atol=1e-5)
    np.testing.assert_array_equal(policy.infer(obs, noise=noise).actions, ref.actions)  # float32 again


def test_unknown_head_precision_is_refused():
    from stereopatch.core.config import get_preset
    from stereopatch.model.policy import build_policy

    with pytest.raises(ValueError, match="unknown head precision 'int8'; known: float32, bfloat16"):
        build_policy(get_preset("compact", head="act"), seed=0).set_head_precision("int8")
