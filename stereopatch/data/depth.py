"""Depth sources: where the metric depth of an observation comes from (docs/simulator.md, depth sources).

All sources share one small protocol::

    depth = source.compute(obs_or_pair)    # (H, W) float32 metres, registered to the left image;
                                           # 0 marks an invalid pixel

- :class:`RenderedDepth` passes the simulator's rendered (or a sensor's) depth through;
- :class:`StereoSGBMDepth` runs OpenCV's semi-global matcher on a rectified left/right pair
  (3-way mode, 64 disparities, block 5) and converts ``depth = fx * baseline / disparity``;
- :class:`OnnxStereoDepth` runs an external stereo network the user supplies as an ONNX file (for
  example an exported FoundationStereo) with onnxruntime, behind the same protocol
  (docs/interop.md: the expected input/output layout and how to export a model);
- :class:`DepthSourceEnv` (``with_depth_source``) gives a live environment's observations the
  depth of one of these sources (``--depth-source`` of ``workbench rollout`` and ``serve``).

A *rectified* pair means: both images share ``K`` and orientation and the right camera sits at
``+baseline`` along the left camera's x axis, so a scene point at z-depth ``Z`` appears
``d = fx * baseline / Z`` pixels further left in the right image. The built-in simulator renders
exactly such a pair; real rigs must be rectified first (``cv2.stereoRectify``).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any, Protocol, Sequence, Union, runtime_checkable

import numpy as np

from stereopatch.core.types import CameraModel, Observation


def baseline_from_cameras(left: CameraModel, right: CameraModel) -> float:
    """Baseline (m) of a rectified pair: the right camera centre's offset along the left camera's x."""
    d = right.T_world_from_cam[:3, 3] - left.T_world_from_cam[:3, 3]
    return float(d @ left.T_world_from_cam[:3, 0])


@dataclass
class StereoPair:
    """A rectified stereo pair.

    left, right  (H, W, 3) uint8 (or (H, W) grey) images; left is the reference
    K            (3, 3) intrinsics shared by both images
    baseline     metres from the left to the right camera along camera x
    depth_range  optional (near, far) metres of the scene, used to pick the disparity search range
    """

    left: np.ndarray
    right: np.ndarray
    K: np.ndarray
    baseline: float
    depth_range: tuple[float, float] | None = None

    @classmethod
    def from_observation(cls, obs: Observation, baseline: float | None = None) -> "StereoPair":
        """The pair in an Observation: ``rgb``, ``rgb_right``, ``camera.K`` and the baseline
        (``baseline``, else ``extras['stereo_baseline']``, else the distance between ``camera`` and
        ``extras['camera_right']``), and ``extras['depth_range']`` when present."""
        if obs.rgb_right is None:
            raise ValueError("stereo depth needs Observation.rgb_right (this observation has no right image)")
        if obs.camera is None:
            raise ValueError("stereo depth needs a calibrated Observation.camera (K)")
        b = baseline if baseline is not None else obs.extras.get("stereo_baseline")
        if b is None and isinstance(obs.extras.get("camera_right"), CameraModel):
            b = baseline_from_cameras(obs.camera, obs.extras["camera_right"])
        if b is None or not float(b) > 0:
            raise ValueError("stereo depth needs the stereo baseline (metres): pass baseline=, or set "
                             "Observation.extras['stereo_baseline'] or extras['camera_right']")
        rng = obs.extras.get("depth_range")
        return cls(left=obs.rgb, right=obs.rgb_right, K=obs.camera.K, baseline=float(b),
                   depth_range=None if rng is None else (float(rng[0]), float(rng[1])))

    def validate(self) -> "StereoPair":
        if self.left.shape != self.right.shape:
            raise ValueError(f"StereoPair: left {self.left.shape} and right {self.right.shape} differ in shape")
        if self.left.ndim not in (2, 3):
            raise ValueError(f"StereoPair: images must be (H, W[, 3]), got {self.left.shape}")
        if not self.baseline > 0:
            raise ValueError(f"StereoPair: baseline must be > 0 m, got {self.baseline}")
        return self


PairLike = Union[Observation, StereoPair]


@runtime_checkable
class DepthSource(Protocol):
    """``compute(obs_or_pair) -> (H, W) float32`` metres registered to the left image, 0 = invalid."""

    name: str

    def compute(self, obs_or_pair: Any) -> np.ndarray: ...


def _as_pair(x: PairLike) -> StereoPair:
    if isinstance(x, StereoPair):
        return x.validate()
    if isinstance(x, Observation):
        return StereoPair.from_observation(x).validate()
    raise TypeError(f"expected an Observation or a StereoPair, got {type(x).__name__}")


def disparity_to_depth(disparity: np.ndarray, fx: float, baseline: float, min_disparity: float = 0.0) -> np.ndarray:
    """``fx * baseline / disparity`` (metres, float32); pixels with disparity <= ``min_disparity``
    or non-finite give 0 (invalid)."""
    d = np.asarray(disparity, dtype=np.float32)
    ok = np.isfinite(d) & (d > max(min_disparity, 0.0))
    out = np.zeros(d.shape, dtype=np.float32)
    out[ok] = np.float32(fx * baseline) / d[ok]
    return out


class RenderedDepth:
    """Rendered / sensor depth, passed through (non-finite and negative values become 0)."""

    name = "rendered"

    def compute(self, obs_or_pair: Any) -> np.ndarray:
        if not isinstance(obs_or_pair, Observation):
            raise TypeError("RenderedDepth needs an Observation with a depth map (a bare stereo pair has none)")
        d = np.asarray(obs_or_pair.depth, dtype=np.float32)
        with np.errstate(invalid="ignore"):
            bad = ~np.isfinite(d) | (d < 0)
        return np.where(bad, np.float32(0), d) if bad.any() else d


class StereoSGBMDepth:
    """OpenCV StereoSGBM on a rectified pair (3-way mode by default).

    Args:
        num_disparities: size of the disparity search range (multiple of 16).
        block_size: matching block size (odd).
        min_disparity: start of the search range in pixels; ``None`` picks it from the pair's
            ``depth_range`` (far plane; a wide baseline then still fits 64 disparities), else 0.
        mode: ``"3way"``, ``"sgbm"`` or ``"hh"``.
        pad: pad both images on the left so that the matcher also returns the left image's first
            columns (OpenCV leaves ``num_disparities`` columns invalid otherwise; what the right
            camera physically cannot see stays invalid).
        uniqueness, speckle_window, speckle_range, disp12_max_diff: OpenCV's post-filters.
    """

    name = "sgbm"

    def __init__(self, num_disparities: int = 64, block_size: int = 5, min_disparity: int | None = None,
                 mode: str = "3way", pad: bool = True, uniqueness: int = 10, speckle_window: int = 100,
                 speckle_range: int = 2, disp12_max_diff: int = 1) -> None:
        import cv2

        if num_disparities <= 0 or num_disparities % 16:
            raise ValueError(f"num_disparities must be a positive multiple of 16, got {num_disparities}")
        if block_size < 1 or block_size % 2 == 0:
            raise ValueError(f"block_size must be odd and >= 1, got {block_size}")
        modes = {"3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY, "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
                 "hh": cv2.STEREO_SGBM_MODE_HH}
        if mode not in modes:
            raise ValueError(f"mode must be one of {sorted(modes)}, got {mode!r}")
        self.num_disparities = int(num_disparities)
        self.block_size = int(block_size)
        self.min_disparity = min_disparity
        self.mode = mode
        self.pad = bool(pad)
        self._cv2 = cv2
        self._params = dict(blockSize=self.block_size, P1=8 * self.block_size ** 2, P2=32 * self.block_size ** 2,
                            disp12MaxDiff=int(disp12_max_diff), uniquenessRatio=int(uniqueness),
                            speckleWindowSize=int(speckle_window), speckleRange=int(speckle_range),
                            mode=modes[mode])
        self._matcher: Any = None

    def pick_min_disparity(self, pair: StereoPair) -> int:
        """The search range start for ``pair``: a few pixels below the far plane's disparity."""
        if self.min_disparity is not None:
            return int(self.min_disparity)
        if pair.depth_range is None or not pair.depth_range[1] > 0:
            return 0
        fx = float(pair.K[0, 0])
        return max(0, int(math.floor(fx * pair.baseline / pair.depth_range[1])) - 4)

    def disparity(self, pair: StereoPair) -> tuple[np.ndarray, int]:
        """Disparity ``(H, W) float32`` pixels (``min_disparity - 1`` where invalid) and the
        ``min_disparity`` used.

        A search range starting at ``m`` is the same as matching ``left[:, m:]`` against
        ``right[:, :W - m]`` over ``[0, num_disparities)``: we crop instead of setting OpenCV's
        ``minDisparity``, so the ``m`` always-invalid left columns cost nothing, and (with ``pad``)
        pad the left by ``num_disparities`` so OpenCV's invalid border falls in the padding.
        """
        cv2 = self._cv2
        mind = self.pick_min_disparity(pair)
        if self._matcher is None:
            self._matcher = cv2.StereoSGBM_create(minDisparity=0, numDisparities=self.num_disparities,
                                                  **self._params)
        left, right = pair.left, pair.right
        if left.ndim == 3:
            left = cv2.cvtColor(np.ascontiguousarray(left), cv2.COLOR_RGB2GRAY)
            right = cv2.cvtColor(np.ascontiguousarray(right), cv2.COLOR_RGB2GRAY)
        H, W = left.shape
        out = np.full((H, W), np.float32(mind - 1), dtype=np.float32)
        if mind >= W:
            return out, mind
        left_c = np.ascontiguousarray(left[:, mind:])
        right_c = np.ascontiguousarray(right[:, :W - mind])
        p = self.num_disparities if self.pad else 0
        if p:
            left_c = cv2.copyMakeBorder(left_c, 0, 0, p, 0, cv2.BORDER_REPLICATE)
            right_c = cv2.copyMakeBorder(right_c, 0, 0, p, 0, cv2.BORDER_REPLICATE)
        raw = self._matcher.compute(left_c, right_c)  # (H, W - mind + p) int16, 16 x disparity
        d = raw[:, p:].astype(np.float32) / 16.0
        ok = d > -0.5
        if p:
            # a match inside the padding: the right camera does not see that point
            ok &= d <= np.arange(W - mind, dtype=np.float32)[None, :]
        out[:, mind:] = np.where(ok, d + mind, np.float32(mind - 1))
        return out, mind

    def compute(self, obs_or_pair: PairLike) -> np.ndarray:
        pair = _as_pair(obs_or_pair)
        disp, mind = self.disparity(pair)
        return disparity_to_depth(disp, float(pair.K[0, 0]), pair.baseline, min_disparity=max(mind - 0.5, 0.0))


