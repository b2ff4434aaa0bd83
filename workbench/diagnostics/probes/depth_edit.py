"""The depth-edit probe (metric sensitivity; definition: the package docstring, docs/diagnostics.md):
the readouts of a predicted chunk (grasp height, mean z, per dimension), the batched probe over
frames and edits (:func:`depth_edit`) and the probe of a policy on episodes (:func:`run_depth_edit`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from stereopatch.core.types import Observation

from ..swaps import PredictFn
from .common import (DEFAULT_H_MM, CellBox, Variant, _f, bootstrap_mean_ci, box_pixel_mask, edit_depth,
                     evaluate_variants, geometric_slope, probe_frames)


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


def policy_dims(policy: Any, ep: Any) -> ActionDims:
    """The readout dimensions of ``policy``'s actions (a :class:`~.contract.DiagnosablePolicy` or a
    StereoPatch Policy), named by the episode's manifest (gripper range from its recorded env spec
    when present)."""
    from ..adapter import as_diagnosable

    action_dim = as_diagnosable(policy).observation_spec().action_dim
    m = getattr(ep, "manifest", {}) or {}
    names = m.get("action_names")
    spec = (m.get("extra") or {}).get("env_spec") or {}
    dims = ActionDims.from_names(names, int(action_dim))
    lo, hi = spec.get("action_low"), spec.get("action_high")
    if dims.gripper is not None and lo is not None and hi is not None and len(lo) == len(hi) == action_dim:
        dims.threshold = 0.5 * (float(lo[dims.gripper]) + float(hi[dims.gripper]))
    return dims



def run_depth_edit(policy: Any, episodes: Sequence[Any], *, frames: Sequence[int] | None = None,
                   region: str | CellBox = "auto", h_mm: Sequence[float] = DEFAULT_H_MM, readout: str = "auto",
                   k: int = 10, seed: int = 0, n_boot: int = 2000, per_episode: int = 4, steps: int | None = None,
                   hold: Any = None, loop: bool = False) -> DepthEditResult:
    """The depth-edit probe of ``policy`` on ``episodes``. Without ``frames``, the approach frames of
    each episode whose unedited chunk closes the gripper are kept (``per_episode`` of them, spread
    over the approach; all approach frames when no chunk closes), so that ``grasp_z`` is defined."""
    from ..adapter import as_diagnosable
    from ..contract import Capability, require
    from ..engine import noise_fn, predict_fn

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
