"""Interop benchmark: LeRobot v3 export speed, its round-trip errors through our importer, and the
ONNX stereo adapter's latency at the paper resolution. Prints ONE JSON line.

- ``export_frames_per_s``: frames per second of ``export_lerobot`` with the default codecs (RGB
  AV1 via libsvtav1 for the left, right and wrist cameras; depth 12-bit lossless HEVC) on
  simulator demonstrations (stack_extract, compact preset 160x320, wrist 64x64);
- ``roundtrip_depth_max_err_mm``: largest |depth after export + import - depth before| over all
  valid pixels (LeRobot's log quantiser: half a step, ~0.7 mm at 0.7 m and ~0.8 mm at 1.2 m);
- ``roundtrip_state_max_err``: largest state/action difference after the round trip (0 = exact);
- ``onnx_stereo_ms_320x640``: median time of ``OnnxStereoDepth.compute`` (onnxruntime CPU, one
  intra-op thread) on a 320x640 pair of the paper preset, with the small cost-volume network of
  tests/data/stereo_toys.py (72 disparities): it times the adapter and a toy model, not a
  published stereo network.

    .venv/bin/python bench/interop.py [--episodes 3] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "data"))


def export_figures(tmp: Path, episodes: int) -> dict:
    from stereopatch.data.exporters import export_lerobot
    from stereopatch.data.importers import import_dataset
    from stereopatch.data.store import open_episode
    from stereopatch.envs.collect import collect_episodes

    collect_episodes("stack_extract", episodes, tmp / "eps", seed=0, progress=False, fsync=False)
    t = time.perf_counter()
    summary = export_lerobot([tmp / "eps"], tmp / "lerobot")
    dt = time.perf_counter() - t
    back = import_dataset("lerobot", tmp / "lerobot", tmp / "back")
    depth_err, state_err, rgb_mae = 0.0, 0.0, []
    for p, q in zip(sorted((tmp / "eps").iterdir()), back):
        a, b = open_episode(p), open_episode(q)
        da, db = a.array("depth"), b.array("depth")
        ok = np.isfinite(da) & (da > 0)
        depth_err = max(depth_err, float(np.abs(db - da)[ok].max()))
        for k in ("state", "action"):
            state_err = max(state_err, float(np.abs(b.array(k) - a.array(k)).max()))
        rgb_mae.append(float(np.abs(b.array("rgb").astype(np.int16) - a.array("rgb")).mean()))
    size = sum(f.stat().st_size for f in (tmp / "lerobot").rglob("*") if f.is_file())
    return {"export_frames_per_s": summary["frames"] / dt, "export_frames": summary["frames"],
            "export_seconds": dt, "export_mb": size / 1e6, "roundtrip_depth_max_err_mm": depth_err * 1e3,
            "roundtrip_state_max_err": state_err, "roundtrip_rgb_mean_abs_err": float(np.mean(rgb_mae))}


def onnx_figures(tmp: Path, repeats: int) -> dict:
    import torch

    from stereo_toys import CostVolumeStereo, export_onnx
    from stereopatch.data.depth import OnnxStereoDepth
    from stereopatch.envs import make_env

    torch.set_num_threads(1)
    env = make_env("stack_extract", preset="paper")
    try:
        obs = env.reset(0)
    finally:
        env.close()
    H, W = obs.rgb.shape[:2]
    assert (H, W) == (320, 640)
    fx = float(obs.camera.K[0, 0])
    near, far = obs.extras["depth_range"]
    lo, hi = int(fx * 0.1 / far) - 4, int(fx * 0.1 / near) + 4  # the scene's disparity range
    path = export_onnx(CostVolumeStereo(lo, hi), tmp / "stereo.onnx")
    src = OnnxStereoDepth(path, threads=1)
    src.compute(obs)  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        d = src.compute(obs)
        times.append((time.perf_counter() - t) * 1e3)
    ok = (obs.depth > 0) & (d > 0)
    ok[:, :hi] = False
    return {"onnx_stereo_ms_320x640": float(np.median(times)), "onnx_stereo_disparities": hi - lo,
            "onnx_stereo_median_depth_err_m": float(np.median(np.abs(d - obs.depth)[ok]))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    out: dict = {}
    with tempfile.TemporaryDirectory(prefix="bench-interop-") as d:
        out |= export_figures(Path(d), args.episodes)
        out |= onnx_figures(Path(d), args.repeats)
    out["load_avg_1min"] = os.getloadavg()[0]
    out["cpus"] = os.cpu_count()
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
