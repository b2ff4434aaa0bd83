"""ONNX Runtime execution of the frozen ViTs: the ``ort-float32``, ``ort-int8``, ``ort-int8-all`` and
``ort-int8-lean`` encoder precisions.

Options, never defaults (``FrozenEncoder.set_precision``; the ViT encoders only, on the CPU). The
network is exported locally to ONNX (``torch.onnx.export``, the TorchScript-based exporter) for the
encoder's one input size, batch 1, with the position table of its patch grid folded in as a
constant, and run by an ``onnxruntime.InferenceSession`` (CPU execution provider, all graph
optimisations, ``intra_op_num_threads`` = ``torch.get_num_threads()`` when the session is made):

- ``ort-float32``: the exported graph as it is (fused LayerNorm, GELU, attention and MatMul + Add);
  equal to the torch network up to float rounding (relative RMS about 1e-6).
- ``ort-int8``: that graph through ``onnxruntime.quantization.quantize_dynamic``: every weight
  MatMul but the MLP output layers (``INT8_KEEP_FP32``, as the ``int8`` option) with int8 weights
  per output channel and uint8 activations quantised per call over the whole image (asymmetric, the
  full 8 bits; torch's dynamic path keeps 7); the attention products (Q K^T, P V) stay float32.
- ``ort-int8-all``: every weight MatMul int8, the MLP output layers as well, on a graph whose attention
  is one fused ``com.microsoft.MultiHeadAttention`` node per layer (float32: softmax(Q K^T) V in one
  kernel, no N x N tensor written out): the fastest option, with the largest error (docs/fidelity.md).
  The attention products stay float32: with per-call scales an int8 P V loses the small attention
  weights (measured: 68% relative RMS on the pretrained DINOv2).
- ``ort-int8-lean``: ``ort-int8-all``'s quantisation on a leaner float32 graph (``ort_lean.LeanViT``: no
  ``Split`` of fused projections, DINOv3's rotary embedding as one ``com.microsoft.RotaryEmbedding``
  node per query and key): the same features up to float rounding before each quantisation, less time
  outside the attention (docs/fidelity.md).

Each image of a batch runs on its own (batch 1): with per-call activation scales an image's features
would otherwise depend on the images beside it, and the memo / feature cache key single images.

Graphs are cached as files in the weights cache (``weights_cache_dir() / "onnx"``), named by a
sha256 of what they depend on: the encoder class, grid, input size, architecture spec, every weight
tensor, the precision, this module's recipe version and the torch / onnxruntime versions. A later
process (or encoder object) with the same weights loads the file instead of exporting again; an
unreadable file is exported again. Sessions are kept per encoder (in memory, beside the encoder, not
in it: a session cannot be copied or pickled) and remade only when the weights, the precision or the
thread count change. Accuracy and time: docs/fidelity.md (Encoder precision options).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
import threading
import warnings
import weakref
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from .base import INT8_KEEP_FP32, ORT_PRECISIONS, weights_cache_dir
from .ort_lean import LEAN_VERSION, LeanViT

RECIPE_VERSION = 1  # bump when the export or quantisation recipe changes what a cached graph computes
OPSET = 17
_INSTALL = "pip install onnxruntime onnx (or 'stereopatch-workbench[onnx]' plus onnx)"


class FixedGridViT(nn.Module):
    """A DeFM / DINOv2 ViT (``patch_embed``, ``cls_token``, ``position_table``, ``blocks``, ``norm``) at
    one patch grid, the position table resampled once and held as a constant: ``(B, 3, h, w)`` ->
    ``(B, 1 + N_p, D)``, the same tokens as the ViT's own forward."""

    def __init__(self, vit: nn.Module, grid: tuple[int, int]):
        super().__init__()
        self.vit = vit
        with torch.no_grad():
            self.register_buffer("pos", vit.position_table(*grid).detach().clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        v = self.vit
        embed = getattr(v.patch_embed, "proj", v.patch_embed)
        t = embed(x).flatten(2).transpose(1, 2)
        t = torch.cat([v.cls_token.expand(x.shape[0], -1, -1), t], dim=1) + self.pos
        for blk in v.blocks:
            t = blk(t)
        return v.norm(t)


class LastHiddenState(nn.Module):
    """A transformers vision model as ``pixel_values -> last_hidden_state`` (the DINOv3 ViT)."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.model(pixel_values=x).last_hidden_state


def export_module(enc: Any) -> nn.Module:
    """The module whose graph is exported for ``enc``: input ``(1, 3, h, w)`` -> every token."""
    if hasattr(enc.model, "position_table"):
        return FixedGridViT(enc.model, enc.grid).eval()
    return LastHiddenState(enc.model).eval()


def _versions() -> dict[str, str]:
    import onnxruntime

    return {"torch": torch.__version__.split("+")[0], "onnxruntime": onnxruntime.__version__}


def weights_digest(enc: Any) -> str:
    """sha256 (hex) of every weight tensor of ``enc.model`` (names, dtypes, bytes)."""
    h = hashlib.sha256()
    for name, t in sorted(enc.model.state_dict().items()):
        h.update(name.encode())
        h.update(str(t.dtype).encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def graph_digest(enc: Any, precision: str, weights: str | None = None) -> str:
    """sha256 (hex) of everything the cached graph of ``enc`` at ``precision`` depends on (``weights``:
    ``weights_digest(enc)``, computed when not given)."""
    ident = {"class": type(enc).__name__, "grid": list(enc.grid), "input_size": list(enc.input_size()),
             "in_channels": int(enc.in_channels), "spec": repr(getattr(enc, "spec", None)),
             "config": repr(getattr(enc.model, "config", None)), "precision": precision,
             "recipe": RECIPE_VERSION, "opset": OPSET, "keep_fp32": list(INT8_KEEP_FP32), **_versions(),
             "weights": weights or weights_digest(enc)}
    return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()


def attention_shape(enc: Any) -> tuple[int, int, int]:
    """``(heads, width, layers)`` of ``enc``'s ViT (DeFM / DINOv2 blocks, or a transformers config)."""
    m = enc.model
    if hasattr(m, "blocks"):
        return int(m.blocks[0].attn.heads), int(m.cls_token.shape[-1]), len(m.blocks)
    c = m.config
    return int(c.num_attention_heads), int(c.hidden_size), int(c.num_hidden_layers)


def _mha_symbolic(heads: int, width: int):
    """An ONNX symbolic of ``aten::scaled_dot_product_attention`` on ``(1, heads, N, width / heads)``
    tensors: one ``com.microsoft.MultiHeadAttention`` node (inputs and output ``(1, N, width)``)."""
    from torch.onnx import symbolic_helper as sh

    dh = width // heads

    def given(v) -> bool:
        return v is not None and not sh._is_none(v)

    def symbolic(g, q, k, v, attn_mask=None, dropout_p=None, is_causal=None, scale=None, enable_gqa=None):
        if given(attn_mask) or (given(is_causal) and sh._maybe_get_const(is_causal, "b")):
            raise ValueError("fused attention export: a mask or causal attention is not supported")
        sc = sh._maybe_get_const(scale, "f") if given(scale) else float(dh) ** -0.5
        if not isinstance(sc, float):
            raise ValueError("fused attention export: the attention scale is not a constant")
        to3 = g.op("Constant", value_t=torch.tensor([1, -1, width], dtype=torch.int64))
        to4 = g.op("Constant", value_t=torch.tensor([1, -1, heads, dh], dtype=torch.int64))

        def bsd(t):  # (1, H, N, dh) -> (1, N, H * dh)
            return g.op("Reshape", g.op("Transpose", t, perm_i=[0, 2, 1, 3]), to3)

        o = g.op("com.microsoft::MultiHeadAttention", bsd(q), bsd(k), bsd(v), num_heads_i=heads, scale_f=sc)
        return g.op("Transpose", g.op("Reshape", o, to4), perm_i=[0, 2, 1, 3])

    return symbolic


_EXPORT_LOCK = threading.Lock()  # the fused-attention symbolic is registered process-wide while it exports


def _export_fp32(enc: Any, dst: Path, fused_attention: bool = False, lean: bool = False) -> None:
    """Export ``enc``'s network to ``dst`` (``fused_attention``: each attention as one MultiHeadAttention node;
    ``lean``: ``ort_lean.LeanViT``'s form of it, fused attention included)."""
    fused_attention = fused_attention or lean
    h, w = enc.input_size()
    example = torch.zeros(1, enc.in_channels, h, w)
    heads, width, layers = attention_shape(enc) if fused_attention else (0, 0, 0)
    kw: dict[str, Any] = {"custom_opsets": {"com.microsoft": 1}} if fused_attention else {}
    with _EXPORT_LOCK, warnings.catch_warnings(), torch.inference_mode(False), torch.no_grad():
        warnings.simplefilter("ignore")  # the exporter's notices (tracer warnings, its deprecation)
        if fused_attention:
            torch.onnx.register_custom_op_symbolic("aten::scaled_dot_product_attention",
                                                   _mha_symbolic(heads, width), OPSET)
        try:
            module = LeanViT(enc).eval() if lean else export_module(enc)
            torch.onnx.export(module, (example,), str(dst), input_names=["x"], output_names=["tokens"],
                              dynamo=False, opset_version=OPSET, do_constant_folding=True, **kw)
        finally:
            if fused_attention:
                torch.onnx.unregister_custom_op_symbolic("aten::scaled_dot_product_attention", OPSET)
    if fused_attention:
        import onnx

        found = sum(n.op_type == "MultiHeadAttention" for n in onnx.load(str(dst), load_external_data=False).graph.node)
        if found != layers:
            raise RuntimeError(f"fused attention export of {type(enc).__name__}: {found} MultiHeadAttention nodes "
                               f"for {layers} layers (its attention does not call scaled_dot_product_attention)")


def keep_fp32_nodes(graph_path: Path) -> list[str]:
    """Names of the graph's MatMul nodes of the layers ``INT8_KEEP_FP32`` keeps float32 (the exporter
    names nodes by module path: ``/blocks.0/mlp/fc2/MatMul``)."""
    import onnx

    g = onnx.load(str(graph_path), load_external_data=False).graph
    return [n.name for n in g.node if n.op_type == "MatMul" and any(p in INT8_KEEP_FP32 for p in n.name.split("/"))]


def _quantize(src: Path, dst: Path, keep_fp32: bool = True) -> None:
    """Dynamic int8 of the weight MatMuls of ``src`` (``keep_fp32``: not those ``keep_fp32_nodes`` names)."""
    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    root = logging.getLogger()
    quiet, spare = _Silence(), logging.NullHandler()  # its advice to pre-process: logged on the root logger
    root.addFilter(quiet)
    root.addHandler(spare)  # a handler there: logging.warning does not install basicConfig's own
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            quantize_dynamic(str(src), str(dst), per_channel=True, weight_type=QuantType.QInt8,
                             op_types_to_quantize=["MatMul"],
                             nodes_to_exclude=keep_fp32_nodes(src) if keep_fp32 else [],
                             extra_options={"MatMulConstBOnly": True,  # float tensors after a com.microsoft node
                                            "DefaultTensorType": onnx.TensorProto.FLOAT})
    finally:
        root.removeFilter(quiet)
        root.removeHandler(spare)


class _Silence(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith("Please consider to run pre-processing")


def _atomic(build, dst: Path) -> None:
    """Write ``dst`` through ``build(tmp_path)`` and a rename, so a reader never sees half a file."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=dst.parent, prefix=dst.stem + ".", suffix=".tmp.onnx")
    os.close(fd)
    try:
        build(Path(tmp))
        os.replace(tmp, dst)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def graph_path(enc: Any, precision: str, *, rebuild: bool = False) -> Path:
    """The cached ONNX graph of ``enc`` at ``precision`` (one of ``ORT_PRECISIONS``), exported (and
    quantised) first when the cache does not hold it or ``rebuild``. ``ort-int8-all`` quantises a float32
    graph of its own, exported with fused attention, ``ort-int8-lean`` one exported from ``ort_lean.LeanViT``
    (each cached as well; no option runs them as they are)."""
    if precision not in ORT_PRECISIONS:
        raise ValueError(f"not an ONNX Runtime precision: {precision!r}; known: {', '.join(ORT_PRECISIONS)}")
    d, wd = weights_cache_dir() / "onnx", weights_digest(enc)
    fused, lean = precision == "ort-int8-all", precision == "ort-int8-lean"
    base = "ort-float32-fused-attention" if fused else f"ort-float32-lean-v{LEAN_VERSION}" if lean else "ort-float32"
    fp32 = d / f"{type(enc).__name__.lower()}-{graph_digest(enc, base, wd)[:20]}.onnx"
    if rebuild or not fp32.is_file():
        _atomic(lambda p: _export_fp32(enc, p, fused_attention=fused, lean=lean), fp32)
    if precision == "ort-float32":
        return fp32
    qname = f"{precision}-v{LEAN_VERSION}" if lean else precision
    q = d / f"{type(enc).__name__.lower()}-{graph_digest(enc, qname, wd)[:20]}.int8.onnx"
    if rebuild or not q.is_file():
        _atomic(lambda p: _quantize(fp32, p, keep_fp32=not (fused or lean)), q)
    return q


class OrtNet:
    """An ``onnxruntime`` session over one cached graph: ``(B, 3, h, w)`` float -> ``(B, prefix + N_p, D)``
    float32, each image run on its own."""

    def __init__(self, path: Path, threads: int):
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = max(1, int(threads))
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.path = path
        self.session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if x.device.type != "cpu":
            raise ValueError(f"the ONNX Runtime encoder precisions run on the CPU, not on {x.device}")
        a = x.detach().to(torch.float32).contiguous().numpy()
        outs = [self.session.run(None, {"x": a[i:i + 1]})[0] for i in range(a.shape[0])]
        return torch.from_numpy(np.concatenate(outs) if len(outs) != 1 else outs[0])


_SESSIONS: "weakref.WeakKeyDictionary[Any, tuple[tuple, OrtNet]]" = weakref.WeakKeyDictionary()
_LOCK = threading.Lock()


def ort_net(enc: Any) -> OrtNet:
    """The session for ``enc`` at its precision (made on first use; remade when the weights, the
    precision or ``torch.get_num_threads()`` change)."""
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        raise ImportError(f"encoder precision {enc.precision!r} needs onnxruntime and onnx: {_INSTALL}") from None
    return cached_net(enc, _SESSIONS, "ONNX Runtime",
                      lambda rebuild, threads: OrtNet(graph_path(enc, enc.precision, rebuild=rebuild), threads))


def cached_net(enc: Any, cache: "weakref.WeakKeyDictionary[Any, tuple[tuple, Any]]", runtime: str,
               make: Any) -> Any:
    """``enc``'s runnable graph from ``cache``, made by ``make(rebuild, threads)`` on first use and again
    when the weights, the precision or ``torch.get_num_threads()`` change; when the cached graph file
    does not load (damaged), made once more with ``rebuild=True``. ValueError off the CPU (``runtime``
    names the engine in the message)."""
    params = list(enc.model.parameters())
    if params and params[0].device.type != "cpu":
        raise ValueError(f"encoder precision {enc.precision!r} runs on the CPU only ({runtime}); this encoder "
                         f"is on {params[0].device}: use precision 'auto' there")
    stamp = (tuple((p.data_ptr(), p._version) for p in params), enc.precision, torch.get_num_threads())
    with _LOCK:
        hit = cache.get(enc)
        if hit is not None and hit[0] == stamp:
            return hit[1]
        try:
            net = make(False, stamp[2])
        except Exception:  # noqa: BLE001 - a damaged cache file: export / quantise it again, once
            net = make(True, stamp[2])
        cache[enc] = (stamp, net)
        return net


def ort_tokens(enc: Any, x: torch.Tensor) -> torch.Tensor:
    """Every token ``(B, prefix + N_p, D)`` of the preprocessed input ``x`` through ``enc``'s session."""
    return ort_net(enc)(x)


__all__ = ["FixedGridViT", "LastHiddenState", "OrtNet", "attention_shape", "cached_net", "export_module", "graph_digest", "graph_path",
           "keep_fp32_nodes", "ort_net", "ort_tokens", "weights_digest"]