class OnnxStereoDepth:
    """Adapter for an external stereo network exported to ONNX (e.g. FoundationStereo), run with
    onnxruntime on the CPU (or any onnxruntime execution provider).

    The adapter interface the ONNX model must follow:

    - two image inputs, ``left`` and ``right`` (the model's first two inputs unless
      ``input_names`` says otherwise), ``float32`` of shape ``(1, 3, h, w)`` (NCHW, RGB); pixel values
      are ``(rgb - mean) / std`` with ``mean``/``std`` in the 0-255 range (defaults 0 and 1: raw
      0-255 values); ``(h, w) = input_size`` when the network needs a fixed size (the pair is resized
      and the disparity scaled back by ``W / w``), else the pair's own size;
    - one output (the first, or ``output_name``): ``output="disparity"`` (default) a left-referenced
      disparity in pixels of the network input, shape ``(1, 1, h, w)``, ``(1, h, w)`` or ``(h, w)``;
      or ``output="depth"``: metric z-depth in metres of the same shape.

    Depth is ``fx * baseline / disparity`` at the pair's resolution; non-positive disparity is 0.

    Args:
        path: the ``.onnx`` file.
        input_size: ``(h, w)`` the network expects, or None to feed the pair's own size.
        session: an already-built inference session (anything with ``get_inputs()``,
            ``get_outputs()`` and ``run(names, feeds)``, as onnxruntime's); skips loading ``path``.
        providers: onnxruntime execution providers (default: CPU).
        threads: onnxruntime intra-op threads (default: onnxruntime's choice, all cores).
    """

    name = "onnx"

    def __init__(self, path: str | os.PathLike | None = None, *, input_size: tuple[int, int] | None = None,
                 input_names: Sequence[str] | None = None, output_name: str | None = None,
                 output: str = "disparity", mean: Sequence[float] = (0.0, 0.0, 0.0),
                 std: Sequence[float] = (1.0, 1.0, 1.0), session: Any = None,
                 providers: Sequence[str] = ("CPUExecutionProvider",), threads: int | None = None) -> None:
        if output not in ("disparity", "depth"):
            raise ValueError(f"output must be 'disparity' or 'depth', got {output!r}")
        self.output = output
        self.input_size = None if input_size is None else (int(input_size[0]), int(input_size[1]))
        self.mean = np.asarray(mean, dtype=np.float32).reshape(1, 3, 1, 1)
        self.std = np.asarray(std, dtype=np.float32).reshape(1, 3, 1, 1)
        if session is None:
            session = self._load(path, providers, threads)
        self.session = session
        inputs = [i.name for i in session.get_inputs()]
        self.input_names = list(input_names) if input_names is not None else inputs[:2]
        if len(self.input_names) != 2:
            raise ValueError(f"the stereo network must take two image inputs (left, right); it has {inputs}")
        self.output_name = output_name or session.get_outputs()[0].name

    @staticmethod
    def _load(path: str | os.PathLike | None, providers: Sequence[str], threads: int | None = None) -> Any:
        if path is None:
            raise ValueError("OnnxStereoDepth: give the path of the stereo network's .onnx file")
        if not os.path.isfile(path):
            raise FileNotFoundError(
                f"stereo network file {os.fspath(path)!r} not found: export your stereo model (e.g. "
                "FoundationStereo) to ONNX with inputs left/right (1,3,H,W) and a disparity output, "
                "and pass its path")
        try:
            import onnxruntime as ort
        except ImportError:
            raise ImportError("OnnxStereoDepth needs onnxruntime, which is not installed: "
                              "pip install onnxruntime (or onnxruntime-gpu)") from None
        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = int(threads)
        try:
            return ort.InferenceSession(os.fspath(path), sess_options=opts, providers=list(providers))
        except Exception as e:  # onnxruntime's own errors: not a model, wrong opset, ...
            raise ValueError(f"onnxruntime cannot load {os.fspath(path)!r}: {e}") from None

    def _prep(self, img: np.ndarray) -> np.ndarray:
        import cv2

        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        if self.input_size is not None and img.shape[:2] != self.input_size:
            img = cv2.resize(img, (self.input_size[1], self.input_size[0]), interpolation=cv2.INTER_AREA)
        x = img.astype(np.float32).transpose(2, 0, 1)[None]  # (1, 3, h, w)
        return np.ascontiguousarray((x - self.mean) / self.std)

    def compute(self, obs_or_pair: PairLike) -> np.ndarray:
        import cv2

        pair = _as_pair(obs_or_pair)
        H, W = pair.left.shape[:2]
        feeds = {self.input_names[0]: self._prep(pair.left), self.input_names[1]: self._prep(pair.right)}
        out = np.asarray(self.session.run([self.output_name], feeds)[0], dtype=np.float32)
        out = np.squeeze(out)
        if out.ndim != 2:
            raise ValueError(f"stereo network output must squeeze to (h, w), got shape {out.shape}")
        h, w = out.shape
        if (h, w) != (H, W):
            out = cv2.resize(out, (W, H), interpolation=cv2.INTER_NEAREST)
            if self.output == "disparity":
                out = out * np.float32(W / w)
        if self.output == "depth":
            with np.errstate(invalid="ignore"):
                return np.where(np.isfinite(out) & (out > 0), out, np.float32(0)).astype(np.float32)
        return disparity_to_depth(out, float(pair.K[0, 0]), pair.baseline)


