import pytest
import torch

from stereopatch.core.config import EncoderConfig
from stereopatch.encoders import build_encoder
from stereopatch.encoders.compact import _strides


def test_seeded_weights_are_reproducible_and_round_trip():
    cfg = EncoderConfig(kind="compact_rgb", seed=7)
    a = build_encoder(cfg, (10, 20))
    b = build_encoder(cfg, (10, 20))
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items()):
        assert ka == kb and torch.equal(va, vb)
    c = build_encoder(EncoderConfig(kind="compact_rgb", seed=8), (10, 20))
    assert not torch.equal(a.stem.convs[0].weight, c.stem.convs[0].weight)
    # checkpoint-free round trip: another seed's module loaded with these weights gives the same tokens
    c.load_state_dict(a.state_dict())
    x = torch.randint(0, 256, (1, 160, 320, 3), dtype=torch.uint8)
    torch.testing.assert_close(a(x), c(x), atol=0, rtol=0)


@pytest.mark.parametrize("kind", ["compact_rgb", "compact_depth"])
@pytest.mark.parametrize("grid", [(10, 20), (20, 40), (30, 60)])
def test_token_layout(kind, grid):
    enc = build_encoder(EncoderConfig(kind=kind), grid)
    assert enc.n_prefix == 0 and enc.patch == 16
    assert enc.input_size() == (grid[0] * 16, grid[1] * 16)
    x = torch.randint(0, 256, (1, 160, 320, 3), dtype=torch.uint8) if kind == "compact_rgb" else torch.rand(1, 160, 320) + 0.5
    out = enc(x)  # inputs of another size are resized to the lattice
    assert out.shape == (1, grid[0] * grid[1], 64)
    assert all(not p.requires_grad for p in enc.parameters())
    enc.train()
    assert not enc.training


def test_tokens_are_local():
    """A conv stem keeps local content: changing one cell's pixels changes mostly that cell's token."""
    torch.manual_seed(0)  # the same image whatever ran before (the margin to a neighbour depends on it)
    enc = build_encoder(EncoderConfig(kind="compact_rgb"), (10, 20))
    x = torch.randint(0, 256, (1, 160, 320, 3), dtype=torch.uint8)
    y = x.clone()
    y[0, 64:80, 160:176] = 255 - y[0, 64:80, 160:176]  # cell (4, 10)
    d = (enc(x) - enc(y)).norm(dim=-1).view(10, 20)
    assert d.argmax().item() == 4 * 20 + 10
    assert d[4, 10] > 3 * d[0, 0]


def test_stride_split():
    assert _strides(16, 3) == [4, 2, 2] and _strides(14, 2) == [7, 2] and _strides(8, 4) == [2, 2, 2, 1]


def test_unknown_encoder_kind():
    with pytest.raises(ValueError, match="known: compact_rgb"):
        build_encoder(EncoderConfig(kind="resnet"), (10, 20))  # type: ignore[arg-type]


def test_lower_nanmedian_is_torch_nanmedian_exactly():
    from stereopatch.encoders.base import lower_nanmedian

    g = torch.Generator().manual_seed(0)
    x = torch.rand(6, 1001, generator=g)
    x[1, ::3] = float("nan")  # fewer valid values, an even count
    x[2] = float("nan")  # none valid -> NaN
    x[3, :500] = 0.25  # ties
    x[4, 1:] = float("nan")  # one valid value
    x[5, 2:] = float("nan")  # two valid values: the lower one
    want = torch.nanmedian(x, dim=1).values
    got = lower_nanmedian(x)
    assert torch.equal(torch.isnan(got), torch.isnan(want))
    assert torch.equal(got[~torch.isnan(got)], want[~torch.isnan(want)])
    assert got[5] == x[5, :2].min()
    d = x.double()
    assert torch.equal(lower_nanmedian(d)[0], torch.nanmedian(d, dim=1).values[0])
    with pytest.raises(Exception, match="expects \\(B, n\\)"):
        lower_nanmedian(x[0])


def test_one_pass_rgb_normalisation_equals_the_two_step_form():
    from stereopatch.encoders.base import imagenet_normalize, rgb_normalized, rgb_to_float

    x = torch.randint(0, 256, (2, 16, 24, 3), dtype=torch.uint8)
    torch.testing.assert_close(rgb_normalized(x, (16, 24)), imagenet_normalize(rgb_to_float(x, (16, 24))),
                               atol=1e-6, rtol=1e-6)
    # with a resize it takes the two-step path
    assert torch.equal(rgb_normalized(x, (8, 12)), imagenet_normalize(rgb_to_float(x, (8, 12))))


@pytest.mark.parametrize("kind", ["compact_rgb", "compact_depth"])
def test_large_batches_run_in_micro_batches_with_the_same_tokens(kind):
    enc = build_encoder(EncoderConfig(kind=kind), (4, 8))
    g = torch.Generator().manual_seed(3)
    B = 2 * enc.micro_batch + 3
    x = (torch.randint(0, 256, (B, 64, 128, 3), generator=g, dtype=torch.uint8) if kind == "compact_rgb"
         else 0.5 + torch.rand(B, 64, 128, generator=g))
    calls = []
    pre = enc.preprocess
    enc.preprocess = lambda raw: (calls.append(raw.shape[0]), pre(raw))[1]
    out = enc(x)
    assert calls == [enc.micro_batch, enc.micro_batch, 3]  # three slices through the network
    singles = torch.cat([enc(x[i:i + 1]) for i in range(B)])
    torch.testing.assert_close(out, singles, atol=1e-5, rtol=1e-5)
