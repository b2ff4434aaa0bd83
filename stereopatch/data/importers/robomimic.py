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
also kept on its own as ``obs.<key>``. fps is ``env_kwargs.control_freq`` (default 20).

What robomimic's ``dataset_states_to_obs.py`` (the writer of image/depth datasets) stores, read
from its source (``EnvRobosuite.get_observation``, ``get_camera_info``):

- images and ``*_depth`` are flipped right way up (row 0 at the top: robosuite renders them
  upside down and robomimic reverses the rows) -- ``flip_vertical`` is for files whose images
  are upside down anyway (e.g. robosuite configured with the OpenCV image convention);
- ``*_depth`` is metric z-depth (``EnvRobosuite.get_real_depth_map`` converts MuJoCo's normalised
  z-buffer with ``near / (1 - d (1 - near / far))``), shape (T, H, W, 1);
- ``data/demo_N.attrs["camera_info"]`` (JSON, per camera name, computed once, at the demo's
  first state): ``intrinsics`` ``[[f, 0, W/2], [0, f, H/2], [0, 0, 1]]`` with
  ``f = (H/2) / tan(fovy/2)``, where the image spans [0, W] (pixel i's centre at i + 0.5); and
  ``extrinsics``, for world-fixed cameras robosuite's ``get_camera_extrinsic_matrix``: the
  camera's pose in the world, camera -> world, axes already OpenCV (MuJoCo's camera frame times
  diag(1, -1, -1)). For eye-in-hand cameras robomimic multiplies that pose by the inverse of the
  end-effector pose (``R.dot(eef_pose_inv)``, i.e. world<-camera composed with eef<-world): a
  product whose frames do not chain, so it is no pose of the camera in any frame.

So with ``camera_info`` the importer calibrates every world-fixed camera (``CameraModel`` with
the principal point moved to our pixel-centre convention, ``c - 0.5``), reports eye-in-hand and
other non-rigid matrices as not a pose (``source.camera_report``; never used to place points),
and imports the reference camera's ``<camera>_depth`` as metric ``depth`` (the file is then known
to come from robomimic's writer, which stores metres; ``source.depth_units`` says so). Without
``camera_info`` the writer is unknown: depth stays ``obs.<key>`` unless ``depth_key`` names it,
and the episode is uncalibrated unless a calibration file is given (which always wins).

Hostile files are refused with an ImportFormatError naming the file, the field and the problem,
before anything large is read: ``env_args`` must be a JSON object (``env_kwargs`` an object,
``control_freq`` a positive number); every dataset's shape is checked from the HDF5 metadata
against ``MAX_IMAGE_SIDE`` / ``MAX_FRAME_BYTES`` (``importers.common``); a demo of 0 frames or an
image with a side of 0 is refused; every per-frame dataset must have as many rows as ``actions``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from stereopatch.core.types import CameraModel
from stereopatch.core.validation import DataError, check_number
from ..episode_format import EpisodeMeta
from .common import (EpisodeSource, ImportFormatError, check_frame_shape, check_length, h5_blocks, numeric_key_order,
                     open_h5, safe_key)

DEFAULT_STATE_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
METRIC_DEPTH_BASIS = ("robomimic dataset_states_to_obs (the writer of camera_info) stores *_depth in metres: "
                      "EnvRobosuite.get_real_depth_map converts the normalised z-buffer")
EYE_IN_HAND_WHY = ("robomimic stores an eye-in-hand camera's extrinsics as world<-camera times eef<-world "
                   "(get_camera_info: R.dot(eef_pose_inv), at the demo's first state): the frames do not chain, "
                   "so it is no pose of the camera; the camera also moves with the gripper")


def camera_name(image_key: str) -> str:
    """robomimic's camera name of an image observation (``agentview_image`` -> ``agentview``)."""
    return image_key[: -len("_image")] if image_key.endswith("_image") else image_key


def _is_rigid(T: np.ndarray, tol: float = 1e-4) -> bool:
    R = T[:3, :3]
    return (np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=tol) and np.allclose(R.T @ R, np.eye(3), atol=tol)
            and abs(float(np.linalg.det(R)) - 1.0) < tol)


