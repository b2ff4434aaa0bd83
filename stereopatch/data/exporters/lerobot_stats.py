"""LeRobot's feature statistics (``meta/stats.json`` and the episodes' ``stats/<feature>/<stat>``).

Per feature: ``min``, ``max``, ``mean``, ``std``, ``count`` and the quantiles ``q01``, ``q10``,
``q50``, ``q90``, ``q99`` (LeRobot's DEFAULT_QUANTILES), reduced over frames. Vectors keep their
shape (``(D,)``; LeRobot's bookkeeping scalars ``(1,)``). Camera features are per channel with
shape ``(C, 1, 1)``: RGB (and a lerobot-0.4 profile depth image) divided by 255 (so in [0, 1]),
native depth in metres (its recorded unit), all over up to ``IMAGE_SAMPLE_FRAMES`` evenly spaced
frames of an episode, subsampled to at most about 150 pixels a side, as LeRobot samples images. Quantiles here are exact over what is
reduced (LeRobot estimates them from histograms). Episodes are combined as LeRobot's
``aggregate_stats`` does: count-weighted mean, pooled variance, min of mins, max of maxes, and
for quantiles the envelope (min for q <= 50, max above).
"""

from __future__ import annotations

from typing import Any

import numpy as np

QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
IMAGE_SAMPLE_FRAMES = 100
IMAGE_MAX_SIDE = 150


def vector_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """Stats over axis 0 of ``x (N, ...)`` (N >= 1)."""
    x = np.asarray(x)
    if x.ndim == 1:
        x = x[:, None]
    xf = x.astype(np.float64)
    out = {"min": xf.min(0), "max": xf.max(0), "mean": xf.mean(0), "std": xf.std(0),
           "count": np.array([len(x)], np.int64)}
    for k, q in QUANTILES.items():
        out[k] = np.quantile(xf, q, axis=0)
    return out


def sample_frame_indices(n: int, max_frames: int = IMAGE_SAMPLE_FRAMES) -> np.ndarray:
    if n <= max_frames:
        return np.arange(n)
    return np.unique(np.round(np.linspace(0, n - 1, max_frames)).astype(np.int64))


def image_stats(frames: np.ndarray, scale: float) -> dict[str, np.ndarray]:
    """Per-channel stats ``(C, 1, 1)`` of ``frames (N, H, W[, C])`` divided by ``scale``."""
    f = np.asarray(frames)
    if f.ndim == 3:
        f = f[..., None]
    step = max(1, int(np.ceil(max(f.shape[1], f.shape[2]) / IMAGE_MAX_SIDE)))
    f = f[:, ::step, ::step, :].astype(np.float64) / scale
    px = f.reshape(-1, f.shape[-1])  # (N * h * w, C)
    st = vector_stats(px)
    return {k: (v if k == "count" else v.reshape(-1, 1, 1)) for k, v in st.items()} | {
        "count": np.array([f.shape[0]], np.int64)}


def aggregate(stats: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Combine per-episode stats of one feature (LeRobot's aggregate_feature_stats)."""
    means = np.stack([s["mean"] for s in stats])
    var = np.stack([s["std"] ** 2 for s in stats])
    counts = np.stack([s["count"] for s in stats]).astype(np.float64)
    total = counts.sum(0)
    w = counts
    while w.ndim < means.ndim:
        w = w[..., None]
    mean = (means * w).sum(0) / total.reshape((-1,) + (1,) * (means.ndim - 2))
    variance = ((var + (means - mean) ** 2) * w).sum(0) / total.reshape((-1,) + (1,) * (means.ndim - 2))
    out = {"min": np.min(np.stack([s["min"] for s in stats]), 0),
           "max": np.max(np.stack([s["max"] for s in stats]), 0),
           "mean": mean, "std": np.sqrt(variance), "count": total.astype(np.int64)}
    for k in QUANTILES:
        vals = np.stack([s[k] for s in stats])
        out[k] = vals.min(0) if int(k[1:]) <= 50 else vals.max(0)
    return out


def to_json(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, Any]]:
    return {f: {k: np.asarray(v).tolist() for k, v in st.items()} for f, st in stats.items()}
