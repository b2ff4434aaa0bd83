"""Checks every exported-graph encoder precision's tests share (``tests/encoders/test_ort*.py``,
``test_ov_int8.py``): feature-cache keys kept apart per precision, and each image of a batch run alone."""

from __future__ import annotations

from typing import Any

import torch


def perception_keys(perception: Any, precisions: tuple[str, ...]) -> set[str]:
    """The feature-cache key of ``perception`` at each of ``precisions`` (set back to ``auto`` after each)."""
    from stereopatch.data.cache import perception_key

    keys = set()
    for prec in precisions:
        perception.set_encoder_precision(prec)
        try:
            keys.add(perception_key(perception))
        finally:
            perception.set_encoder_precision("auto")
    return keys


def assert_each_image_alone(enc: Any, x: torch.Tensor, precision: str) -> None:
    """``enc`` at ``precision`` gives a batch exactly what it gives each of its images alone."""
    enc.set_precision(precision)
    try:
        assert torch.equal(enc(x), torch.cat([enc(x[i:i + 1]) for i in range(x.shape[0])]))
    finally:
        enc.set_precision("auto")
