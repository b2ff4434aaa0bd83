"""Golden-output regression for a seeded tiny ACT and DP policy (regenerate: see golden.py).

The golden files are written on one machine; these tests run on any CPU, under any of torch's
kernel sets (``ATEN_CPU_CAPABILITY`` default / avx2 / avx512), so neither comparison is bit-exact.
Between kernel sets a float32 result moves by a few units in the last place: vectorised and scalar
kernels sum in another order and fuse other multiply-adds (measured: outputs <= 1.2e-6 of values
~3, seeded weights <= 7e-7 of values ~1, between the default and avx2 kernels). The tolerances below
are about a hundred times that drift and thousands of times smaller than what a real change moves
(another initialisation, seed or layer changes values by the order of their spread, 1e-2 and up).
"""

from __future__ import annotations

import pytest
import torch
from golden import HEADS, compute_outputs, golden_path, load_golden, seeded_policy

# forward pass: rtol 1e-4 of the value plus 1e-5 (an untrained DP's actions reach ~1e4: relative counts)
OUT_RTOL, OUT_ATOL = 1e-4, 1e-5
# seeded initialisation: the draws are the same; transforms of them (normal_, scaling) are kernels too
INIT_RTOL, INIT_ATOL = 1e-5, 1e-5
REGEN = "if the change is intended, regenerate with `.venv/bin/python tests/policy/golden.py --regenerate`"


@pytest.mark.parametrize("head", HEADS)
def test_stored_weights_reproduce_the_golden_outputs(head):
    assert golden_path(head).is_file(), f"golden file missing: {REGEN}"
    policy, _, inputs, expected = load_golden(head)
    got = compute_outputs(policy, inputs)
    for k, want in expected.items():
        torch.testing.assert_close(got[k], want, rtol=OUT_RTOL, atol=OUT_ATOL,
                                   msg=lambda m, k=k: f"golden output {k!r} of the {head} policy changed ({m}); {REGEN}")


@pytest.mark.parametrize("head", HEADS)
def test_seeded_build_reproduces_the_golden_weights(head):
    _, weights, _, _ = load_golden(head)
    fresh = seeded_policy(head).state_dict()
    assert sorted(fresh) == sorted(weights), f"the {head} policy's parameter names changed; {REGEN}"
    for k, v in weights.items():
        torch.testing.assert_close(fresh[k], v, rtol=INIT_RTOL, atol=INIT_ATOL,
                                   msg=lambda m, k=k: f"seeded initialisation of {k!r} changed ({m}); {REGEN}")
