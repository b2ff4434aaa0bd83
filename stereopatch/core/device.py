"""Where tensors run: ``--device auto|cpu|cuda[:N]|mps`` for every command, and the precision of the
frozen encoders on that device.

``resolve_device(spec)`` turns a device string into a ``torch.device`` *after checking that the
device exists*, so a command refuses an unavailable device at once, with one line that says why
and what to do, instead of failing deep inside a model:

- ``auto``: the first CUDA device when torch sees one, else Apple's MPS when available, else the CPU;
- ``cpu``; ``cuda`` (= ``cuda:0``) or ``cuda:N``: needs a CUDA build of torch and N below the
  number of visible devices; ``mps``: needs an MPS-capable torch on Apple silicon.

Encoder precision (``encoder_autocast_dtype``): the frozen ViT encoders (DINOv3, DeFM) run under
``torch.autocast`` on CUDA, in bfloat16 where the GPU supports it and float16 otherwise; on the CPU
and MPS they run in float32. Their output is always returned as float32. ``precision="float32"``
turns autocast off (exactness checks: equivalence with reference implementations, golden values).
Features computed at another precision are other numbers, so the feature cache keys on the
precision actually used.
"""

from __future__ import annotations

import contextlib
import os
from typing import Any, Iterator, Literal

import torch

DEVICE_CHOICES = "auto, cpu, cuda, cuda:N or mps"
Precision = Literal["auto", "float32", "bfloat16", "float16"]
PRECISIONS: tuple[str, ...] = ("auto", "float32", "bfloat16", "float16")
_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


class DeviceError(ValueError):
    """A requested device does not exist on this machine (or the string names no device)."""


def _torch_build() -> str:
    cuda = getattr(torch.version, "cuda", None)
    return f"torch {torch.__version__}" + (f" built for CUDA {cuda}" if cuda else ", a CPU-only build")


def _mps_available() -> bool:
    mps = getattr(torch.backends, "mps", None)
    return bool(mps is not None and mps.is_available())


def resolve_device(spec: str | torch.device | None = "auto") -> torch.device:
    """The ``torch.device`` for ``spec`` (``auto``, ``cpu``, ``cuda``, ``cuda:N``, ``mps``; None = auto).

    Raises :class:`DeviceError` naming the device, the reason and the fix when it is unavailable."""
    if isinstance(spec, torch.device):
        spec = str(spec)
    s = "auto" if spec is None else str(spec).strip().lower()
    if s == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", 0)
        if _mps_available():
            return torch.device("mps")
        return torch.device("cpu")
    if s == "cpu":
        return torch.device("cpu")
    if s == "cuda" or s.startswith("cuda:"):
        idx_s = s.partition(":")[2] or "0"
        if not idx_s.isdigit():
            raise DeviceError(f"device {spec!r}: the CUDA index must be a number (cuda:0, cuda:1, ...)")
        idx = int(idx_s)
        if not torch.cuda.is_available():
            why = ("this torch has no CUDA support" if not getattr(torch.version, "cuda", None)
                   else "no CUDA GPU is visible (driver missing, or CUDA_VISIBLE_DEVICES hides them)")
            raise DeviceError(f"device {spec!r} is not available: {why} ({_torch_build()}). Use --device cpu, "
                              f"or install a CUDA build of torch into .venv (README: GPU users).")
        n = torch.cuda.device_count()
        if idx >= n:
            raise DeviceError(f"device {spec!r} is not available: {n} CUDA device(s) visible "
                              f"(cuda:0..cuda:{n - 1})")
        return torch.device("cuda", idx)
    if s == "mps":
        if not _mps_available():
            raise DeviceError(f"device {spec!r} is not available: MPS needs Apple silicon with macOS 12.3+ and a "
                              f"torch built with MPS ({_torch_build()}). Use --device cpu.")
        return torch.device("mps")
    raise DeviceError(f"unknown device {spec!r}; use {DEVICE_CHOICES}")


