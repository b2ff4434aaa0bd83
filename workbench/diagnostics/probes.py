"""Counterfactual probes: controlled edits of a policy's inputs, measured on its action (docs/diagnostics.md).

**Depth edit (metric sensitivity).** A region of patch cells (a box ``R0..R1 x C0..C1``, inclusive)
covers the pixels of its cells (cell ``(r, c)`` covers pixel rows ``[r H / H_p, (r + 1) H / H_p)``,
edges rounded, and likewise columns). For each edit ``h`` (mm) the frame's metric depth gets ``+h``
on the region's valid pixels (invalid pixels stay invalid; RGB, wrist view and state are the
frame's own), and the readout ``y(h)`` of the predicted chunk is taken:

- ``grasp_z`` (default): the predicted grasp height in mm, the z of the first chunk action whose
  gripper command reaches the closing threshold (midpoint of the gripper's range, 0.5 for a 0..1
  command); when an edited chunk never closes, the z at the step where the unedited chunk closes;
- ``z_mean``: the mean z over the first ``k`` chunk actions (mm), used when no probed frame's
  unedited chunk closes at all;
- per action dimension: the mean of that dimension over the first ``k`` chunk actions (robot units;
  x, y, z in mm), reported for every dimension next to the main readout.

Per frame, the slope is the least-squares slope of ``y`` on ``h`` (mm of action per mm of depth);
the reported ``slope`` is the mean of the per-frame slopes (equal to the pooled least-squares slope
with one intercept per frame, since every frame has the same ``h`` grid), with a seeded percentile
bootstrap 95% interval over frames. The same edit on a *control* region (same size, as far from the
target as the grid allows) gives ``control_slope``. A camera looking straight down sees a surface
``h`` mm farther as ``h`` mm lower: a policy that reads metric height has ``slope`` near the
geometric value ``dz_world / d depth`` at the region's centre (``geometric_slope``, -1 for a top
view) and ``control_slope`` near 0.

**Deletion curves (attention faithfulness).** For a query patch ``q`` and fusion block ``b`` the
depth cells are ranked by that block's attention from ``q`` (mean over heads), by action-response
saliency, and in ``n_random`` seeded random orders. Deleting the first ``k`` cells of a ranking
replaces their pixels with a neutral fill (depth: the frame's table plane, taken as its median valid
depth, or a donor frame's pixels; RGB: the frame's mean colour, or a donor frame's pixels). The
curve is ``delta(k) = RMS(A(deleted k) - A(frame))`` over the first ``k_actions`` actions and all
action dimensions (normalised units, as the swaps), for ``k = 1..K``; a random curve is the mean of
its orders' curves, and every curve is averaged over frames. ``auc_X = (1/K) sum_k delta_X(k)``
(the area under the step curve per deleted cell). Attention is faithful when ``auc_attention`` is
well above ``auc_random``. The RGB deletion uses the same rankings on the RGB image.

Both probes run as one batched pass over all (frame, edit) variants (``stereopatch_paths.PolicyPredictor.swaps``:
each distinct RGB image, depth map and wrist view is encoded once, the RGB-only fusion work runs
once per frame); ``loop=True`` is the per-variant reference (one batch-1 prediction each). Noise:
one sampler draw per frame, shared by all its variants (common random numbers).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from stereopatch.core.geometry import project, valid_depth
from stereopatch.core.types import Observation

from .swaps import PredictFn, rms

DEFAULT_H_MM = (-30.0, -20.0, -10.0, 0.0, 10.0, 20.0, 30.0)


# ----------------------------------------------------------------------------------------------
# regions of patch cells


@dataclass(frozen=True)
class CellBox:
    """Cells ``r0..r1`` x ``c0..c1`` of the patch grid, both ends inclusive."""

    r0: int
    c0: int
    r1: int
    c1: int

    @property
    def shape(self) -> tuple[int, int]:
        return self.r1 - self.r0 + 1, self.c1 - self.c0 + 1

    @property
    def center(self) -> tuple[float, float]:
        return (self.r0 + self.r1) / 2.0, (self.c0 + self.c1) / 2.0

    def cells(self, grid: tuple[int, int]) -> np.ndarray:
        """Flat (row-major) indices of the box's cells."""
        rows, cols = np.mgrid[self.r0:self.r1 + 1, self.c0:self.c1 + 1]
        return (rows * grid[1] + cols).ravel()

    def to_dict(self) -> dict[str, Any]:
        return {"r0": self.r0, "c0": self.c0, "r1": self.r1, "c1": self.c1, "cells": self.shape[0] * self.shape[1]}

    def text(self) -> str:
        return f"{self.r0},{self.c0},{self.r1},{self.c1}"


def check_box(box: CellBox, grid: tuple[int, int]) -> CellBox:
    """``box`` if it lies on the grid with ``r0 <= r1`` and ``c0 <= c1``, else ValueError naming the grid."""
    H_p, W_p = grid
    if not (box.r0 <= box.r1 and box.c0 <= box.c1):
        raise ValueError(f"region {box.text()} is empty: need R0 <= R1 and C0 <= C1")
    if not (0 <= box.r0 and box.r1 < H_p and 0 <= box.c0 and box.c1 < W_p):
        raise ValueError(f"region {box.text()} is outside the {H_p}x{W_p} patch grid "
                         f"(rows 0..{H_p - 1}, cols 0..{W_p - 1})")
    return box


def parse_region(text: str, grid: tuple[int, int]) -> CellBox:
    """``"R0,C0,R1,C1"`` (inclusive patch cells) -> a checked :class:`CellBox`."""
    parts = [p for p in re.split(r"[,\s]+", str(text).strip()) if p]
    if len(parts) != 4 or not all(re.fullmatch(r"-?\d+", p) for p in parts):
        raise ValueError(f"region {text!r} must be 'auto' or four integers R0,C0,R1,C1 (patch cells, inclusive)")
    return check_box(CellBox(*(int(p) for p in parts)), grid)


