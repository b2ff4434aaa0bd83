"""FeatureMemo: each distinct input image goes through a frozen encoder at most once, bit-identical."""

from __future__ import annotations

import torch

from stereopatch.core.config import compact_perception
from stereopatch.encoders.memo import FeatureMemo, attach_memo
from stereopatch.model.perception import Perception


def _counting(enc):
    calls = []
    pre = enc.preprocess
    enc.preprocess = lambda raw: (calls.append(raw.shape[0]), pre(raw))[1]
    return calls


def _images(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (n, 160, 320, 3), generator=g, dtype=torch.uint8)


def test_each_distinct_image_is_encoded_once_and_results_are_unchanged():
    p = Perception(compact_perception())
    enc = p.rgb_encoder
    x = _images(3)
    want = enc(x)  # no memo
    memo = FeatureMemo()
    attach_memo(p, memo)
    calls = _counting(enc)
    batch = torch.cat([x, x[1:2]])  # a repeat inside one batch
    got = enc(batch)
    assert torch.equal(got[:3], want) and torch.equal(got[3], want[1])
    assert calls == [3]  # three distinct images, one network pass
    again = enc(x[[2, 0]])
    assert torch.equal(again, want[[2, 0]]) and calls == [3]  # all from the memo
    assert memo.stats["hits"] == 2 and memo.stats["misses"] == 4 and len(memo) == 3
    with memo.suspended():  # profiling times the real encoder
        enc(x[:1])
    assert calls == [3, 1]


def test_identical_encoders_share_entries_and_entries_can_come_from_the_disk_cache():
    a, b = Perception(compact_perception()), Perception(compact_perception())  # same seeds: same weights
    memo = FeatureMemo()
    attach_memo(a, memo)
    attach_memo(b, memo)
    x = _images(1, seed=1)
    ref = a.depth_encoder(0.5 + x[..., 0].float() / 255.0)
    calls = _counting(b.depth_encoder)
    assert torch.equal(b.depth_encoder(0.5 + x[..., 0].float() / 255.0), ref) and calls == []
    # tokens read from the feature cache: stored without running the network
    fake = torch.full_like(ref[0], 7.0)
    memo.put(b.rgb_encoder, x[0], fake, from_cache=True)
    assert torch.equal(a.rgb_encoder(x)[0], fake) and memo.stats["stored_from_cache"] == 1


def test_the_memo_is_bounded():
    p = Perception(compact_perception())
    one = p.rgb_encoder(_images(1))[0]
    memo = FeatureMemo(max_bytes=3 * one.numel() * 4)
    attach_memo(p, memo)
    p.rgb_encoder(_images(5, seed=2))
    assert len(memo) == 3 and memo.bytes <= memo.max_bytes
    attach_memo(p, None)
    assert p.rgb_encoder.memo is None