def read_camera_info(raw: Any, where: str) -> dict[str, dict[str, np.ndarray]]:
    """Parse ``demo.attrs["camera_info"]`` (robomimic's JSON) -> {camera: {intrinsics, extrinsics}}."""
    try:
        info = json.loads(raw.decode() if isinstance(raw, bytes) else str(raw))
    except ValueError as e:
        raise ImportFormatError(f"{where}: camera_info is not valid JSON ({e})") from None
    if not isinstance(info, dict):
        raise ImportFormatError(f"{where}: camera_info must be an object keyed by camera name")
    out: dict[str, dict[str, np.ndarray]] = {}
    for cam, d in info.items():
        try:
            K = np.asarray(d["intrinsics"], dtype=np.float64)
            T = np.asarray(d["extrinsics"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as e:
            raise ImportFormatError(f"{where}: camera_info[{cam!r}] lacks numeric intrinsics/extrinsics ({e})") from None
        if K.shape != (3, 3) or T.shape != (4, 4) or not (np.isfinite(K).all() and np.isfinite(T).all()):
            raise ImportFormatError(f"{where}: camera_info[{cam!r}]: expected finite 3x3 intrinsics and 4x4 "
                                    f"extrinsics, got {K.shape} and {T.shape}")
        out[str(cam)] = {"intrinsics": K, "extrinsics": T}
    return out


def cameras_from_info(info: dict[str, dict[str, np.ndarray]], image_sizes: dict[str, tuple[int, int]],
                      key_of: dict[str, str]) -> tuple[dict[str, CameraModel | None], dict[str, dict[str, Any]]]:
    """CameraModels (by native image key) for the cameras whose stored matrices are real poses, and
    a report per camera name: what each matrix is, whether it is used, and why not.

    ``image_sizes``: (H, W) per image obs key; ``key_of``: image obs key -> native key."""
    cams: dict[str, CameraModel | None] = {}
    report: dict[str, dict[str, Any]] = {}
    for cam, d in info.items():
        K, T = d["intrinsics"], d["extrinsics"]
        obs_key = f"{cam}_image"
        r: dict[str, Any] = {"image": obs_key if obs_key in image_sizes else None,
                             "native_key": key_of.get(obs_key)}
        report[cam] = r
        if obs_key not in image_sizes:
            r.update(status="unused", why=f"no {obs_key} observation in this demo")
            continue
        H, W = image_sizes[obs_key]
        if not (K[0, 0] > 0 and K[1, 1] > 0 and abs(K[0, 2] - W / 2) <= 1.0 and abs(K[1, 2] - H / 2) <= 1.0):
            r.update(status="unused", why=f"intrinsics {K.tolist()} do not describe a {W}x{H} image "
                                          "(robomimic writes the principal point at (W/2, H/2))")
            continue
        Kc = K.copy()
        Kc[0, 2] -= 0.5  # robomimic: image spans [0, W]; ours: pixel centres at integers
        Kc[1, 2] -= 0.5
        r["K"] = Kc.tolist()
        if "eye_in_hand" in cam:
            r.update(status="not_a_pose", why=EYE_IN_HAND_WHY)
            cams[key_of[obs_key]] = None
            continue
        if not _is_rigid(T):
            r.update(status="not_a_pose", why="the extrinsic matrix is not a rigid transform "
                                              "(rotation not orthonormal or last row not 0 0 0 1)")
            cams[key_of[obs_key]] = None
            continue
        r.update(status="pose", frame="world", axes="OpenCV (x right, y down, z forward)",
                 why="robosuite get_camera_extrinsic_matrix: camera -> world at the demo's first state")
        cams[key_of[obs_key]] = CameraModel(K=Kc, T_world_from_cam=T, width=W, height=H)
    return cams, report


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
    if fps is not None:
        try:
            fps = check_number(fps, "fps", positive=True)
        except DataError as e:
            raise ImportFormatError(e.problem, field=e.field) from None
    demos: list[tuple[Path, str]] = []
    for path in files:
        with open_h5(path) as f:
            if "data" not in f or not isinstance(f["data"], h5py.Group):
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


def read_env_args(attrs: Any, path: Path) -> dict[str, Any]:
    """``data.attrs["env_args"]`` (robomimic's JSON) -> a dict; absent -> {}. Anything but a JSON
    object, or an ``env_kwargs`` that is not an object, is an ImportFormatError."""
    if "env_args" not in attrs:
        return {}
    raw = attrs["env_args"]
    where = "data.attrs.env_args"
    try:
        env = json.loads(raw.decode() if isinstance(raw, bytes) else raw if isinstance(raw, str) else str(raw))
    except (ValueError, TypeError) as e:
        raise ImportFormatError(f"not valid JSON ({e})", file=path, field=where) from None
    if not isinstance(env, dict):
        raise ImportFormatError(f"expected a JSON object, got {type(env).__name__}", file=path, field=where)
    kw = env.get("env_kwargs")
    if kw is not None and not isinstance(kw, dict):
        raise ImportFormatError(f"expected a JSON object, got {type(kw).__name__}", file=path,
                                field=f"{where}.env_kwargs")
    return env


def _sparse_success(ds, n: int, block: int = 1 << 16) -> bool | None:
    """True/False when every reward is 0 or 1 (success: any 1), else None; read in blocks."""
    hit = False
    for s in range(0, n, block):
        r = np.asarray(ds[s:min(n, s + block)])
        if r.dtype.kind not in "biuf" or not np.isin(r, (0, 1)).all():
            return None
        hit = hit or bool(r.size and r.max() > 0)
    return hit


def _source(path, demo, prefix_file, rgb_camera, wrist_camera, depth_key, state_keys, fps, task, flip):
    """One demo as an EpisodeSource: its layout read and checked from the HDF5 metadata, the keys
    chosen, the metadata built; the frames are read when the source is iterated."""
    where = f"data/{demo}"
    env_args, n, shapes, extra_ds, success, cam_info = _read_layout(path, demo)
    for k, (shp, dt) in shapes.items():
        if shp[0] != n:
            raise ImportFormatError(f"{path} {demo}: obs/{k} has {shp[0]} rows, actions {n}")
        # bounded from the HDF5 metadata, before a row is read: (T, H, W[, C]) sides, bytes per frame
        check_frame_shape(shp[1:], dt.itemsize, f"{where}/obs/{k}", file=path, image_dims=2 if len(shp) >= 3 else 0)
    images = [k for k, (s, dt) in shapes.items() if len(s) == 4 and s[-1] == 3 and dt == np.uint8]
    lowdim = [k for k, (s, dt) in shapes.items() if len(s) <= 2 and k != depth_key and dt.kind in "biuf"]
    for name, key in (("rgb_camera", rgb_camera), ("wrist_camera", wrist_camera)):
        if key is not None and key not in images:
            raise ImportFormatError(f"{path} {demo}: {name} {key!r} is not one of the images {images}")
    if depth_key is not None and depth_key not in shapes:
        raise ImportFormatError(f"{path} {demo}: depth_key {depth_key!r} is not an obs key ({sorted(shapes)})")
    ref, wrist = _cameras_of(images, rgb_camera, wrist_camera)
    depth_key, depth_units = _depth_of(shapes, ref, depth_key, cam_info)
    skeys, state_names = _state_of(path, demo, shapes, lowdim, state_keys)
    key_of = {k: ("rgb" if k == ref else "wrist" if k == wrist else safe_key("image." + k)) for k in images}
    for k, (s, _) in shapes.items():
        if k not in key_of and k != depth_key and k not in lowdim and len(s) >= 3:
            key_of[k] = safe_key("obs." + k)  # e.g. raw depth buffers
    outcome: dict[str, Any] = {}
    if success is not None:
        outcome = {"success": success, "success_source": "sparse rewards"}
    meta = _meta(path, demo, env_args, fps, task, flip, state_names, skeys, key_of, depth_key, depth_units,
                 cam_info, {k: tuple(shapes[k][0][1:3]) for k in images})
    name = safe_key(f"{path.stem}_{demo}" if prefix_file else demo)

    def frames() -> Iterator[dict[str, np.ndarray]]:
        return _frames(path, demo, n, key_of, lowdim, depth_key, skeys, extra_ds, flip)

    return EpisodeSource(name=name, meta=meta, length=n, frames=frames, outcome=outcome)


def _read_layout(path, demo):
    """The demo's layout from the HDF5 metadata, checked before a row is read: the env args, the
    frame count, every obs key's (shape, dtype), the extra per-step datasets, the sparse success and
    the camera_info (None when absent)."""
    import h5py

    where = f"data/{demo}"
    with open_h5(path) as f:
        data = f["data"]
        env_args = read_env_args(data.attrs, path)
        g = data[demo]
        if not isinstance(g, h5py.Group):
            raise ImportFormatError("expected a demo group, got a dataset", file=path, field=where)
        if "actions" not in g or "obs" not in g:
            raise ImportFormatError(f"{path} {demo}: missing actions or obs")
        if not isinstance(g["actions"], h5py.Dataset) or not isinstance(g["obs"], h5py.Group):
            raise ImportFormatError("expected an actions dataset and an obs group", file=path, field=where)
        acts = g["actions"]
        n = int(acts.shape[0]) if acts.shape else 0
        check_length(n, f"{where}/actions", file=path)
        check_frame_shape(acts.shape[1:], acts.dtype.itemsize, f"{where}/actions", file=path, image_dims=0)
        shapes = {}
        for k in g["obs"].keys():
            ds = g["obs"][k]
            if not isinstance(ds, h5py.Dataset) or not ds.shape:
                raise ImportFormatError("expected a dataset with a time axis", file=path, field=f"{where}/obs/{k}")
            shapes[k] = (ds.shape, ds.dtype)
        extra_ds = {k: v for k, v in (("rewards", "reward"), ("dones", "done"), ("states", "sim_state")) if k in g}
        for k in extra_ds:
            ds = g[k]
            if not isinstance(ds, h5py.Dataset) or not ds.shape or ds.shape[0] != n:
                rows = ds.shape[0] if isinstance(ds, h5py.Dataset) and ds.shape else 0
                raise ImportFormatError(f"has {rows} rows, actions {n}", file=path, field=f"{where}/{k}")
            check_frame_shape(ds.shape[1:], ds.dtype.itemsize, f"{where}/{k}", file=path, image_dims=0)
        success = _sparse_success(g["rewards"], n) if "rewards" in g else None
        cam_info = read_camera_info(g.attrs["camera_info"], f"{path} {demo}") if "camera_info" in g.attrs else None
    return env_args, n, shapes, extra_ds, success, cam_info


def _cameras_of(images: list[str], rgb_camera: str | None, wrist_camera: str | None) -> tuple[str | None, str | None]:
    """The reference and wrist image keys: the named ones, else agentview (or the first image not on
    the hand) and the first hand camera."""

    def handy(k: str) -> bool:
        return "eye_in_hand" in k or "wrist" in k

    ref = rgb_camera or ("agentview_image" if "agentview_image" in images
                         else next((k for k in images if not handy(k)), None))
    wrist = wrist_camera or next((k for k in images if handy(k) and k != ref), None)
    return ref, wrist


def _depth_of(shapes, ref, depth_key, cam_info) -> tuple[str | None, dict[str, Any] | None]:
    """The obs key imported as metric depth (``depth_key``, or the reference camera's ``_depth`` map
    when camera_info says the file is robomimic's) and the note on its units."""
    depth_units: dict[str, Any] | None = None
    if depth_key is not None:
        depth_units = {"key": f"obs/{depth_key}", "unit": "m", "basis": "named by depth_key (taken as metres)"}
    elif ref is not None:
        cand = f"{camera_name(ref)}_depth"
        if cand in shapes:
            if cam_info is not None and shapes[cand][1].kind == "f" and shapes[cand][0][1:3] == shapes[ref][0][1:3]:
                depth_key = cand
                depth_units = {"key": f"obs/{cand}", "unit": "m", "basis": METRIC_DEPTH_BASIS}
            else:
                why = ("no camera_info: the writer is not known to be robomimic's dataset_states_to_obs"
                       if cam_info is None else f"{cand} is not a float map of the {ref} image's size")
                depth_units = {"key": f"obs/{cand}", "unit": "unknown",
                               "basis": f"{why}; kept as obs.{cand} (name it with depth_key to import it as metres)"}
    return depth_key, depth_units


def _state_of(path, demo, shapes, lowdim, state_keys) -> tuple[list[str], list[str]]:
    """The low-dimensional obs keys concatenated into ``state`` and the names of its entries."""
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
    return skeys, state_names


def _meta(path, demo, env_args, fps, task, flip, state_names, skeys, key_of, depth_key, depth_units, cam_info,
          image_sizes) -> EpisodeMeta:
    """The episode's metadata: frame rate (``fps``, else the env's control_freq, else 20), task,
    state names, where each key came from, and the cameras calibrated from camera_info."""
    env_kwargs = env_args.get("env_kwargs") or {}
    if fps is None:
        try:
            cf = env_kwargs.get("control_freq")
            fps = check_number(20.0 if cf is None else cf, "data.attrs.env_args.env_kwargs.control_freq",
                               positive=True)
        except DataError as e:
            raise ImportFormatError(e.problem, file=path, field=e.field) from None
    cameras: dict[str, CameraModel | None] = {}
    report: dict[str, dict[str, Any]] | None = None
    if cam_info is not None:
        cameras, report = cameras_from_info(cam_info, image_sizes, key_of)
    meta = EpisodeMeta(
        fps=float(fps),
        task=task or str(env_args.get("env_name", "")),
        state_names=state_names,
        source={"format": "robomimic", "src": str(path), "demo": demo,
                "env_name": env_args.get("env_name"), "state_keys": skeys,
                "keys": {v: f"obs/{k}" for k, v in key_of.items()}
                | ({"depth": f"obs/{depth_key}"} if depth_key else {}),
                "flip_vertical": bool(flip)},
        cameras=cameras)
    if report is not None:
        meta.source["camera_report"] = report
        meta.source["calibration"] = "robomimic camera_info" if cameras.get("rgb") is not None else "missing"
    if depth_units is not None:
        meta.source["depth_units"] = depth_units
    return meta


def _frames(path, demo, n, key_of, lowdim, depth_key, skeys, extra_ds, flip) -> Iterator[dict[str, np.ndarray]]:
    """The demo's frames, read block by block: images (flipped when asked), state, the low-dimensional
    obs, depth, action and the extra per-step datasets."""
    with open_h5(path) as f:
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