def _edges(n: int, parts: int) -> np.ndarray:
    return np.round(np.linspace(0, n, parts + 1)).astype(int)


def cells_pixel_mask(cells: Sequence[int] | np.ndarray, grid: tuple[int, int], image_hw: tuple[int, int]) -> np.ndarray:
    """Boolean ``(H, W)`` mask of the pixels covered by the flat cell indices ``cells``."""
    H, W = image_hw
    H_p, W_p = grid
    on = np.zeros(H_p * W_p, bool)
    on[np.asarray(cells, dtype=np.int64)] = True
    on = on.reshape(H_p, W_p)
    rows = np.repeat(np.arange(H_p), np.diff(_edges(H, H_p)))
    cols = np.repeat(np.arange(W_p), np.diff(_edges(W, W_p)))
    return on[rows[:, None], cols[None, :]]


def box_pixel_mask(box: CellBox, grid: tuple[int, int], image_hw: tuple[int, int]) -> np.ndarray:
    return cells_pixel_mask(box.cells(grid), grid, image_hw)


def control_box(box: CellBox, grid: tuple[int, int]) -> CellBox:
    """A box of the same size whose centre is as far from ``box``'s centre as the grid allows (ties:
    the first in row-major order), so it shares no cell with ``box`` whenever the grid has room."""
    H_p, W_p = grid
    h, w = box.shape
    cr, cc = box.center
    best, best_d = box, -1.0
    for r0 in range(0, H_p - h + 1):
        for c0 in range(0, W_p - w + 1):
            d = (r0 + (h - 1) / 2 - cr) ** 2 + (c0 + (w - 1) / 2 - cc) ** 2
            if d > best_d + 1e-9:
                best, best_d = CellBox(r0, c0, r0 + h - 1, c0 + w - 1), d
    return best


def box_around_pixels(uv: np.ndarray, grid: tuple[int, int], image_hw: tuple[int, int]) -> CellBox:
    """The smallest cell box holding the cells of all pixels ``uv (n, 2)`` (clipped to the image)."""
    H, W = image_hw
    H_p, W_p = grid
    u = np.clip(uv[:, 0], -0.5, W - 0.5 - 1e-6)
    v = np.clip(uv[:, 1], -0.5, H - 0.5 - 1e-6)
    cols = np.clip(np.floor((u + 0.5) * W_p / W).astype(int), 0, W_p - 1)
    rows = np.clip(np.floor((v + 0.5) * H_p / H).astype(int), 0, H_p - 1)
    return CellBox(int(rows.min()), int(cols.min()), int(rows.max()), int(cols.max()))


# ----------------------------------------------------------------------------------------------
# the target an episode records


def _replay_target(manifest: dict[str, Any]) -> np.ndarray | None:
    """World corners ``(4, 3)`` of the target's top face for an episode of the built-in simulator
    (its recorded reset seed and options replayed without rendering): the stack's top block on
    ``stack_extract``, the object on ``pick_place``; None when the episode is not one."""
    src = manifest.get("source") or {}
    task = str(manifest.get("task", ""))
    if src.get("seed") is None or "simulator" not in src or task not in ("stack_extract", "pick_place"):
        return None
    try:
        from stereopatch.envs import make_env

        env = make_env(task, render=False)
        try:
            env.reset(int(src["seed"]), options=dict(src.get("options") or {}))
            st = env.task_state()
        finally:
            env.close()
    except Exception:  # noqa: BLE001 - no simulator here, or a foreign recording: other sources follow
        return None
    if task == "stack_extract":
        c, half = np.asarray(st["top_pos"], np.float64), np.asarray(st["block_half"], np.float64)
    else:
        c = np.asarray(st["object_pos"], np.float64)
        half = np.full(3, float(st["object_half"]))
    sx, sy = np.meshgrid([-1.0, 1.0], [-1.0, 1.0])
    return np.stack([c[0] + sx.ravel() * half[0], c[1] + sy.ravel() * half[1], np.full(4, c[2] + half[2])], -1)


def _grasp_point(ep: Any) -> np.ndarray | None:
    """World xyz of the gripper where the recording first closes it (state x, y, z), or None."""
    from .pairing import approach_end

    m = getattr(ep, "manifest", {}) or {}
    names = [str(n).lower() for n in (m.get("state_names") or [])]
    if not all(k in names for k in ("x", "y", "z")) or "state" not in getattr(ep, "keys", []):
        return None
    end = approach_end(ep)
    if end >= len(ep) - 1:
        return None
    s = np.asarray(ep.array("state"), np.float64)[end]
    return s[[names.index("x"), names.index("y"), names.index("z")]]


@dataclass
class Target:
    """The probed region of an episode and where it came from (``replay``, ``grasp``, ``depth``, ``given``)."""

    box: CellBox
    source: str

    def to_dict(self) -> dict[str, Any]:
        return {**self.box.to_dict(), "source": self.source}


