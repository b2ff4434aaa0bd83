"""The policy-server package installed in .venv-lerobot (its own Python and torch, as a framework's
environment would have it) serves the package's example module; this environment's copy of the same
seeded module gives the same chunk and the same attention. Here, not in tests/policy_server: `make
test` builds .venv-lerobot while the rest of the suite runs and runs this folder once it is there."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from process_helpers import stop

from stereopatch_policy_server import protocol as P
from stereopatch_policy_server.client import PolicyClient

ROOT = Path(__file__).resolve().parents[2]
LEROBOT_PY = ROOT / ".venv-lerobot" / "bin" / "python"
READY = LEROBOT_PY.exists() and (ROOT / ".venv-lerobot" / ".installed").exists()


@pytest.mark.skipif(not READY, reason="no .venv-lerobot (scripts/lerobot_env.sh; `make test` builds it first)")
def test_served_from_another_environment_equals_the_module_here(rng):
    """The package in .venv-lerobot (its own Python and torch) serves the example; this environment's
    copy of the same seeded module gives the same chunk."""
    from stereopatch_policy_server.torch_module import example

    p = subprocess.Popen([str(LEROBOT_PY), "-m", "stereopatch_policy_server",
                          "stereopatch_policy_server.torch_module:example", "--no-token", "--threads", "1"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        info = json.loads(p.stdout.readline())
        here = example()
        o = [P.observation({"front": rng.integers(0, 256, (48, 64, 3), dtype=np.uint8),
                            "wrist": rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)}, rng.normal(size=7),
                           depth={"front": rng.uniform(0.3, 2.0, (48, 64))}) for _ in range(3)]
        with PolicyClient(info["url"]) as c:
            a, a_n = c.infer(o)
            cap = c.capture(o[0])
        ref, ref_n = here.infer_batch([P.check_observation(x) for x in o])
        np.testing.assert_allclose(a, ref, atol=1e-5)
        np.testing.assert_allclose(a_n, ref_n, atol=1e-5)
        np.testing.assert_allclose(cap["layers"][1]["weights"], here.capture(P.check_observation(o[0]))["layers"][1]["weights"],
                                   atol=1e-5)
    finally:
        stop(p)
