"""Print the CPU kernel set (``ATEN_CPU_CAPABILITY`` value) for the second pass of ``make test``.

torch picks its vectorised CPU kernels at start-up (default / avx2 / avx512 on x86); results differ
between them in the last bits, and a closed loop amplifies that. ``make test`` runs the numeric tests
once under the machine's own kernel set and once under the one printed here, so a test that only
passes on one kernel set fails in CI rather than on a user's machine:

- the machine's own set is not ``default``: ``default`` (every x86 CPU and torch build has it);
- it is ``default`` (forced, or a CPU without AVX2): ``avx2`` when the CPU has AVX2;
- else nothing (a single kernel set, e.g. ARM): the second pass is skipped, saying why.
"""

from __future__ import annotations

from pathlib import Path


def cpu_has_avx2() -> bool:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return any(line.startswith("flags") and "avx2" in line.split(":", 1)[-1].split()
               for line in text.splitlines())


def second_kernel_set(own: str, has_avx2: bool) -> str:
    own = own.strip().lower()
    if own.startswith("avx"):  # AVX2, AVX512 (torch's names for its x86 kernel sets)
        return "default"
    if own == "default" and has_avx2:
        return "avx2"
    return ""


if __name__ == "__main__":
    import torch

    print(second_kernel_set(torch.backends.cpu.get_cpu_capability(), cpu_has_avx2()))