def target_region(ep: Any, obs: Observation, grid: tuple[int, int], *, half_m: float = 0.02) -> Target:
    """The target the episode records, as a box of cells, looked up in this order:

    1. ``replay``: a built-in-simulator episode reset again from its recorded seed: the projected
       top face of the stack's top block (``stack_extract``) or of the object (``pick_place``);
    2. ``grasp``: the gripper position where the recording first closes the gripper, with a
       ``half_m`` square around it, projected (calibrated episodes);
    3. ``depth``: the cells holding the pixels of ``obs`` within 5 mm of its nearest surface (the
       0.5th percentile of the valid depth): the top of whatever stands highest.
    """
    H, W = obs.depth.shape
    m = getattr(ep, "manifest", {}) or {}
    cam = obs.camera
    if cam is not None:
        pts = _replay_target(m)
        source = "replay"
        if pts is None:
            g = _grasp_point(ep)
            if g is not None:
                sx, sy = np.meshgrid([-half_m, half_m], [-half_m, half_m])
                pts = np.stack([g[0] + sx.ravel(), g[1] + sy.ravel(), np.full(4, g[2])], -1)
                source = "grasp"
        if pts is not None:
            uv, z = project(pts, cam)
            inside = (z > 0) & np.all(np.isfinite(uv), -1)
            if inside.all():
                ctr = uv.mean(0)
                if -0.5 <= ctr[0] <= W - 0.5 and -0.5 <= ctr[1] <= H - 0.5:
                    return Target(box_around_pixels(uv, grid, (H, W)), source)
    d = np.asarray(obs.depth, np.float64)
    ok = valid_depth(d)
    if not ok.any():
        raise ValueError("no valid depth in the frame: cannot find a target region; give one as R0,C0,R1,C1")
    near = float(np.percentile(d[ok], 0.5))
    v, u = np.nonzero(ok & (d <= near + 0.005))
    return Target(box_around_pixels(np.stack([u, v], -1).astype(np.float64), grid, (H, W)), "depth")


def geometric_slope(obs: Observation, box: CellBox, grid: tuple[int, int]) -> float | None:
    """``dz_world / d depth`` at the box's centre pixel: the grasp-height slope of a policy that
    reads metric height exactly (-1 for a camera looking straight down); None if uncalibrated."""
    cam = obs.camera
    if cam is None:
        return None
    H, W = obs.depth.shape
    r, c = box.center
    u = (c + 0.5) * W / grid[1] - 0.5
    v = (r + 0.5) * H / grid[0] - 0.5
    K = np.asarray(cam.K, np.float64)
    ray = np.linalg.solve(K, np.array([u, v, 1.0]))  # camera-frame point at unit z-depth
    return float((np.asarray(cam.T_world_from_cam, np.float64)[:3, :3] @ ray)[2])


# ----------------------------------------------------------------------------------------------
# edits


def edit_depth(depth: np.ndarray, mask: np.ndarray, h_m: float) -> np.ndarray:
    """A copy of ``depth`` with ``h_m`` metres added to the valid pixels under ``mask``."""
    d = np.array(depth, dtype=np.float32, copy=True)
    sel = mask & valid_depth(d)
    d[sel] += np.float32(h_m)
    return d


def table_depth(depth: np.ndarray) -> float:
    """The neutral depth of a frame: its median valid depth (the table plane in a top view)."""
    d = np.asarray(depth)
    ok = valid_depth(d)
    if not ok.any():
        raise ValueError("the frame has no valid depth: no table plane to fill with")
    return float(np.median(d[ok]))


def mean_colour(rgb: np.ndarray) -> np.ndarray:
    """The frame's mean colour ``(3,)`` uint8 (rounded)."""
    return np.round(np.asarray(rgb, np.float64).reshape(-1, 3).mean(0)).astype(np.uint8)


# ----------------------------------------------------------------------------------------------
# batched evaluation of variants


@dataclass
class Variant:
    """A frame with edited inputs: the RGB image of ``rgb``, the depth of ``depth``, the rest of
    ``base`` (Observations; unedited modalities are the base's own arrays, shared by identity)."""

    rgb: Observation
    depth: Observation
    base: Observation
    frame: int  # index of the base frame (noise row)
    rgb_parent: np.ndarray | None = None  # the RGB image this variant's was edited from (feature reuse)
    depth_parent: np.ndarray | None = None  # the depth map this variant's was edited from

    def observation(self) -> Observation:
        b = self.base
        if self.rgb is b and self.depth is b:
            return b
        return b.replace(rgb=self.rgb.rgb, depth=self.depth.depth)


def evaluate_variants(predict: PredictFn, variants: Sequence[Variant], noise: np.ndarray | None = None, *,
                      loop: bool = False, max_batch: int = 96) -> tuple[np.ndarray, np.ndarray]:
    """``(normalised (V, chunk, A), raw (V, chunk, A))`` of every variant; ``noise (n_frames, ...)``
    indexed by ``Variant.frame``. Batched through ``predict.swaps`` when the predictor has it (and
    the policy keeps RGB and depth features apart), else batched ``predict`` calls; ``loop`` makes one
    batch-1 ``predict`` call per variant (the reference)."""
    if not variants:
        raise ValueError("no variants to evaluate")
    nz = None if noise is None else np.asarray(noise)[np.asarray([v.frame for v in variants])]
    if loop:
        parts = [predict([v.observation()], None if nz is None else nz[i:i + 1]) for i, v in enumerate(variants)]
        return np.concatenate([np.asarray(p[0]) for p in parts]), np.concatenate([np.asarray(p[1]) for p in parts])
    split = getattr(predict, "swaps", None)
    if split is not None and getattr(predict, "can_split_features", True):
        parents = {}
        for v in variants:
            if v.rgb_parent is not None and v.rgb.rgb is not v.rgb_parent:
                parents[id(v.rgb.rgb)] = v.rgb_parent
            if v.depth_parent is not None and v.depth.depth is not v.depth_parent:
                parents[id(v.depth.depth)] = v.depth_parent
        import inspect

        takes = "parents" in inspect.signature(split).parameters  # a predictor that reuses parents' features
        a_n, a_r = split([(v.rgb, v.depth, v.base) for v in variants], nz, max_batch=max_batch,
                         **({"parents": parents} if parents and takes else {}))
        return np.asarray(a_n), np.asarray(a_r)
    obs = [v.observation() for v in variants]
    parts = [predict(obs[s:s + max_batch], None if nz is None else nz[s:s + max_batch])
             for s in range(0, len(obs), max_batch)]
    return np.concatenate([np.asarray(p[0]) for p in parts]), np.concatenate([np.asarray(p[1]) for p in parts])


