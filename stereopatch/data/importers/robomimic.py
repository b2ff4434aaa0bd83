"""robomimic HDF5 datasets -> native episodes.

Layout read (one file holds many demos)::

    /data                         attrs: env_args (JSON: env_name, env_kwargs.control_freq, ...)
    /data/demo_N/obs/<key>        images (T, H, W, 3) uint8 (``*_image``), depth (T, H, W, 1)
                                  (``*_depth``), low-dimensional (T, k) or (T,) arrays
    /data/demo_N/actions          (T, A)                  -> action
    /data/demo_N/rewards, dones   (T,) optional           -> reward, done
    /data/demo_N/states           (T, n) simulator states -> sim_state

The reference image is ``rgb_camera`` (default ``agentview_image``, else the first image that is
not an eye-in-hand/wrist view); the eye-in-hand image is the wrist view; other images are kept as
``image.<key>``. ``state`` concatenates ``state_keys`` (default robot0_eef_pos, robot0_eef_quat,
robot0_gripper_qpos when present, else every low-dimensional key); every low-dimensional key is
also kept on its own as ``obs.<key>``. robomimic's depth observations are whatever the
environment produced (robosuite's raw buffer is a normalised z-buffer, not metres), so depth is
imported as metric ``depth`` only when ``depth_key`` names it; otherwise it is kept as
``obs.<key>``. robosuite renders with the OpenGL convention (images upside down) unless
configured otherwise: ``flip_vertical`` turns images and depth the right way up. fps is
``env_kwargs.control_freq`` (default 20). There is no calibration: camera None unless given.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from ..episode_format import EpisodeMeta
from .common import EpisodeSource, ImportFormatError, h5_blocks, numeric_key_order, safe_key

DEFAULT_STATE_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")


def _files(src: Path) -> list[Path]:
    if src.is_file():
        return [src]
    if not src.is_dir():
        raise ImportFormatError(f"robomimic source {src} does not exist")
    files = sorted(list(src.glob("*.hdf5")) + list(src.glob("*.h5")))
    if not files:
        raise ImportFormatError(f"{src}: no .hdf5 files")
    return files


def robomimic_sources(src: str | Path, episodes: Sequence[int] | None = None, *,
                      rgb_camera: str | None = None, wrist_camera: str | None = None,
                      depth_key: str | None = None, state_keys: Sequence[str] | None = None,
                      fps: float | None = None, task: str | None = None,
                      flip_vertical: bool = False) -> Iterator[EpisodeSource]:
    """EpisodeSource records for every demo of the robomimic file(s) in ``src`` (``episodes``:
    positions in the sorted demo list over all files)."""
    import h5py

    files = _files(Path(src))
    demos: list[tuple[Path, str]] = []
    for path in files:
        with h5py.File(path, "r") as f:
            if "data" not in f:
                raise ImportFormatError(f"{path}: not a robomimic file (no /data group)")
            demos += [(path, d) for d in numeric_key_order(f["data"].keys())]
    if episodes is not None:
        bad = [i for i in episodes if not 0 <= int(i) < len(demos)]
        if bad:
            raise ImportFormatError(f"episodes {bad} out of range: {src} holds {len(demos)} demos")
        demos = [demos[int(i)] for i in episodes]
    for path, demo in demos:
        yield _source(path, demo, len(files) > 1, rgb_camera, wrist_camera, depth_key, state_keys, fps,
                      task, flip_vertical)


def _source(path, demo, prefix_file, rgb_camera, wrist_camera, depth_key, state_keys, fps, task, flip):
    import h5py

    with h5py.File(path, "r") as f:
        data = f["data"]
        env_args: dict[str, Any] = {}
        if "env_args" in data.attrs:
            try:
                env_args = json.loads(data.attrs["env_args"])
            except (TypeError, ValueError):
                env_args = {}
        g = data[demo]
        if "actions" not in g or "obs" not in g:
            raise ImportFormatError(f"{path} {demo}: missing actions or obs")
        n = int(g["actions"].shape[0])
        shapes = {k: (g["obs"][k].shape, g["obs"][k].dtype) for k in g["obs"].keys()}
        rewards = np.asarray(g["rewards"]) if "rewards" in g else None
        extra_ds = {k: v for k, v in (("rewards", "reward"), ("dones", "done"), ("states", "sim_state")) if k in g}
    for k, (shp, _) in shapes.items():
        if shp[0] != n:
            raise ImportFormatError(f"{path} {demo}: obs/{k} has {shp[0]} rows, actions {n}")
    images = [k for k, (s, dt) in shapes.items() if len(s) == 4 and s[-1] == 3 and dt == np.uint8]
    lowdim = [k for k, (s, dt) in shapes.items() if len(s) <= 2 and k != depth_key and dt.kind in "biuf"]
    for name, key in (("rgb_camera", rgb_camera), ("wrist_camera", wrist_camera)):
        if key is not None and key not in images:
            raise ImportFormatError(f"{path} {demo}: {name} {key!r} is not one of the images {images}")
    if depth_key is not None and depth_key not in shapes:
        raise ImportFormatError(f"{path} {demo}: depth_key {depth_key!r} is not an obs key ({sorted(shapes)})")

    def handy(k: str) -> bool:
        return "eye_in_hand" in k or "wrist" in k

    ref = rgb_camera or ("agentview_image" if "agentview_image" in images
                         else next((k for k in images if not handy(k)), None))
    wrist = wrist_camera or next((k for k in images if handy(k) and k != ref), None)
    skeys = list(state_keys) if state_keys is not None else (
        [k for k in DEFAULT_STATE_KEYS if k in lowdim] or sorted(lowdim))
    for k in skeys:
        if k not in lowdim:
            raise ImportFormatError(f"{path} {demo}: state key {k!r} is not a low-dimensional obs ({sorted(lowdim)})")
    state_names = []
    for k in skeys:
        s = shapes[k][0]
        dim = int(np.prod(s[1:])) if len(s) > 1 else 1
        state_names += [f"{k}[{i}]" for i in range(dim)] if dim > 1 else [k]
    key_of = {k: ("rgb" if k == ref else "wrist" if k == wrist else safe_key("image." + k)) for k in images}
    for k, (s, _) in shapes.items():
        if k not in key_of and k != depth_key and k not in lowdim and len(s) >= 3:
            key_of[k] = safe_key("obs." + k)  # e.g. raw depth buffers
    outcome: dict[str, Any] = {}
    if rewards is not None and rewards.size and np.isin(rewards, (0, 1)).all():
        outcome = {"success": bool(rewards.max() > 0), "success_source": "sparse rewards"}
    env_kwargs = env_args.get("env_kwargs") or {}
    meta = EpisodeMeta(
        fps=float(fps or env_kwargs.get("control_freq") or 20.0),
        task=task or str(env_args.get("env_name", "")),
        state_names=state_names,
        source={"format": "robomimic", "src": str(path), "demo": demo,
                "env_name": env_args.get("env_name"), "state_keys": skeys,
                "keys": {v: f"obs/{k}" for k, v in key_of.items()}
                | ({"depth": f"obs/{depth_key}"} if depth_key else {}),
                "flip_vertical": bool(flip)})
    name = safe_key(f"{path.stem}_{demo}" if prefix_file else demo)

    def frames() -> Iterator[dict[str, np.ndarray]]:
        with h5py.File(path, "r") as f:
            g = f["data"][demo]
            its: dict[str, Any] = {key: h5_blocks(g["obs"][k], n) for k, key in key_of.items()}
            low = {k: h5_blocks(g["obs"][k], n) for k in lowdim}
            dep = h5_blocks(g["obs"][depth_key], n) if depth_key else None
            act = h5_blocks(g["actions"], n)
            ext = {name: h5_blocks(g[k], n) for k, name in extra_ds.items()}
            for _ in range(n):
                fr: dict[str, np.ndarray] = {}
                for key, it in its.items():
                    img = next(it)
                    fr[key] = img[::-1].copy() if flip and img.ndim >= 2 else img
                lows = {k: np.asarray(next(it)) for k, it in low.items()}
                fr["state"] = np.concatenate([lows[k].reshape(-1).astype(np.float32) for k in skeys]) \
                    if skeys else np.zeros(0, np.float32)
                for k, v in lows.items():
                    fr[safe_key("obs." + k)] = v
                if dep is not None:
                    d = np.asarray(next(dep), dtype=np.float32)
                    d = d[..., 0] if d.ndim == 3 else d
                    fr["depth"] = d[::-1].copy() if flip else d
                fr["action"] = next(act)
                for k, it in ext.items():
                    fr[k] = next(it)
                yield fr

    return EpisodeSource(name=name, meta=meta, length=n, frames=frames, outcome=outcome)
