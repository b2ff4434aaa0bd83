"""The second CPU kernel set `make test` runs the numeric tests under (scripts/kernel_set.py)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "scripts"))
from kernel_set import second_kernel_set  # noqa: E402


def test_the_second_set_is_another_one_the_cpu_has():
    assert second_kernel_set("AVX2", True) == "default"
    assert second_kernel_set("AVX512", True) == "default"
    assert second_kernel_set("DEFAULT", True) == "avx2"  # forced to default on an AVX2 machine
    assert second_kernel_set("DEFAULT", False) == ""  # one kernel set only: the pass is skipped
    assert second_kernel_set("SVE256", False) == ""  # not x86: nothing to pick


def test_the_script_names_a_set_other_than_the_running_one():
    def run(env):
        out = subprocess.run([sys.executable, str(ROOT / "scripts" / "kernel_set.py")], env=env, capture_output=True,
                             text=True, timeout=120, check=True).stdout.strip()
        own = subprocess.run([sys.executable, "-c", "import torch; print(torch.backends.cpu.get_cpu_capability())"],
                             env=env, capture_output=True, text=True, timeout=120, check=True).stdout.strip()
        return own.lower(), out

    base = {k: v for k, v in os.environ.items() if k != "ATEN_CPU_CAPABILITY"}
    own, second = run(base)
    assert second != own
    if second:  # the named set is one torch runs here
        again, _ = run({**base, "ATEN_CPU_CAPABILITY": second})
        assert again == second