# ----------------------------------------------------------------------------------------------
# depth edit


@dataclass
class ActionDims:
    """Which action dimensions the readouts use: ``z`` (metres), ``gripper`` and its closing threshold."""

    names: list[str]
    z: int | None
    gripper: int | None
    threshold: float = 0.5
    position: list[int] = field(default_factory=list)  # dims in metres (reported in mm)

    @classmethod
    def from_names(cls, names: Sequence[str] | None, action_dim: int, gripper_range: tuple[float, float] | None = None
                   ) -> "ActionDims":
        given = [str(n) for n in (names or [])]
        if len(given) != action_dim:
            given = [f"a{i}" for i in range(action_dim)]
        low = [n.lower() for n in given]
        z = low.index("z") if "z" in low else None
        g = next((i for i, n in enumerate(low) if "grip" in n), None)
        pos = [low.index(k) for k in ("x", "y", "z") if k in low]
        thr = 0.5 if gripper_range is None else 0.5 * (float(gripper_range[0]) + float(gripper_range[1]))
        return cls(names=given, z=z, gripper=g, threshold=thr, position=pos)


def closing_index(chunk: np.ndarray, dims: ActionDims) -> int | None:
    """First step of ``chunk (H, A)`` whose gripper command reaches the closing threshold, or None."""
    if dims.gripper is None:
        return None
    hit = np.nonzero(np.asarray(chunk)[:, dims.gripper] >= dims.threshold)[0]
    return int(hit[0]) if hit.size else None


def grasp_height_mm(chunk: np.ndarray, dims: ActionDims, fallback: int) -> float:
    """z (mm) of the first closing step of ``chunk (H, A)``; the z at step ``fallback`` if it never closes."""
    i = closing_index(chunk, dims)
    return 1e3 * float(np.asarray(chunk)[fallback if i is None else i, dims.z])


def ls_slope(h: np.ndarray, y: np.ndarray) -> float:
    """Least-squares slope of ``y`` on ``h``."""
    h = np.asarray(h, np.float64)
    y = np.asarray(y, np.float64)
    hc = h - h.mean()
    den = float((hc * hc).sum())
    if den == 0:
        raise ValueError("the slope needs at least two different h values")
    return float((hc * (y - y.mean())).sum() / den)


def bootstrap_mean_ci(values: np.ndarray, *, n_boot: int = 2000, seed: int = 0) -> tuple[float, float]:
    """Seeded percentile-bootstrap 95% interval of the mean of ``values`` (resampled with replacement)."""
    x = np.asarray(values, np.float64)
    if x.size == 0:
        return (math.nan, math.nan)
    rng = np.random.default_rng(seed)
    boots = x[rng.integers(0, x.size, size=(int(n_boot), x.size))].mean(1)
    return float(np.percentile(boots, 2.5)), float(np.percentile(boots, 97.5))


def _f(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


@dataclass
class DepthEditResult:
    """Readouts ``(F, len(h_mm))`` on the target and control regions, per-frame slopes and summaries."""

    h_mm: list[float]
    readout: str  # grasp_z | z_mean
    y: np.ndarray  # (F, n_h) target readout (mm)
    y_control: np.ndarray  # (F, n_h)
    dims: np.ndarray  # (F, n_h, A) mean of the first k actions, robot units (position dims in mm)
    dims_control: np.ndarray
    frame_slopes: np.ndarray  # (F,)
    frame_control_slopes: np.ndarray
    slope: float
    slope_ci95: tuple[float, float]
    control_slope: float
    control_slope_ci95: tuple[float, float]
    dim_slopes: dict[str, float]
    control_dim_slopes: dict[str, float]
    k: int
    n_boot: int
    seed: int
    frames: list[dict[str, Any]] = field(default_factory=list)
    geometric_slope: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"h_mm": self.h_mm, "readout": self.readout, "slope": _f(self.slope),
                "slope_ci95": [_f(x) for x in self.slope_ci95], "control_slope": _f(self.control_slope),
                "control_slope_ci95": [_f(x) for x in self.control_slope_ci95],
                "geometric_slope": _f(self.geometric_slope),
                "dim_slopes": {k: _f(v) for k, v in self.dim_slopes.items()},
                "control_dim_slopes": {k: _f(v) for k, v in self.control_dim_slopes.items()},
                "k": self.k, "n_boot": self.n_boot, "seed": self.seed,
                "frames": [{**fr, "slope": _f(float(s)), "control_slope": _f(float(c)),
                            "y": [_f(float(v)) for v in y], "y_control": [_f(float(v)) for v in yc]}
                           for fr, s, c, y, yc in zip(self.frames, self.frame_slopes, self.frame_control_slopes,
                                                      self.y, self.y_control)],
                "y_mean": [_f(float(v)) for v in self.y.mean(0)],
                "y_control_mean": [_f(float(v)) for v in self.y_control.mean(0)]}