class DepthSourceEnv:
    """An environment whose observations carry the depth of ``source`` (e.g. a stereo network run
    on the observation's left/right pair) instead of the environment's own; everything else
    (``spec``, ``info``, ``hold``, ``close``, ...) is the wrapped environment's.

    ``reset(...)`` and ``step(action)`` return what the environment returns, with each
    :class:`Observation`'s ``depth`` replaced and ``extras["depth_source"]`` naming the source."""

    def __init__(self, env: Any, source: DepthSource) -> None:
        self.env = env
        self.depth_source = source

    def _apply(self, obs: Any) -> Any:
        if isinstance(obs, Observation):
            import dataclasses

            return dataclasses.replace(obs, depth=self.depth_source.compute(obs),
                                       extras={**obs.extras, "depth_source": self.depth_source.name})
        if isinstance(obs, tuple) and obs and isinstance(obs[0], Observation):
            return (self._apply(obs[0]),) + obs[1:]
        return obs

    def reset(self, *args: Any, **kw: Any) -> Any:
        return self._apply(self.env.reset(*args, **kw))

    def step(self, action: Any) -> Any:
        return self._apply(self.env.step(action))

    def __getattr__(self, name: str) -> Any:
        if name in ("env", "depth_source"):  # not set yet (e.g. during unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.env, name)

    def __enter__(self) -> "DepthSourceEnv":
        return self

    def __exit__(self, *exc: object) -> None:
        self.env.close()


def with_depth_source(env: Any, spec: str | None, **kw: Any) -> Any:
    """``env`` itself for ``None`` / ``"rendered"``; otherwise a :class:`DepthSourceEnv` with
    ``make_depth_source(spec, **kw)`` (``sgbm``, ``onnx:PATH``)."""
    if spec is None or spec == "rendered":
        return env
    return DepthSourceEnv(env, make_depth_source(spec, **kw))


DEPTH_SOURCES = ("rendered", "sgbm", "onnx")


def make_depth_source(name: str, **kw: Any) -> DepthSource:
    """``rendered``, ``sgbm`` or ``onnx`` (pass ``path=...``); ``onnx:PATH`` is accepted too."""
    if name.startswith("onnx:"):
        kw.setdefault("path", name[5:])
        name = "onnx"
    if name == "rendered":
        return RenderedDepth()
    if name == "sgbm":
        return StereoSGBMDepth(**kw)
    if name == "onnx":
        return OnnxStereoDepth(**kw)
    raise KeyError(f"unknown depth source {name!r}; known: {', '.join(DEPTH_SOURCES)}")
