"""The linear backend the workbench's policies run on: ``workbench serve --head-backend auto|aten|onednn``.

``auto`` (serve's default) resolves per policy when it loads (:func:`resolve_head_backend`): an ACT
policy on a CPU device runs its fusion and head linear layers on ``onednn`` (float32 oneDNN kernels,
``stereopatch.core.linear``; equal to ``aten`` within 1e-5 and faster per viewer frame change,
docs/fidelity.md) when this torch's oneDNN works (:func:`onednn_problem`: checked once, with a tiny
linear layer); a Diffusion Policy, a GPU device, or a torch whose oneDNN fails keeps ``aten``, without
a warning. ``aten`` and ``onednn`` are what ``Policy.set_linear_backend(strict=False)`` gets as named.
Closed-loop commands (``workbench rollout``, ``stereopatch eval``) keep their own ``aten`` default.
"""

from __future__ import annotations

import functools
from typing import Any

__all__ = ["HEAD_BACKENDS", "onednn_problem", "resolve_head_backend", "policy_backend",
           "describe_head_backend", "backend_report"]

HEAD_BACKENDS = ("auto", "aten", "onednn")


@functools.lru_cache(maxsize=None)
def onednn_problem() -> str | None:
    """None when the ``onednn`` linear backend runs in this process (torch has oneDNN, and a tiny
    linear layer through it gives ``F.linear``'s numbers), else why not (checked once per process)."""
    import torch

    from stereopatch.core.linear import onednn_available, packed

    if not torch.backends.mkldnn.is_available() or not onednn_available():
        return "this torch has no oneDNN linear kernels"
    try:
        g = torch.Generator().manual_seed(0)
        lin = torch.nn.Linear(8, 4)
        x = torch.randn(3, 8, generator=g)
        with torch.no_grad():
            got, ref = packed(x, lin, "probe", lin.weight, lin.bias, None), lin(x)
    except Exception as e:  # noqa: BLE001 - any failure of the kernels means: stay on aten
        return f"oneDNN's linear kernel failed ({type(e).__name__}: {str(e)[:160]})"
    if not torch.allclose(got, ref, rtol=0, atol=1e-5):
        return "oneDNN's linear kernel does not give F.linear's numbers"
    return None


def _device_type(device: Any) -> str:
    return str(device).split(":", 1)[0].strip().lower()


def resolve_head_backend(backend: str, head_kind: str, device: Any = "cpu") -> str:
    """The linear backend a policy with head ``head_kind`` (``act`` / ``dp``) on ``device`` gets for
    ``backend`` (one of :data:`HEAD_BACKENDS`): ``auto`` is ``onednn`` for ACT on a CPU where oneDNN
    works, else ``aten``; ``aten`` / ``onednn`` are returned as they are."""
    if backend not in HEAD_BACKENDS:
        raise ValueError(f"unknown head backend {backend!r}; known: {', '.join(HEAD_BACKENDS)}")
    if backend != "auto":
        return backend
    ok = head_kind == "act" and _device_type(device) == "cpu" and onednn_problem() is None
    return "onednn" if ok else "aten"


def policy_backend(policy: Any, backend: str) -> str:
    """:func:`resolve_head_backend` for a loaded ``Policy``: its head kind, the device its weights are on."""
    param = next(policy.parameters(), None)
    return resolve_head_backend(backend, policy.head_kind, "cpu" if param is None else param.device)


def describe_head_backend(backend: str, device: Any = "cpu") -> str:
    """One line for serve's startup output: what ``backend`` means for this session's policies."""
    if backend != "auto":
        return backend
    if _device_type(device) != "cpu":
        return f"auto: aten (a {_device_type(device)} device)"
    why = onednn_problem()
    if why:
        return f"auto: aten ({why})"
    return "auto: onednn for ACT policies (fusion and head linear layers, float32), aten for Diffusion Policies"


def backend_report(backend: str, device: Any, loaded: dict[str, Any]) -> dict[str, Any]:
    """``/api/health``'s ``head_backend``: the option as given (``requested``), what an ACT policy gets
    here (``act``), and per loaded checkpoint policy its head's and fusion's backend (``policies``;
    a policy server runs its own and is left out)."""
    pols = {n: {"head": p.head_backend, "fusion": p.fusion_backend} for n, p in loaded.items()
            if hasattr(p, "head_backend") and hasattr(p, "fusion_backend")}
    act = resolve_head_backend(backend, "act", device) if backend in HEAD_BACKENDS else "unknown"
    return {"requested": str(backend), "act": act, "policies": pols}