def depth_edit(predict: PredictFn, frames: Sequence[Observation], masks: Sequence[np.ndarray],
               control_masks: Sequence[np.ndarray], dims: ActionDims, *, h_mm: Sequence[float] = DEFAULT_H_MM,
               readout: str = "auto", k: int = 10, noise: np.ndarray | None = None, n_boot: int = 2000,
               seed: int = 0, loop: bool = False, max_batch: int = 96,
               frame_refs: Sequence[dict[str, Any]] | None = None) -> DepthEditResult:
    """The depth-edit probe over ``frames`` (module docstring): one batched pass over every
    (frame, region, h) variant; ``h = 0`` is the unedited frame, evaluated once per frame.

    ``masks[i]`` / ``control_masks[i]``: the pixel masks of frame i's target and control regions;
    ``readout``: ``grasp_z``, ``z_mean`` or ``auto`` (``grasp_z`` when every frame's unedited chunk
    closes, else ``z_mean``); ``noise (len(frames), ...)``: one sampler draw per frame.
    """
    h = [float(x) for x in h_mm]
    if len(set(h)) < 2:
        raise ValueError(f"h_mm needs at least two different values, got {h}")
    if not all(math.isfinite(x) for x in h):
        raise ValueError(f"h_mm values must be finite, got {h}")
    if not frames:
        raise ValueError("no frames to probe")
    if len(masks) != len(frames) or len(control_masks) != len(frames):
        raise ValueError("one target and one control mask per frame are needed")
    if readout not in ("auto", "grasp_z", "z_mean"):
        raise ValueError(f"readout must be auto, grasp_z or z_mean, got {readout!r}")
    if dims.z is None:
        raise ValueError(f"the actions ({', '.join(dims.names)}) have no 'z' dimension to read a height from")
    if k < 1:
        raise ValueError(f"k must be at least 1, got {k}")
    variants: list[Variant] = []
    rows = np.zeros((len(frames), 2, len(h)), np.int64)  # [frame, region, h] -> variant row
    base_rows = []
    for i, o in enumerate(frames):
        base_rows.append(len(variants))
        variants.append(Variant(o, o, o, i))  # the unedited frame (h = 0, and the closing step)
        for g, mk in enumerate((masks[i], control_masks[i])):
            for j, hv in enumerate(h):
                if hv == 0.0:
                    rows[i, g, j] = base_rows[i]
                    continue
                rows[i, g, j] = len(variants)
                variants.append(Variant(o, o.replace(depth=edit_depth(o.depth, mk, hv * 1e-3)), o, i,
                                        depth_parent=o.depth))
    _, raw = evaluate_variants(predict, variants, noise, loop=loop, max_batch=max_batch)
    base_chunks = raw[base_rows]
    closes = [closing_index(c, dims) for c in base_chunks]
    if readout == "auto":
        readout = "grasp_z" if all(c is not None for c in closes) else "z_mean"
    kk = min(k, raw.shape[1])
    scale = np.ones(raw.shape[-1])
    scale[dims.position] = 1e3
    dim_means = raw[:, :kk].mean(1) * scale  # (V, A)
    if readout == "grasp_z":
        fb = [c if c is not None else kk - 1 for c in closes]
        y_all = np.array([[[grasp_height_mm(raw[rows[i, g, j]], dims, fb[i]) for j in range(len(h))]
                           for g in range(2)] for i in range(len(frames))])
    else:
        y_all = dim_means[rows, dims.z]
    per = np.array([[ls_slope(h, y_all[i, g]) for g in range(2)] for i in range(len(frames))])  # (F, 2)
    dmat = dim_means[rows]  # (F, 2, n_h, A)
    dim_sl = np.array([[[ls_slope(h, dmat[i, g, :, a]) for a in range(raw.shape[-1])] for g in range(2)]
                       for i in range(len(frames))]).mean(0)  # (2, A)
    return DepthEditResult(
        h_mm=h, readout=readout, y=y_all[:, 0], y_control=y_all[:, 1], dims=dmat[:, 0], dims_control=dmat[:, 1],
        frame_slopes=per[:, 0], frame_control_slopes=per[:, 1], slope=float(per[:, 0].mean()),
        slope_ci95=bootstrap_mean_ci(per[:, 0], n_boot=n_boot, seed=seed), control_slope=float(per[:, 1].mean()),
        control_slope_ci95=bootstrap_mean_ci(per[:, 1], n_boot=n_boot, seed=seed),
        dim_slopes={n: float(s) for n, s in zip(dims.names, dim_sl[0])},
        control_dim_slopes={n: float(s) for n, s in zip(dims.names, dim_sl[1])}, k=kk, n_boot=int(n_boot),
        seed=int(seed), frames=[dict(r) for r in (frame_refs or [{"index": i} for i in range(len(frames))])])


# ----------------------------------------------------------------------------------------------
# deletion curves


def rank_cells(weights: np.ndarray) -> np.ndarray:
    """Flat cell indices ordered by decreasing weight (ties: the lower index first)."""
    w = np.asarray(weights, np.float64).ravel()
    return np.lexsort((np.arange(w.size), -w))


@dataclass
class DeletionFrame:
    """One frame's deletion inputs: rankings (flat cell orders) and the neutral fills."""

    obs: Observation
    rankings: dict[str, np.ndarray]  # name -> (N_p,) order, e.g. "attention", "saliency"
    random: np.ndarray  # (n_random, N_p) orders
    fill_depth: np.ndarray  # (H, W) float32 depth written into deleted cells
    fill_rgb: np.ndarray  # (H, W, 3) uint8 RGB written into deleted cells
    ref: dict[str, Any] = field(default_factory=dict)


