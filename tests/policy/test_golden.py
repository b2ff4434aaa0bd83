"""Golden-output regression for a seeded tiny ACT and DP policy (regenerate: see golden.py)."""

from __future__ import annotations

import pytest
import torch
from golden import HEADS, compute_outputs, golden_path, load_golden, seeded_policy

REGEN = "if the change is intended, regenerate with `.venv/bin/python tests/policy/golden.py --regenerate`"


@pytest.mark.parametrize("head", HEADS)
def test_stored_weights_reproduce_the_golden_outputs(head):
    assert golden_path(head).is_file(), f"golden file missing: {REGEN}"
    policy, _, inputs, expected = load_golden(head)
    got = compute_outputs(policy, inputs)
    for k, want in expected.items():
        torch.testing.assert_close(got[k], want, rtol=1e-4, atol=1e-5,
                                   msg=lambda m, k=k: f"golden output {k!r} of the {head} policy changed ({m}); {REGEN}")


@pytest.mark.parametrize("head", HEADS)
def test_seeded_build_reproduces_the_golden_weights(head):
    _, weights, _, _ = load_golden(head)
    fresh = seeded_policy(head).state_dict()
    assert sorted(fresh) == sorted(weights), f"the {head} policy's parameter names changed; {REGEN}"
    for k, v in weights.items():
        torch.testing.assert_close(fresh[k], v, rtol=0, atol=0,
                                   msg=lambda m, k=k: f"seeded initialisation of {k!r} changed ({m}); {REGEN}")
