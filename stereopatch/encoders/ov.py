"""OpenVINO execution of the frozen ViTs: the ``ov-int8`` encoder precision.

An option, never a default (``FrozenEncoder.set_precision``; the ViT encoders only, on the CPU). The
network's plain float32 ONNX graph (``ort-float32``'s export, ``stereopatch.encoders.ort``: MatMul and
Softmax, no ``com.microsoft`` operators) is statically quantised in QDQ form by
``onnxruntime.quantization.quantize_static`` and run by OpenVINO's CPU plugin:

- only the weight MatMuls (those whose second input is a weight) get ``QuantizeLinear`` /
  ``DequantizeLinear`` pairs, all but the MLP output layers (``INT8_KEEP_FP32``): int8 weights per output
  channel, uint8 activations per tensor at a fixed scale and zero point (``RECIPE``); the MLP output layers,
  the attention products (Q K^T, P V), LayerNorms and additions stay float;
- the activation scales come from MinMax calibration on fixed bundled frames
  (``calibration_inputs``: three frames of the first episode of each bundled task, its RGB for an RGB
  ViT, its depth for a depth ViT, through the encoder's own preprocessing), so they are the same on
  every machine and part of the cached graph's name;
- OpenVINO fuses each pair into an int8 fully connected kernel (AVX-512 VNNI here) and runs the rest,
  attention included, at its default inference precision: bfloat16 on CPUs with AVX-512 BF16 or AMX,
  float32 elsewhere. The features therefore depend on the CPU; their tested bounds hold on both.

Each image of a batch runs on its own (batch 1, the graph's one input shape), as with the ``ort-*``
options. The quantised graph is cached as a file in the weights cache (``weights_cache_dir() /
"onnx"``), named by a sha256 of the weights, the float32 graph's identity, the calibration inputs and
the recipe; OpenVINO compiles it once per encoder and thread count (``INFERENCE_NUM_THREADS`` =
``torch.get_num_threads()``). Needs ``openvino`` (``pip install -e '.[openvino]'``) besides
``onnxruntime`` and ``onnx``. OpenVINO's telemetry is switched off (``OPENVINO_TELEMETRY_OPTOUT=1``)
before it is imported: importing ``openvino`` initialises the telemetry of its model converter, which
this module never calls. Accuracy and time: docs/fidelity.md (Encoder precision options).
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import os
import threading
import warnings
import weakref
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .base import INT8_KEEP_FP32, OV_PRECISIONS, weights_cache_dir
from .ort import _atomic, cached_net, graph_digest, graph_path, ort_tokens, weights_digest

OV_RECIPE_VERSION = 1  # bump when the quantisation recipe or the calibration frames change what a cached graph computes
# the quantisation: int8 weights per output channel (symmetric), uint8 activations per tensor with a zero point
# (asymmetric), the MLP output layers (INT8_KEEP_FP32) left float as the int8 and ort-int8 options leave them: their
# inputs carry the ViTs' activation outliers, which one static scale per tensor holds worse than a per-call one.
# Measured on the pretrained DINOv2 (docs/fidelity.md): 3.7% relative RMS this way; 4.5% with those layers int8
# too (1.1x faster); symmetric int8 activations 4.8% / 9.7%.
RECIPE = {"per_channel": True, "activation": "uint8", "symmetric": False, "keep_fp32": True}
CALIBRATION_TASKS = ("pick_place", "stack_extract")  # the first episode of each, frames 0, n / 3, 2 n / 3
CALIBRATION_ROOT = Path(__file__).resolve().parents[2] / "sample_data" / "episodes"
INSTALL = "pip install -e '.[openvino]' (or pip install openvino==2026.5.1)"


def import_openvino(precision: str = "ov-int8"):
    """The ``openvino`` module, imported with its telemetry opted out; a clear ImportError without it."""
    os.environ["OPENVINO_TELEMETRY_OPTOUT"] = "1"  # nothing sent, nothing written under ~/intel
    try:
        import openvino
    except ImportError:
        raise ImportError(f"encoder precision {precision!r} needs OpenVINO: {INSTALL}") from None
    return openvino


@functools.lru_cache(maxsize=4)
def calibration_frames(modality: str, root: str | None = None) -> torch.Tensor:
    """The raw calibration frames of ``modality`` (``rgb``: ``(6, H, W, 3)`` uint8; ``depth``: ``(6, H, W)``
    float metres): frames 0, n / 3 and 2 n / 3 of the first episode of each of ``CALIBRATION_TASKS``."""
    from stereopatch.data.store import list_episodes, open_episode

    base = Path(root) if root else CALIBRATION_ROOT
    out = []
    for task in CALIBRATION_TASKS:
        eps = list_episodes(base / task) if (base / task).is_dir() else []
        if not eps:
            raise FileNotFoundError(f"encoder precision 'ov-int8' calibrates on the bundled episodes, not found at "
                                    f"{base / task}: run from a checkout that has sample_data/episodes")
        ep = open_episode(eps[0])
        for t in (0, len(ep) // 3, 2 * len(ep) // 3):
            out.append(np.asarray(getattr(ep.observation(t), modality)))
    return torch.from_numpy(np.stack(out))


def calibration_inputs(enc: Any) -> list[np.ndarray]:
    """``(1, C, h, w)`` float32 inputs of ``enc``'s graph: ``calibration_frames`` of its modality through
    ``enc.preprocess``."""
    raw = calibration_frames("depth" if enc.modality == "depth" else "rgb")
    with torch.inference_mode():
        x = enc.preprocess(raw).to(torch.float32).contiguous().numpy()
    return [x[i:i + 1].copy() for i in range(x.shape[0])]


def weight_matmuls(graph: Path, keep_fp32: bool) -> list[str]:
    """Names of the MatMul nodes of ``graph`` whose second input is an initializer (the linear layers),
    without the ``INT8_KEEP_FP32`` ones when ``keep_fp32``."""
    import onnx

    g = onnx.load(str(graph), load_external_data=False).graph
    inits = {i.name for i in g.initializer}
    return [n.name for n in g.node if n.op_type == "MatMul" and len(n.input) == 2 and n.input[1] in inits
            and not (keep_fp32 and any(p in INT8_KEEP_FP32 for p in n.name.split("/")))]


class _Silence(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:  # the quantiser's advice to pre-process the graph
        return not record.getMessage().startswith("Please consider")


class _Reader:
    """``onnxruntime.quantization.CalibrationDataReader`` over a list of inputs named ``x``."""

    def __init__(self, inputs: list[np.ndarray]):
        self._it = iter(inputs)

    def get_next(self) -> dict[str, np.ndarray] | None:
        a = next(self._it, None)
        return None if a is None else {"x": a}


def quantize_qdq(src: Path, dst: Path, inputs: list[np.ndarray], recipe: dict | None = None) -> None:
    """Static QDQ int8 of the weight MatMuls of ``src`` into ``dst``, calibrated (MinMax) on ``inputs``."""
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    r = {**RECIPE, **(recipe or {})}
    reader = type("Reader", (_Reader, CalibrationDataReader), {})(inputs)
    root = logging.getLogger()
    quiet, spare = _Silence(), logging.NullHandler()  # its advice to pre-process: logged on the root logger
    root.addFilter(quiet)
    root.addHandler(spare)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            quantize_static(str(src), str(dst), reader, quant_format=QuantFormat.QDQ, per_channel=r["per_channel"],
                            activation_type=QuantType.QInt8 if r["activation"] == "int8" else QuantType.QUInt8,
                            weight_type=QuantType.QInt8, op_types_to_quantize=["MatMul"],
                            nodes_to_quantize=weight_matmuls(src, r["keep_fp32"]),
                            calibration_providers=["CPUExecutionProvider"],
                            extra_options={"ActivationSymmetric": bool(r["symmetric"]), "WeightSymmetric": True})
    finally:
        root.removeFilter(quiet)
        root.removeHandler(spare)


def ov_digest(enc: Any, inputs: list[np.ndarray], recipe: dict | None = None, weights: str | None = None) -> str:
    """sha256 (hex) of what the quantised graph of ``enc`` depends on: the float32 graph's identity (its
    weights, grid, export recipe, torch / onnxruntime versions), the calibration inputs and the recipe."""
    h = hashlib.sha256()
    h.update(graph_digest(enc, f"ov-int8-v{OV_RECIPE_VERSION}", weights).encode())
    h.update(json.dumps({**RECIPE, **(recipe or {})}, sort_keys=True).encode())
    for a in inputs:
        h.update(str(a.shape).encode())
        h.update(np.ascontiguousarray(a, dtype=np.float32).tobytes())
    return h.hexdigest()


def ov_graph_path(enc: Any, *, rebuild: bool = False, recipe: dict | None = None) -> Path:
    """The cached QDQ graph of ``enc`` (``ov-int8``), quantised first from its cached ``ort-float32`` graph
    when the cache does not hold it or ``rebuild``."""
    inputs = calibration_inputs(enc)
    wd = weights_digest(enc)
    fp32 = graph_path(enc, "ort-float32", rebuild=rebuild)
    q = weights_cache_dir() / "onnx" / f"{type(enc).__name__.lower()}-{ov_digest(enc, inputs, recipe, wd)[:20]}.qdq.onnx"
    if rebuild or not q.is_file():
        _atomic(lambda p: quantize_qdq(fp32, p, inputs, recipe), q)
    return q


_CORE: list = []


def _core():
    if not _CORE:
        _CORE.append(import_openvino().Core())
    return _CORE[0]


class OvNet:
    """An OpenVINO compiled model over one cached graph: ``(B, C, h, w)`` float -> ``(B, prefix + N_p, D)``
    float32, each image run on its own."""

    def __init__(self, path: Path, threads: int):
        self.path = path
        self.threads = max(1, int(threads))
        self.compiled = _core().compile_model(str(path), "CPU", {
            "INFERENCE_NUM_THREADS": self.threads, "NUM_STREAMS": 1, "PERFORMANCE_HINT": "LATENCY"})
        self.request = self.compiled.create_infer_request()
        self._lock = threading.Lock()  # one infer request: one call at a time

    def inference_precision(self) -> str:
        """What OpenVINO runs the float parts in on this CPU (``bf16`` or ``f32``)."""
        return str(self.compiled.get_property("INFERENCE_PRECISION_HINT"))

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if x.device.type != "cpu":
            raise ValueError(f"encoder precision 'ov-int8' runs on the CPU (OpenVINO), not on {x.device}")
        a = x.detach().to(torch.float32).contiguous().numpy()
        outs = []
        with self._lock:
            for i in range(a.shape[0]):
                self.request.infer({0: a[i:i + 1]})
                outs.append(np.array(self.request.get_output_tensor(0).data, dtype=np.float32, copy=True))
        return torch.from_numpy(np.concatenate(outs) if len(outs) != 1 else outs[0])


_NETS: "weakref.WeakKeyDictionary[Any, tuple[tuple, OvNet]]" = weakref.WeakKeyDictionary()


def ov_net(enc: Any) -> OvNet:
    """The compiled model for ``enc`` (made on first use; remade when the weights or
    ``torch.get_num_threads()`` change)."""
    if enc.precision not in OV_PRECISIONS:
        raise ValueError(f"not an OpenVINO precision: {enc.precision!r}; known: {', '.join(OV_PRECISIONS)}")
    import_openvino(enc.precision)
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
    except ImportError:
        raise ImportError(f"encoder precision {enc.precision!r} quantises with onnxruntime and onnx: "
                          f"{INSTALL}, plus onnxruntime and onnx") from None
    return cached_net(enc, _NETS, "OpenVINO",
                      lambda rebuild, threads: OvNet(ov_graph_path(enc, rebuild=rebuild), threads))


def ov_tokens(enc: Any, x: torch.Tensor) -> torch.Tensor:
    """Every token ``(B, prefix + N_p, D)`` of the preprocessed input ``x`` through ``enc``'s compiled model."""
    return ov_net(enc)(x)


def graph_tokens(enc: Any, x: torch.Tensor) -> torch.Tensor:
    """Every token of ``x`` through ``enc``'s exported graph at its precision (one of ``GRAPH_PRECISIONS``):
    OpenVINO for ``ov-int8``, ONNX Runtime (``ort.ort_tokens``) for the ``ort-*`` ones. What the ViT encoders call."""
    return ov_tokens(enc, x) if enc.precision in OV_PRECISIONS else ort_tokens(enc, x)


__all__ = ["OvNet", "graph_tokens", "calibration_frames", "calibration_inputs", "import_openvino", "ov_digest", "ov_graph_path",
           "ov_net", "ov_tokens", "quantize_qdq", "weight_matmuls"]