def neutral_fills(obs: Observation, donor: Observation | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(fill_depth, fill_rgb)``: the table plane (median valid depth) and the mean colour, or the
    donor frame's own images."""
    if donor is not None:
        if donor.rgb.shape != obs.rgb.shape or np.shape(donor.depth) != np.shape(obs.depth):
            raise ValueError(f"the donor frame's images {donor.rgb.shape} differ in size from the frame's "
                             f"{obs.rgb.shape}")
        return np.asarray(donor.depth, np.float32), np.asarray(donor.rgb, np.uint8)
    H, W = obs.depth.shape
    return (np.full((H, W), table_depth(obs.depth), np.float32),
            np.broadcast_to(mean_colour(obs.rgb), (H, W, 3)).copy())


@dataclass
class DeletionResult:
    """Curves ``delta(k)`` for ``k = 1..K`` per modality and ranking (means over frames), and areas."""

    k: list[int]
    curves: dict[str, dict[str, list[float]]]  # modality -> ranking -> (K,) mean over frames
    frame_curves: dict[str, dict[str, np.ndarray]]  # modality -> ranking -> (F, K)
    auc: dict[str, dict[str, float | None]]  # modality -> ranking -> area
    k_actions: int
    units: str
    n_random: int
    variants: int
    frames: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"k": self.k, "k_max": self.k[-1] if self.k else 0, "k_actions": self.k_actions,
                             "units": self.units, "n_random": self.n_random, "variants": self.variants,
                             "frames": self.frames}
        for mod in self.curves:
            pre = "" if mod == "depth" else f"{mod}_"
            for name in ("attention", "random", "saliency"):
                d[f"{pre}auc_{name}"] = _f(self.auc[mod].get(name))
            d[f"{pre}curves"] = {n: [_f(x) for x in c] for n, c in self.curves[mod].items()}
        return d


def deletion_curves(predict: PredictFn, frames: Sequence[DeletionFrame], grid: tuple[int, int], *, k_max: int = 10,
                    modalities: Sequence[str] = ("depth", "rgb"), k_actions: int = 10, units: str = "normalized",
                    noise: np.ndarray | None = None, loop: bool = False, max_batch: int = 96) -> DeletionResult:
    """Deletion curves of every ranking of every frame (module docstring), one batched pass over all
    (frame, modality, deleted set) variants; a set that occurs twice in one frame is evaluated once."""
    if k_max < 1:
        raise ValueError(f"k_max must be at least 1, got {k_max}")
    if units not in ("normalized", "raw"):
        raise ValueError(f"units must be 'normalized' or 'raw', got {units!r}")
    bad = [m for m in modalities if m not in ("depth", "rgb")]
    if bad or not modalities:
        raise ValueError(f"modalities must be among depth, rgb; got {list(modalities)}")
    if not frames:
        raise ValueError("no frames to probe")
    variants: list[Variant] = []
    base_rows: list[int] = []
    plan: list[dict[str, dict[str, list[list[int]]]]] = []  # frame -> modality -> ranking -> [draw][k] rows
    for i, fr in enumerate(frames):
        o = fr.obs
        grid_n = int(grid[0]) * int(grid[1])
        orders = {n: np.asarray(r)[None] for n, r in fr.rankings.items()}
        if np.asarray(fr.random).shape[0]:
            orders["random"] = np.asarray(fr.random)
        for n, r in orders.items():
            r = np.asarray(r)
            if r.ndim != 2 or r.shape[1] != grid_n:
                raise ValueError(f"ranking {n!r} of frame {i} has shape {r.shape[1:]}, expected ({grid_n},) "
                                 f"cell orders for the {grid[0]}x{grid[1]} grid")
            if k_max > grid_n:
                raise ValueError(f"k_max {k_max} exceeds the {grid_n} cells of the grid")
        H, W = o.depth.shape
        seen: dict[tuple[str, bytes], int] = {}  # (modality, deleted cells) -> variant row
        base_rows.append(len(variants))
        variants.append(Variant(o, o, o, i))
        fp: dict[str, dict[str, list[list[int]]]] = {}
        for mod in modalities:
            fp[mod] = {}
            for n, r in orders.items():
                fp[mod][n] = []
                for order in np.asarray(r):
                    rows_k = []
                    prev = base_rows[-1]  # the set of k - 1 cells: its image is the parent of k's
                    for kk in range(1, k_max + 1):
                        cells = np.sort(order[:kk])
                        key = (mod, cells.tobytes())
                        if key not in seen:
                            mask = cells_pixel_mask(cells, grid, (H, W))
                            seen[key] = len(variants)
                            pv = variants[prev]
                            if mod == "depth":
                                d = np.array(o.depth, np.float32, copy=True)
                                d[mask] = fr.fill_depth[mask]
                                variants.append(Variant(o, o.replace(depth=d), o, i, depth_parent=pv.depth.depth))
                            else:
                                c = np.array(o.rgb, np.uint8, copy=True)
                                c[mask] = fr.fill_rgb[mask]
                                variants.append(Variant(o.replace(rgb=c), o, o, i, rgb_parent=pv.rgb.rgb))
                        prev = seen[key]
                        rows_k.append(prev)
                    fp[mod][n].append(rows_k)
        plan.append(fp)
    a_n, a_raw = evaluate_variants(predict, variants, noise, loop=loop, max_batch=max_batch)
    a = a_n if units == "normalized" else a_raw
    ka = min(int(k_actions), a.shape[1])
    frame_curves: dict[str, dict[str, np.ndarray]] = {}
    for mod in modalities:
        frame_curves[mod] = {}
        names = list(plan[0][mod])
        for n in names:
            per = []
            for i, fp in enumerate(plan):
                if n not in fp[mod]:
                    raise ValueError(f"frame {i} lacks the {n!r} ranking the first frame has")
                base = a[base_rows[i], :ka]
                draws = [[rms(a[r, :ka] - base) for r in rows_k] for rows_k in fp[mod][n]]
                per.append(np.mean(np.asarray(draws, np.float64), 0))
            frame_curves[mod][n] = np.stack(per)
    curves = {m: {n: c.mean(0).tolist() for n, c in fc.items()} for m, fc in frame_curves.items()}
    auc: dict[str, dict[str, float | None]] = {
        m: {n: float(np.mean(c)) for n, c in cs.items()} for m, cs in curves.items()}
    for m in auc:
        for n in ("attention", "random", "saliency"):
            auc[m].setdefault(n, None)
    return DeletionResult(k=list(range(1, k_max + 1)), curves=curves, frame_curves=frame_curves, auc=auc,
                          k_actions=ka, units=units, n_random=int(np.asarray(frames[0].random).shape[0]), variants=len(variants),
                          frames=[dict(f.ref) for f in frames])


