"""What both counterfactual probes share (definitions: the package docstring, docs/diagnostics.md):
regions of patch cells and their pixel masks, the target an episode records and its control region,
the edits (depth offsets, neutral fills), the batched evaluation of edited variants, the frames a
probe runs on, and the bootstrap interval of a mean."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from stereopatch.core.geometry import project, valid_depth
from stereopatch.core.types import Observation

from ..swaps import PredictFn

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
    from ..pairing import approach_end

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


# ----------------------------------------------------------------------------------------------
# the frames a probe runs on


def approach_frames(ep: Any, n: int) -> list[int]:
    """Up to ``n`` frames spread evenly over the approach (frame 0 to the first gripper closing the
    recording shows; the whole episode when it never closes)."""
    from ..pairing import approach_end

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
    from ...episodes import check_frame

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
