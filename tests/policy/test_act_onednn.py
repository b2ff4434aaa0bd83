"""The ACT head's ``onednn`` linear backend (``ACTHead.set_linear_backend`` / ``Policy.set_head_backend``):
the fast path on oneDNN kernels with weights reordered once per weight version equals the plain
float32 forward within 1e-5, switching back to ``aten`` gives the ``aten`` numbers again, its packed
weights follow the weights, and it stays out of autocast, autograd and the state dict."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from policy_toys import obs_list, plain_actions, tiny_act_head, tiny_policy

from stereopatch.heads.act import onednn_available

TOL = 1e-5
pytestmark = pytest.mark.skipif(not onednn_available(), reason="this torch has no oneDNN")


_head, _plain = tiny_act_head, plain_actions


def _predict(h, O, pos, backend):
    h.set_linear_backend(backend)
    with torch.no_grad():
        return h.predict(O, pos)


@pytest.mark.parametrize("dec,batch", [(1, 1), (1, 3), (3, 1), (7, 2)])
def test_onednn_equals_the_plain_forward(dec, batch):
    h = _head(dec=dec)
    O, pos = torch.randn(batch, 9, 32), torch.randn(9, 32) * 0.3
    ref = _plain(h, O, pos)
    got = _predict(h, O, pos, "onednn")
    assert got.shape == (batch, 5, 4) and got.dtype == torch.float32 and not got.is_inference()
    assert float((got - ref).abs().max()) <= TOL
    with torch.inference_mode():  # inputs made in inference mode: nothing cached, still equal
        assert float((h.predict(O.clone(), pos.clone()) - ref).abs().max()) <= TOL


def test_onednn_at_lerobot_default_size():
    """d 512, 8 heads, FFN 3200, 4 encoder / 1 decoder layers, chunk 100, 302 memory tokens."""
    h = _head(d=512, heads=8, ffn=3200, enc=4, dec=1, chunk=100)
    O, pos = torch.randn(1, 301, 512), torch.randn(301, 512) * 0.1
    assert float((_predict(h, O, pos, "onednn") - _plain(h, O, pos)).abs().max()) <= TOL


def test_switching_back_gives_the_aten_numbers_again():
    h = _head(dec=2)
    O, pos = torch.randn(2, 9, 32), torch.randn(9, 32) * 0.3
    aten = _predict(_head(dec=2), O, pos, "aten")  # a fresh head that only ever ran aten
    for _ in range(2):
        one = _predict(h, O, pos, "onednn")
        assert torch.equal(_predict(h, O, pos, "aten"), aten)  # the aten path is untouched by the packed weights
        assert float((one - aten).abs().max()) <= TOL
    assert h.linear_backend == "aten"


def test_packed_weights_follow_the_weights():
    h = _head(dec=2)
    O, pos = torch.randn(2, 9, 32), torch.randn(9, 32) * 0.3
    _predict(h, O, pos, "onednn")  # packs every weight
    opt = torch.optim.SGD(h.parameters(), lr=0.5)
    h.train()
    h.loss(O, pos, torch.randn(2, 3), torch.randn(2, 5, 4))["loss"].backward()  # training: plain path
    opt.step()
    h.eval()
    assert float((_predict(h, O, pos, "onednn") - _plain(h, O, pos)).abs().max()) <= TOL
    other = _head(dec=2, seed=5)
    h.load_state_dict(other.state_dict())  # copy_ into the same storages
    assert float((_predict(h, O, pos, "onednn") - _plain(other, O, pos)).abs().max()) <= TOL
    assert set(h.state_dict()) == set(other.state_dict())  # the packed weights are no state


def test_autograd_and_autocast_keep_their_own_paths():
    h = _head().set_linear_backend("onednn")
    O, pos = torch.randn(1, 9, 32, requires_grad=True), torch.randn(9, 32) * 0.3
    h.predict(O, pos).pow(2).sum().backward()  # autograd on: the plain, differentiable path
    assert O.grad is not None and float(O.grad.abs().sum()) > 0
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        low = h.predict(O.detach(), pos)
        h.set_linear_backend("aten")
        assert torch.equal(h.predict(O.detach(), pos), low)  # bfloat16 autocast: onednn does not apply


def test_unknown_backend_is_refused():
    with pytest.raises(ValueError, match="unknown ACT linear backend 'mkl'; known: aten, onednn"):
        _head().set_linear_backend("mkl")


def test_policy_head_backend_equals_the_default():
    obs = obs_list(2, seed=3)
    p = tiny_policy("act")
    ref = p.infer(obs).actions_normalized
    got = p.set_head_backend("onednn").infer(obs).actions_normalized
    np.testing.assert_allclose(got, ref, rtol=0, atol=TOL)
    np.testing.assert_array_equal(p.set_head_backend("aten").infer(obs).actions_normalized, ref)
    with pytest.raises(ValueError, match="unknown ACT linear backend"):
        p.set_head_backend("fast")
    dp = tiny_policy("dp")
    assert dp.set_head_backend("aten") is dp
    with pytest.raises(ValueError, match="head backend 'onednn' is for ACT heads; this policy's head is 'dp'"):
        dp.set_head_backend("onednn")