def random_orders(n_cells: int, n_random: int, seed: int) -> np.ndarray:
    """``(n_random, n_cells)`` seeded random cell orders."""
    rng = np.random.default_rng(seed)
    return np.stack([rng.permutation(n_cells) for _ in range(int(n_random))]) if n_random > 0 else \
        np.zeros((0, n_cells), np.int64)

# ----------------------------------------------------------------------------------------------
# with a Policy (rankings from one frame analysis; frames of an episode)


def analysis_rankings(analysis: Any, query: tuple[int, int], block: int) -> dict[str, np.ndarray]:
    """Cell orders of one frame from its ``engine.FrameAnalysis``: ``attention`` (block ``block``'s
    attention row of patch ``query``, mean over heads; absent for policies without cross-attention)
    and ``saliency`` (the action-response saliency map)."""
    grid = tuple(analysis.saliency.grid)
    out = {"saliency": rank_cells(analysis.saliency.map)}
    att = analysis.attention
    if att is not None:
        if not 0 <= int(block) < att.blocks:
            raise ValueError(f"block {block} does not exist: the policy has fusion blocks 0..{att.blocks - 1}")
        r, c = query
        if not (0 <= r < grid[0] and 0 <= c < grid[1]):
            raise ValueError(f"query patch ({r}, {c}) is outside the {grid[0]}x{grid[1]} patch grid")
        out["attention"] = rank_cells(att.alpha[int(block), :, r * grid[1] + c, :].mean(0))
    return out


def policy_rankings(policy: Any, obs: Observation, query: tuple[int, int], block: int, *, seed: int = 0,
                    steps: int | None = None) -> dict[str, np.ndarray]:
    """:func:`analysis_rankings` of ``obs`` under ``policy`` (one forward with capture + one backward)."""
    from .engine import analyze_frame

    return analysis_rankings(analyze_frame(policy, obs, seed=seed, steps=steps, with_points=False), query, block)


def policy_dims(policy: Any, ep: Any) -> ActionDims:
    """The readout dimensions of ``policy``'s actions (a :class:`~.contract.DiagnosablePolicy` or a
    StereoPatch Policy), named by the episode's manifest (gripper range from its recorded env spec
    when present)."""
    from .adapter import as_diagnosable

    action_dim = as_diagnosable(policy).observation_spec().action_dim
    m = getattr(ep, "manifest", {}) or {}
    names = m.get("action_names")
    spec = (m.get("extra") or {}).get("env_spec") or {}
    dims = ActionDims.from_names(names, int(action_dim))
    lo, hi = spec.get("action_low"), spec.get("action_high")
    if dims.gripper is not None and lo is not None and hi is not None and len(lo) == len(hi) == action_dim:
        dims.threshold = 0.5 * (float(lo[dims.gripper]) + float(hi[dims.gripper]))
    return dims


def approach_frames(ep: Any, n: int) -> list[int]:
    """Up to ``n`` frames spread evenly over the approach (frame 0 to the first gripper closing the
    recording shows; the whole episode when it never closes)."""
    from .pairing import approach_end

    end = approach_end(ep)
    if n <= 0 or len(ep) == 0:
        return []
    return sorted({int(round(x)) for x in np.linspace(0, end, min(int(n), end + 1))})


@dataclass
class ProbeFrame:
    """A frame picked for a probe: its episode's name, index, observation and regions."""

    episode: str
    frame: int
    obs: Observation
    target: Target
    control: CellBox

    def ref(self) -> dict[str, Any]:
        return {"episode": self.episode, "frame": self.frame, "region": self.target.to_dict(),
                "control_region": self.control.to_dict()}


def probe_frames(episodes: Sequence[Any], grid: tuple[int, int], *, frames: Sequence[int] | None = None,
                 region: str | CellBox = "auto", per_episode: int = 4) -> list[ProbeFrame]:
    """The frames of ``episodes`` (``NamedEpisode``-like: ``name``, ``observation(t)``) to probe, with
    the target region (``auto``: :func:`target_region` from the episode's first frame; or a box) and
    its control box. ``frames``: these indices in every episode (negative counts from the end),
    default :func:`approach_frames` (``per_episode`` of them)."""
    from ..episodes import check_frame

    out = []
    for ep in episodes:
        n = len(ep)
        ts = [check_frame(ep.name, n, t, negative=True) for t in frames] if frames else approach_frames(ep, per_episode)
        if not ts:
            continue
        if isinstance(region, CellBox):
            tgt = Target(check_box(region, grid), "given")
        elif str(region).strip().lower() == "auto":
            tgt = target_region(ep, ep.observation(0), grid)
        else:
            tgt = Target(parse_region(str(region), grid), "given")
        ctl = control_box(tgt.box, grid)
        for t in sorted(set(ts)):
            out.append(ProbeFrame(ep.name, int(t), ep.observation(int(t)), tgt, ctl))
    if not out:
        raise ValueError("no frames to probe in the given episodes")
    return out


