"""StereoPatch fusion's ``onednn`` linear backend (``StereoPatchFusion.set_linear_backend``,
``Perception.set_linear_backend``, ``Policy.set_fusion_backend``): at inference the projections and
every block's linear layers on oneDNN kernels equal the ``aten`` path within 1e-5 (fast path, capture
path, indexed rows); the packed weights follow the weights; training, autograd and autocast keep
``F.linear`` (bit-identical to ``aten``); bad names are refused."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from policy_toys import obs_list, tiny_policy

from stereopatch.core.config import FusionConfig
from stereopatch.core.linear import onednn_available
from stereopatch.model.fusion import StereoPatchFusion

TOL = 1e-5
pytestmark = pytest.mark.skipif(not onednn_available(), reason="this torch has no oneDNN")
GRID = (3, 4)


def _fusion(width=32, heads=4, blocks=2, seed=0):
    torch.manual_seed(seed)
    f = StereoPatchFusion(FusionConfig(width=width, heads=heads, blocks=blocks, ffn_mult=2), GRID).eval()
    with torch.no_grad():  # non-zero biases and bias tables, as after training
        for p in f.parameters():
            if p.ndim == 1:
                p.normal_(0.0, 0.2)
    return f


def _fields(B=2, width=32, seed=1):
    g = torch.Generator().manual_seed(seed)
    N = GRID[0] * GRID[1]
    return torch.randn(B, N, width, generator=g), torch.randn(B, N, width, generator=g)


def _run(f, backend, R, D, capture=False):
    f.set_linear_backend(backend)
    with torch.no_grad():
        T, ex = f(R, D, capture=capture)
    return T, ex


@pytest.mark.parametrize("capture", [False, True])
def test_onednn_fusion_equals_aten(capture):
    f = _fusion()
    R, D = _fields(3)
    ref, ref_ex = _run(f, "aten", R, D, capture)
    got, ex = _run(f, "onednn", R, D, capture)
    assert f.linear_backend == "onednn" and got.dtype == torch.float32
    assert float((got - ref).abs().max()) <= TOL
    for a, b in zip(ex["alpha"], ref_ex["alpha"]):
        assert float((a - b).abs().max()) <= TOL
    assert torch.equal(_run(f, "aten", R, D, capture)[0], ref)  # switching back: the aten numbers again


def test_onednn_indexed_rows_equal_aten():
    f = _fusion(blocks=3)
    R, D = _fields(2)
    ri, di = torch.tensor([0, 1, 1, 0]), torch.tensor([1, 1, 0, 0])
    with torch.no_grad():
        ref = f.set_linear_backend("aten").forward_indexed(R, D, ri, di)
        got = f.set_linear_backend("onednn").forward_indexed(R, D, ri, di)
        with torch.inference_mode():  # inference tensors: nothing cached, still equal
            inf = f.forward_indexed(R.clone(), D.clone(), ri, di)
    assert float((got - ref).abs().max()) <= TOL and float((inf - ref).abs().max()) <= TOL


def test_packed_weights_follow_the_weights():
    f = _fusion()
    R, D = _fields(2)
    _run(f, "onednn", R, D)  # packs every weight
    f.train()
    opt = torch.optim.SGD(f.parameters(), lr=0.5)
    f(R, D)[0].pow(2).mean().backward()  # training: F.linear
    opt.step()
    f.eval()
    ref = _run(f, "aten", R, D)[0]
    assert float((_run(f, "onednn", R, D)[0] - ref).abs().max()) <= TOL
    other = _fusion(seed=7)
    f.load_state_dict(other.state_dict())  # copy_ into the same storages
    assert float((_run(f, "onednn", R, D)[0] - _run(other, "aten", R, D)[0]).abs().max()) <= TOL
    assert set(f.state_dict()) == set(other.state_dict())  # the packed weights are no state


def test_training_autograd_and_autocast_keep_f_linear():
    f, g = _fusion().set_linear_backend("onednn"), _fusion()
    R, D = _fields(2)
    R1, R2 = R.clone().requires_grad_(), R.clone().requires_grad_()
    a, b = f(R1, D)[0], g(R2, D)[0]  # autograd on (saliency): F.linear, bit for bit
    assert torch.equal(a, b)
    a.sum().backward()
    b.sum().backward()
    assert torch.equal(R1.grad, R2.grad)
    f.train(), g.train()
    with torch.no_grad():  # training mode without autograd: F.linear too
        assert torch.equal(f(R, D)[0], g(R, D)[0])
    f.eval(), g.eval()
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        assert torch.equal(f(R, D)[0], g(R, D)[0])


@pytest.mark.parametrize("head", ["act", "dp"])
def test_policy_fusion_backend_equals_aten(head):
    obs = obs_list(2, seed=4)
    p = tiny_policy(head)
    kw = {"noise": p.sample_noise(2, generator=torch.Generator().manual_seed(0))} if head == "dp" else {}
    ref = p.infer(obs, **kw).actions_normalized
    scale = max(1.0, float(np.abs(ref).max()))  # an untrained DP's actions are in the thousands
    assert p.fusion_backend == "aten"
    got = p.set_fusion_backend("onednn").infer(obs, **kw).actions_normalized
    assert p.fusion_backend == "onednn" and p.perception.fusion.linear_backend == "onednn"
    np.testing.assert_allclose(got, ref, rtol=0, atol=TOL * scale)
    with torch.no_grad():
        feats = p.perception.features(*_images(p, obs))
        idx = torch.tensor([1, 0])
        on = p.perception.tokens_indexed(feats, idx, idx)
        p.set_fusion_backend("aten")
        off = p.perception.tokens_indexed(feats, idx, idx)
    assert float((on - off).abs().max()) <= TOL
    np.testing.assert_array_equal(p.infer(obs, **kw).actions_normalized, ref)


def _images(p, obs):
    rgb = torch.as_tensor(np.stack([o.rgb for o in obs]))
    depth = torch.as_tensor(np.stack([o.depth for o in obs]))
    return rgb, depth


def test_unknown_fusion_backend_is_refused():
    with pytest.raises(ValueError, match="unknown fusion linear backend 'mkl'; known: aten, onednn"):
        tiny_policy("act").set_fusion_backend("mkl")
    with pytest.raises(ValueError, match="unknown fusion linear backend 'x'"):
        _fusion().set_linear_backend("x")
    with pytest.raises(ValueError, match="unknown head linear backend 'x'"):
        tiny_policy("dp").set_head_backend("x")