def local_device(spec: str | None, local_rank: int | None) -> torch.device:
    """The device of one data-parallel worker: ``cuda`` / ``auto`` with CUDA become ``cuda:LOCAL_RANK``
    (one GPU per process, as ``torchrun`` starts them); anything else as :func:`resolve_device`."""
    dev = resolve_device(spec)
    if dev.type == "cuda" and local_rank is not None and (spec is None or ":" not in str(spec)):
        return resolve_device(f"cuda:{int(local_rank)}")
    return dev


def encoder_autocast_dtype(device: torch.device | str, precision: str = "auto") -> torch.dtype | None:
    """The autocast dtype of a frozen ViT encoder on ``device``, or None for plain float32.

    ``auto``: bfloat16 on CUDA GPUs that support it, float16 on older ones, float32 elsewhere;
    ``float32``: never autocast; ``bfloat16`` / ``float16``: that dtype (on the CPU too, where
    autocast supports bfloat16: used to measure how far bfloat16 features move)."""
    if precision not in PRECISIONS:
        raise ValueError(f"unknown encoder precision {precision!r}; known: {', '.join(PRECISIONS)}")
    dev = torch.device(device)
    if precision == "float32":
        return None
    if precision == "auto":
        if dev.type != "cuda":
            return None
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return _DTYPES[precision]


def precision_name(dtype: torch.dtype | None) -> str:
    """``float32`` for None, else the dtype's short name (``bfloat16``, ``float16``)."""
    return "float32" if dtype is None else str(dtype).replace("torch.", "")


@contextlib.contextmanager
def autocast(device: torch.device | str, dtype: torch.dtype | None) -> Iterator[None]:
    """``torch.autocast`` on ``device`` with ``dtype``; a no-op for ``dtype=None``."""
    if dtype is None:
        yield
        return
    with torch.autocast(device_type=torch.device(device).type, dtype=dtype):
        yield


def to_device(tensors: Any, device: torch.device, *, pin: bool | None = None) -> Any:
    """Move a tensor or a (nested) dict / list of tensors to ``device``. Host tensors bound for CUDA are
    first put in pinned (page-locked) memory and copied asynchronously (``non_blocking``), so the copy
    overlaps the previous step's GPU work; ``pin=False`` skips the pinning."""
    pin = (device.type == "cuda") if pin is None else pin
    if isinstance(tensors, dict):
        return {k: to_device(v, device, pin=pin) for k, v in tensors.items()}
    if isinstance(tensors, (list, tuple)):
        return type(tensors)(to_device(v, device, pin=pin) for v in tensors)
    if not torch.is_tensor(tensors):
        return tensors
    if tensors.device == device:
        return tensors
    if pin and tensors.device.type == "cpu" and device.type == "cuda":
        return tensors.pin_memory().to(device, non_blocking=True)
    return tensors.to(device)


def sync(device: torch.device | str) -> None:
    """Wait for the work queued on a GPU (CUDA, MPS), so that a wall-clock reading taken next covers it
    (stage timings); a no-op on the CPU."""
    d = torch.device(device)
    if d.type == "cuda":
        torch.cuda.synchronize(d)
    elif d.type == "mps":
        torch.mps.synchronize()


def describe(device: torch.device) -> dict[str, Any]:
    """JSON-ready facts about ``device`` (name, memory, torch build) for logs and benchmark output."""
    out: dict[str, Any] = {"device": str(device), "torch": torch.__version__}
    if device.type == "cuda":
        p = torch.cuda.get_device_properties(device)
        out.update(name=p.name, memory_gb=round(p.total_memory / 2**30, 1), capability=f"{p.major}.{p.minor}",
                   bf16=bool(torch.cuda.is_bf16_supported()))
    elif device.type == "cpu":
        out.update(threads=torch.get_num_threads(), cores=os.cpu_count())
    return out