def run_depth_edit(policy: Any, episodes: Sequence[Any], *, frames: Sequence[int] | None = None,
                   region: str | CellBox = "auto", h_mm: Sequence[float] = DEFAULT_H_MM, readout: str = "auto",
                   k: int = 10, seed: int = 0, n_boot: int = 2000, per_episode: int = 4, steps: int | None = None,
                   hold: Any = None, loop: bool = False) -> DepthEditResult:
    """The depth-edit probe of ``policy`` on ``episodes``. Without ``frames``, the approach frames of
    each episode whose unedited chunk closes the gripper are kept (``per_episode`` of them, spread
    over the approach; all approach frames when no chunk closes), so that ``grasp_z`` is defined."""
    from .adapter import as_diagnosable
    from .contract import Capability, require
    from .engine import noise_fn, predict_fn

    policy = as_diagnosable(policy)
    # a policy that reads no depth is the probe's control (slope near 0): no depth capability needed
    require(policy, Capability.BATCHED, Capability.SUPPORT)
    grid = tuple(policy.observation_spec().grid)
    pred = predict_fn(policy, steps, hold)
    nfn = noise_fn(policy, steps)
    dims = policy_dims(policy, episodes[0]) if episodes else None
    if not episodes:
        raise ValueError("no episodes to probe")
    if frames:
        picked = probe_frames(episodes, grid, frames=frames, region=region)
    else:  # candidates over the approach; keep those whose chunk closes (one batched pre-pass)
        cand = probe_frames(episodes, grid, region=region, per_episode=3 * per_episode)
        nz = nfn(len(cand), seed)
        _, raw = evaluate_variants(pred, [Variant(p.obs, p.obs, p.obs, i) for i, p in enumerate(cand)], nz,
                                   loop=loop)
        closing = [closing_index(c, dims) is not None for c in raw]
        picked = []
        for name in dict.fromkeys(p.episode for p in cand):
            mine = [p for p, c in zip(cand, closing) if p.episode == name and c] or \
                   ([p for p in cand if p.episode == name] if not any(closing) else [])
            if len(mine) > per_episode:
                keep = np.unique(np.linspace(0, len(mine) - 1, per_episode).round().astype(int))
                mine = [mine[i] for i in keep]
            picked += mine
    H, W = picked[0].obs.depth.shape
    masks = [box_pixel_mask(p.target.box, grid, (H, W)) for p in picked]
    cmasks = [box_pixel_mask(p.control, grid, (H, W)) for p in picked]
    res = depth_edit(pred, [p.obs for p in picked], masks, cmasks, dims, h_mm=h_mm, readout=readout, k=k,
                     noise=nfn(len(picked), seed), n_boot=n_boot, seed=seed, loop=loop,
                     frame_refs=[p.ref() for p in picked])
    geo = [geometric_slope(p.obs, p.target.box, grid) for p in picked]
    geo = [g for g in geo if g is not None]
    res.geometric_slope = float(np.mean(geo)) if geo and res.readout in ("grasp_z", "z_mean") else None
    return res


def run_deletion(policy: Any, episodes: Sequence[Any], *, frames: Sequence[int] | None = None,
                 query: str | tuple[int, int] = "auto", block: int = 0, k_max: int = 10, n_random: int = 3,
                 fill: str = "table", donor: Observation | None = None, k_actions: int = 10, seed: int = 0,
                 modalities: Sequence[str] = ("depth", "rgb"), units: str = "normalized", steps: int | None = None,
                 hold: Any = None, loop: bool = False) -> DeletionResult:
    """Deletion curves of ``policy`` on ``episodes``. Without ``frames``, each episode's frame halfway
    through the approach; ``query`` ``auto``: the centre cell of the episode's target region (else
    ``(row, col)``); ``fill`` ``table`` (table plane, mean colour) or ``donor`` (``donor``'s images)."""
    from contextlib import nullcontext

    from .adapter import as_diagnosable
    from .contract import Capability, require
    from .engine import analyze_frame, noise_fn, predict_fn

    policy = as_diagnosable(policy)
    # attention rankings join when the policy captures attention (saliency and random orders always)
    require(policy, Capability.SALIENCY, Capability.BATCHED, Capability.SUPPORT)
    if fill not in ("table", "donor"):
        raise ValueError(f"fill must be 'table' or 'donor', got {fill!r}")
    if fill == "donor" and donor is None:
        raise ValueError("fill 'donor' needs a donor frame")
    if not episodes:
        raise ValueError("no episodes to probe")
    grid = tuple(policy.observation_spec().grid)
    N = grid[0] * grid[1]
    if not 1 <= k_max <= N:
        raise ValueError(f"k_max must be in 1..{N} (the cells of the {grid[0]}x{grid[1]} grid), got {k_max}")
    if frames:
        picked = probe_frames(episodes, grid, frames=frames)
    else:
        picked = []
        for ep in episodes:
            from .pairing import approach_end

            picked += probe_frames([ep], grid, frames=[int(round(0.5 * approach_end(ep)))])
    hold = hold if hold is not None else nullcontext()
    dfr = []
    for i, p in enumerate(picked):
        if isinstance(query, str):
            if query.strip().lower() != "auto":
                raise ValueError(f"query must be 'auto' or (row, col), got {query!r}")
            q = tuple(int(math.floor(x + 0.5)) for x in p.target.box.center)
        else:
            q = (int(query[0]), int(query[1]))
        with hold:
            an = analyze_frame(policy, p.obs, seed=seed, steps=steps, with_points=False)
        ranks = analysis_rankings(an, q, block)
        fd, fc = neutral_fills(p.obs, donor if fill == "donor" else None)
        dfr.append(DeletionFrame(obs=p.obs, rankings=ranks, random=random_orders(N, n_random, seed + i),
                                 fill_depth=fd, fill_rgb=fc,
                                 ref={"episode": p.episode, "frame": p.frame, "query": list(q), "block": int(block),
                                      "region": p.target.to_dict()}))
    return deletion_curves(predict_fn(policy, steps, hold), dfr, grid, k_max=k_max, modalities=modalities,
                           k_actions=k_actions, units=units, noise=noise_fn(policy, steps)(len(dfr), seed), loop=loop)
