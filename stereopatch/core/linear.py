"""Weight-derived tensors cached per weight version, and the opt-in ``onednn`` linear backend.

``Folded`` keeps tensors built from a module's weights (concatenated projections, folded constants,
oneDNN-reordered weights) in the module's ``__dict__`` (never in ``state_dict``), keyed by the
weights' identity and in-place version counters (``stamp``: an optimiser step, ``copy_`` or
``load_state_dict`` invalidates an entry) and by the autocast state it was built under.

The ``onednn`` linear backend runs ``F.linear`` on oneDNN kernels (``torch.ops.mkldnn``) with the
weight reordered into oneDNN's blocked layout once per weight version: on CPUs where float32
``F.linear`` goes to MKL's sgemm at a fraction of the core's peak it is about 2x faster, and equal
to ``F.linear`` within float rounding. Used by the ACT head's fast path and by StereoPatch fusion at
inference (``Policy.set_head_backend`` / ``Policy.set_fusion_backend``); never under autograd.
The same backend's :func:`attention` runs an attention's two products on oneDNN too, a block of
query rows at a time (the block's scores stay in cache through the softmax).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

def stamp(*ts: torch.Tensor) -> tuple | None:
    """Identity of tensors' current values: storage, shape and in-place version (bumped by every
    optimiser step, ``copy_`` and ``load_state_dict``); None (nothing cached) when one of them is an
    inference tensor, which keeps no version counter."""
    if any(t.is_inference() for t in ts):
        return None
    return tuple((t.data_ptr(), tuple(t.shape), t._version, t.device.type, t.dtype) for t in ts)


def _autocast_state(stamp: tuple) -> tuple:
    """The autocast state that decides what ``make`` computes on the stamped tensors' devices:
    ``(device type, enabled, dtype)`` per device type (the dtype only where autocast is on)."""
    kinds = sorted({entry[3] for entry in stamp})
    return tuple((k, True, torch.get_autocast_dtype(k)) if torch.is_autocast_enabled(k) else (k, False, None)
                 for k in kinds)


class Folded:
    """Per-module cache of tensors derived from weights (and fixed inputs), rebuilt when a stamp changes.
    One entry per name and autocast state (a value folded under bfloat16 autocast is a bfloat16 tensor
    of rounded numbers, never the float32 one). Kept in the module's ``__dict__`` (never in
    ``state_dict``); values are built outside inference mode, without autograd."""

    def __init__(self):
        self._data: dict[tuple[str, tuple], tuple[tuple, tuple[torch.Tensor, ...]]] = {}

    def get(self, name: str, stamp: tuple | None, make) -> tuple[torch.Tensor, ...]:
        if stamp is None:
            with torch.no_grad():
                return tuple(make())
        key = (name, _autocast_state(stamp))
        hit = self._data.get(key)
        if hit is not None and hit[0] == stamp:
            return hit[1]
        with torch.inference_mode(False), torch.no_grad():
            val = tuple(t.detach().clone() for t in make())
        self._data[key] = (stamp, val)
        return val


def folded(m: nn.Module) -> Folded:
    f = m.__dict__.get("_folded")
    if f is None:
        f = m.__dict__["_folded"] = Folded()
    return f


LINEAR_BACKENDS = ("aten", "onednn")


def onednn_available() -> bool:
    """Whether this torch has the oneDNN linear kernels the ``onednn`` linear backend runs on."""
    return torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")


def packed(x: torch.Tensor, owner: nn.Module, key: str, W: torch.Tensor, b: torch.Tensor | None,
            stamp: tuple | None, relu: bool = False) -> torch.Tensor:
    """``F.linear(x, W, b)`` (then ReLU when ``relu``) on oneDNN, with ``W`` reordered into oneDNN's
    blocked layout once per weight version (``stamp``, the stamp ``W`` was built under)."""
    (pk,) = folded(owner).get("onednn_" + key, stamp, lambda: (torch.ops.mkldnn._reorder_linear_weight(W),))
    return torch.ops.mkldnn._linear_pointwise(x, pk, b, "relu" if relu else "none", [], "")


def dense(x: torch.Tensor, lin: nn.Linear, onednn: bool, relu: bool = False) -> torch.Tensor:
    """``lin(x)`` (then ReLU when ``relu``) on the chosen linear backend."""
    if onednn:
        return packed(x, lin, "weight", lin.weight, lin.bias, stamp(lin.weight), relu)
    y = lin(x)
    return F.relu(y) if relu else y


_ATTN_BLOCK = 340_000  # score entries (plus as many bias entries) per block of query rows: about 1.4 MB


def attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float,
              bias: torch.Tensor | None = None) -> torch.Tensor:
    """``softmax(q k^T scale + bias) v`` per head with the heads merged: ``q (B, h, N_q, d)``, ``k, v
    (B, h, N_k, d)`` (any strides), ``bias (N_q, N_k)`` shared by every head and batch item ->
    ``(B, N_q, h d)``, what ``scaled_dot_product_attention`` gives (then the usual
    ``transpose(1, 2).reshape``) within float rounding. Float32 on the CPU at inference (the ``onednn``
    backend, :func:`use_onednn`): both products on oneDNN (``k`` and ``v^T`` per head as plain
    weights), the bias added by the first product's post-op, the softmax in place, a block of query
    rows at a time (``_ATTN_BLOCK``). On this project's CPU, timed alone, at head width 64 (806
    tokens) it took 0.7x the fused kernel's time, at width 32 without a bias 0.8-0.9x, with one about
    the same (so the fusion's retrieval keeps the fused kernel); inside the whole ACT head and fusion
    on ``onednn`` about 0.93x (docs/fidelity.md)."""
    B, h, n_q, d = q.shape
    n_k = k.shape[2]
    out = q.new_empty(B, n_q, h * d)
    rows = max(1, _ATTN_BLOCK // (n_k * (1 if bias is None else 2)))
    rows = -(-n_q // -(-n_q // rows))  # blocks of equal size: 806 rows as 2 x 403 (faster than 3 or 1 here)
    lin = torch.ops.mkldnn._linear_pointwise
    for b in range(B):
        for i in range(h):
            kh, vt, qh = k[b, i].contiguous(), v[b, i].t().contiguous(), q[b, i] * scale
            for r in range(0, n_q, rows):
                if bias is None:
                    s = lin(qh[r:r + rows], kh, None, "none", [], "")
                else:
                    s = lin.binary(qh[r:r + rows], bias[r:r + rows], kh, None, "add")
                torch._softmax(s, -1, False, out=s)
                out[b, r:r + rows, i * d:(i + 1) * d] = lin(s, vt, None, "none", [], "")
    return out


def check_backend(backend: str, what: str) -> str:
    """``backend`` when it is a known linear backend this torch can run, else a ValueError naming ``what``."""
    if backend not in LINEAR_BACKENDS:
        raise ValueError(f"unknown {what} linear backend {backend!r}; known: {', '.join(LINEAR_BACKENDS)}")
    if backend == "onednn" and not onednn_available():
        raise ValueError("the onednn linear backend needs a torch built with oneDNN (torch.backends.mkldnn)")
    return backend


def use_onednn(backend: str, x: torch.Tensor, training: bool = False) -> bool:
    """Whether a module on ``backend`` runs its linear layers on oneDNN for the input ``x``: only for
    ``onednn`` at inference (eval mode, autograd off) on float32 CPU tensors outside autocast;
    everything else (training, saliency gradients, bfloat16 autocast, a GPU) keeps ``F.linear``."""
    return (backend == "onednn" and not training and not torch.is_grad_enabled() and x.device.type == "cpu"
            and x.dtype == torch.float32 and not torch.is_autocast_enabled("cpu"))
