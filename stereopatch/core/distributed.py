"""Data-parallel training across processes (``torch.distributed``), as ``torchrun`` starts them.

``torchrun --nproc-per-node N -m stereopatch.cli train ...`` starts N copies of the trainer with
``RANK`` / ``WORLD_SIZE`` / ``LOCAL_RANK`` / ``MASTER_ADDR`` / ``MASTER_PORT`` in the environment;
:func:`from_env` joins them into one process group (NCCL on CUDA, gloo on the CPU) and returns a
:class:`Dist` handle; without those variables it returns the single-process handle (``world = 1``),
whose collective operations are no-ops, so the trainer has one code path.

How the trainer splits the work (``stereopatch.training.train``): every process draws the same global batch
of ``batch_size`` samples and the same per-sample noise from identically seeded generators, and
trains on its contiguous ``batch_size / world`` slice; gradients are averaged by
``DistributedDataParallel``; losses are normalised by the whole batch's count of real action steps.
The loss curve therefore equals the single-process one at the same global batch (up to float
summation order), except for dropout masks, which each process draws for its own slice.

Rendezvous: ``torchrun`` uses a TCP store that listens on every interface of the master node. On
one machine :func:`launch_local` starts the processes itself and meets them through a file
(``STEREOPATCH_DIST_INIT=file://...``, a ``FileStore``), with gloo on the loopback interface, so
nothing listens beyond 127.0.0.1 (the tests and ``bench/paper_preset.py`` use it).
"""

from __future__ import annotations

import datetime as _dt
import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import torch


@dataclass
class Dist:
    """This process's place in the group: ``rank`` of ``world`` (``local_rank`` on its machine)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    backend: str | None = None
    owns_group: bool = False  # this handle initialised the process group (and destroys it)

    @property
    def enabled(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        """The process that writes checkpoints, logs and progress bars."""
        return self.rank == 0

    def barrier(self) -> None:
        if self.enabled:
            torch.distributed.barrier()

    def all_mean(self, values: dict[str, float], device: torch.device) -> dict[str, float]:
        """The mean of each value over all processes (every process gets the same numbers)."""
        if not self.enabled or not values:
            return values
        keys = sorted(values)
        t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64,
                         device=device if self.backend == "nccl" else "cpu")
        torch.distributed.all_reduce(t)
        t /= self.world
        return {k: float(v) for k, v in zip(keys, t.tolist())}

    def all_sum(self, value: float, device: torch.device) -> float:
        if not self.enabled:
            return float(value)
        t = torch.tensor([float(value)], dtype=torch.float64, device=device if self.backend == "nccl" else "cpu")
        torch.distributed.all_reduce(t)
        return float(t.item())

    def shard(self, n: int) -> slice:
        """This process's contiguous slice of a global batch of ``n`` samples."""
        if n % self.world:
            raise ValueError(f"the global batch size {n} must be divisible by the number of data-parallel "
                             f"processes ({self.world})")
        b = n // self.world
        return slice(self.rank * b, (self.rank + 1) * b)

    def close(self) -> None:
        if self.owns_group and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
            self.owns_group = False


def from_env(device_type: str = "cpu", timeout_s: float = 1800.0) -> Dist:
    """Join the process group that ``torchrun`` describes in the environment (``WORLD_SIZE > 1``), or
    return the single-process handle. ``device_type`` picks the backend: NCCL for ``cuda``, else gloo."""
    world = int(os.environ.get("WORLD_SIZE", "1") or 1)
    if world <= 1:
        return Dist()
    rank = int(os.environ["RANK"])
    local = int(os.environ.get("LOCAL_RANK", rank))
    backend = "nccl" if device_type == "cuda" else "gloo"
    if torch.distributed.is_initialized():
        return Dist(rank, world, local, torch.distributed.get_backend(), owns_group=False)
    init = os.environ.get("STEREOPATCH_DIST_INIT") or "env://"
    torch.distributed.init_process_group(backend=backend, init_method=init, rank=rank, world_size=world,
                                         timeout=_dt.timedelta(seconds=timeout_s))
    return Dist(rank, world, local, backend, owns_group=True)


def launch_local(nproc: int, argv: Sequence[str], *, timeout_s: float = 600.0, env: dict[str, str] | None = None,
                 cwd: str | os.PathLike | None = None) -> list[subprocess.CompletedProcess]:
    """Run ``python -m stereopatch.cli ARGV`` as ``nproc`` data-parallel processes on this machine (what
    ``torchrun --nproc-per-node nproc`` does), meeting through a file instead of a TCP store; returns
    each process's result (stdout/stderr captured). Raises ``RuntimeError`` with the failing process's
    output when one fails, ``subprocess.TimeoutExpired`` after ``timeout_s``."""
    if nproc < 1:
        raise ValueError(f"nproc must be >= 1, got {nproc}")
    with tempfile.TemporaryDirectory(prefix="stereopatch-dist-") as d:
        store = Path(d) / "store"
        base = {**os.environ, **(env or {}), "WORLD_SIZE": str(nproc), "STEREOPATCH_DIST_INIT": f"file://{store}",
                "GLOO_SOCKET_IFNAME": (env or {}).get("GLOO_SOCKET_IFNAME", "lo"), "OMP_NUM_THREADS":
                (env or {}).get("OMP_NUM_THREADS", os.environ.get("OMP_NUM_THREADS", "1"))}
        procs = [subprocess.Popen([sys.executable, "-m", "stereopatch.cli", *argv], cwd=cwd,
                                  env={**base, "RANK": str(r), "LOCAL_RANK": str(r)}, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True) for r in range(nproc)]
        results = []
        try:
            for r, p in enumerate(procs):
                out, err = p.communicate(timeout=timeout_s)
                results.append(subprocess.CompletedProcess(p.args, p.returncode, out, err))
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
                    p.wait()
    bad = [(r, res) for r, res in enumerate(results) if res.returncode != 0]
    if bad:
        r, res = bad[0]
        raise RuntimeError(f"data-parallel process {r} of {nproc} failed (exit {res.returncode}):\n"
                           f"{res.stderr[-4000:]}")
    return results
