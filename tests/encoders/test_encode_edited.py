"""Patch-local re-encoding of edited images (``FrozenEncoder.encode_edited``): the compact conv stems
re-encode only the cells an edit can reach, and the result equals encoding the edited image whole."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stereopatch.core.config import EncoderConfig
from stereopatch.encoders import build_encoder
from stereopatch.encoders.compact import receptive_margin

GRID = (4, 8)  # 64 x 128 pixels at the compact stems' 16 px


def _depth_base() -> np.ndarray:
    d = np.full((64, 128), 1.2, np.float32)  # a table plane: most pixels hold the median exactly
    d[16:40, 40:70] = 1.1  # a raised block
    d[:3] = 0.0  # invalid rows, as sensors give
    d[60:, :5] = np.nan
    return d


def _edits(base: np.ndarray, kind: str) -> list[np.ndarray]:
    """Edits of ``base``: one cell, a box, the four corners' cells, the whole image, a single
    pixel, no change; for depth also an edit that moves the median and one that makes invalid
    pixels valid."""
    out = []

    def box(r0, c0, r1, c1):
        e = base.copy()
        sl = (slice(r0 * 16, (r1 + 1) * 16), slice(c0 * 16, (c1 + 1) * 16))
        if kind == "depth":
            e[sl] = np.where(np.isfinite(e[sl]) & (e[sl] > 0), e[sl] + 0.03, e[sl])
        else:
            e[sl] = 255 - e[sl]
        return e

    out += [box(1, 2, 1, 2), box(1, 2, 2, 4), box(0, 0, 0, 0), box(3, 7, 3, 7), box(0, 7, 0, 7), box(3, 0, 3, 0),
            box(0, 0, 3, 7)]
    e = base.copy()
    e[33, 77] = e[33, 77] + (1 if kind == "rgb" else np.float32(0.01))  # one pixel
    out += [e, base.copy()]
    if kind == "depth":
        e = base.copy()
        e[30:, :] = 0.9  # most of the table nearer: the table reference moves, every token changes
        out.append(e)
        e = base.copy()
        e[0:3, 0:16] = 1.2  # invalid -> valid at the median
        out.append(e)
    return out


@pytest.mark.parametrize("kind", ["rgb", "depth"])
def test_edited_tokens_equal_the_whole_encoding(kind):
    enc = build_encoder(EncoderConfig(kind=f"compact_{kind}", seed=3), GRID)
    assert enc.margin == (1, 1)  # 3 layers, stride 16: 13 px overhang on each side
    rng = np.random.default_rng(0)
    base = _depth_base() if kind == "depth" else rng.integers(0, 256, (64, 128, 3), dtype=np.uint8)
    other = (_depth_base() * np.float32(1.01)) if kind == "depth" else rng.integers(0, 256, (64, 128, 3), np.uint8)
    edits = _edits(base, kind)
    parents = torch.from_numpy(np.stack([base, other]))
    pt = enc.encode_raw(parents)
    raws = torch.from_numpy(np.stack(edits + [other.copy()]))
    index = np.array([0] * len(edits) + [1])
    got = enc.encode_edited(raws, parents, pt, index)
    want = enc.encode_raw(raws)
    assert got.shape == want.shape
    np.testing.assert_allclose(got.numpy(), want.numpy(), atol=1e-5, rtol=0)
    # an unchanged image is its parent's tokens, bit for bit
    assert torch.equal(got[len(edits) - (3 if kind == "depth" else 1)], pt[0])


def test_a_chain_of_edits_from_each_parent_equals_the_whole_encoding():
    enc = build_encoder(EncoderConfig(kind="compact_depth", seed=1), GRID)
    base = _depth_base()
    chain = [base]
    for r, c in ((1, 1), (2, 6), (0, 3), (3, 3)):  # delete one more cell at each step (table fill)
        e = chain[-1].copy()
        e[r * 16:(r + 1) * 16, c * 16:(c + 1) * 16] = 1.2
        chain.append(e)
    toks = [enc.encode_raw(torch.from_numpy(base[None]))[0]]
    for prev, nxt in zip(chain, chain[1:]):
        toks.append(enc.encode_edited(torch.from_numpy(nxt[None]), torch.from_numpy(prev[None]), toks[-1][None])[0])
    want = enc.encode_raw(torch.from_numpy(np.stack(chain)))
    np.testing.assert_allclose(torch.stack(toks).numpy(), want.numpy(), atol=1e-5, rtol=0)


def test_images_that_need_a_resize_and_bad_arguments():
    enc = build_encoder(EncoderConfig(kind="compact_depth"), GRID)
    big = np.full((96, 192), 1.2, np.float32)  # resized to 64 x 128 by the preprocessing: encoded whole
    e = big.copy()
    e[10:20, 10:20] = 1.0
    parents = torch.from_numpy(big[None])
    got = enc.encode_edited(torch.from_numpy(e[None]), parents, enc.encode_raw(parents))
    np.testing.assert_allclose(got.numpy(), enc.encode_raw(torch.from_numpy(e[None])).numpy(), atol=1e-6)
    with pytest.raises(Exception, match="one parent index each"):
        enc.encode_edited(torch.from_numpy(e[None]), parents, enc.encode_raw(parents), np.array([1]))


def test_receptive_margin_follows_the_stem():
    conv = torch.nn.Conv2d
    assert receptive_margin([conv(2, 4, 6, 4, 1), conv(4, 4, 4, 2, 1), conv(4, 4, 4, 2, 1)], 16) == (1, 1)
    assert receptive_margin([conv(2, 4, 16, 16, 0)], 16) == (0, 0)  # a plain patch embedding
    assert receptive_margin([conv(2, 4, (3, 40), (16, 16), (1, 20))], 16) == (1, 2)
