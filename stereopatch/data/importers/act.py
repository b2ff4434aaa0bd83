"""ACT / ALOHA ``episode_*.hdf5`` files from a local folder -> native episodes.

Layout read (one file per episode)::

    /observations/images/<cam>   (T, H, W, 3) uint8, or (T, L) uint8 encoded JPEG/PNG rows when
                                 the file's ``compress`` attribute is set (ALOHA's real-robot
                                 recorder; rows are zero padded, decoding ignores the padding)
    /observations/qpos           (T, S) joint positions      -> state
    /observations/qvel, effort   (T, S) optional             -> extra keys qvel, effort
    /action                      (T, A)                      -> action

ACT records at 50 Hz (DT = 0.02 s) and has no depth, task text or calibration; ``fps`` and
``task`` can be given. Camera names containing "wrist" become the wrist image, the reference
image is ``rgb_camera`` (default: ``top`` if present, else the first other camera); every other
camera is kept as ``image.<cam>``. ALOHA encodes RGB arrays directly, so decoded compressed
images keep RGB order.

As in every importer, shapes are bounded from the HDF5 metadata (``MAX_IMAGE_SIDE``,
``MAX_FRAME_BYTES``, and each encoded image's header) before anything is read, and episodes of 0
frames are refused.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from stereopatch.core.validation import DataError, check_number
from ..episode_format import EpisodeMeta
from .common import (EpisodeSource, ImportFormatError, check_frame_shape, check_length, decode_image_bytes, h5_blocks,
                     numeric_key_order, open_h5, safe_key)

ACT_FPS = 50.0


def _episode_files(src: Path) -> list[Path]:
    if src.is_file():
        return [src]
    if not src.is_dir():
        raise ImportFormatError(f"ACT source {src} does not exist")
    files = numeric_key_order(str(p) for p in src.glob("episode_*.hdf5"))
    if not files:
        raise ImportFormatError(f"{src}: no episode_*.hdf5 files")
    return [Path(p) for p in files]


def act_sources(src: str | Path, episodes: Sequence[int] | None = None, *, rgb_camera: str | None = None,
                wrist_camera: str | None = None, fps: float | None = None,
                task: str | None = None) -> Iterator[EpisodeSource]:
    """EpisodeSource records for the ACT episode files in ``src`` (``episodes``: positions in the
    sorted file list, e.g. [0, 2])."""
    import h5py

    files = _episode_files(Path(src))
    if fps is not None:
        try:
            fps = check_number(fps, "fps", positive=True)
        except DataError as e:
            raise ImportFormatError(e.problem, field=e.field) from None
    if episodes is not None:
        bad = [i for i in episodes if not 0 <= int(i) < len(files)]
        if bad:
            raise ImportFormatError(f"episodes {bad} out of range: {src} holds {len(files)} episode files")
        files = [files[int(i)] for i in episodes]
    for path in files:
        with open_h5(path) as f:
            try:
                qpos = f["observations/qpos"]
                action = f["action"]
                images = f["observations/images"]
                cams = sorted(images.keys())
            except (KeyError, AttributeError, TypeError) as e:
                raise ImportFormatError(f"{path}: not an ACT episode file (missing {e})") from None
            extras = [k for k in ("qvel", "effort") if k in f["observations"]]
            sets = {"action": action, "observations/qpos": qpos,
                    **{f"observations/{k}": f[f"observations/{k}"] for k in extras},
                    **{f"observations/images/{c}": images[c] for c in cams}}
            for where, ds in sets.items():
                if not isinstance(ds, h5py.Dataset) or not ds.shape:
                    raise ImportFormatError("expected a dataset with a time axis", file=path, field=where)
            n = int(action.shape[0])
            check_length(n, "action", file=path)
            compressed = bool(f.attrs.get("compress", False))
            for where, ds in sets.items():
                if ds.shape[0] != n:
                    raise ImportFormatError(f"{path}: {where.split('/')[-1]} has {ds.shape[0]} rows, action {n}")
                image = where.startswith("observations/images/") and not compressed
                check_frame_shape(ds.shape[1:], ds.dtype.itemsize, where, file=path, image_dims=2 if image else 0)
            sim = bool(f.attrs.get("sim", False))
        if not cams:
            raise ImportFormatError(f"{path}: no cameras under /observations/images")
        for name, cam in (("rgb_camera", rgb_camera), ("wrist_camera", wrist_camera)):
            if cam is not None and cam not in cams:
                raise ImportFormatError(f"{path}: {name} {cam!r} is not one of the cameras {cams}")
        wrist = wrist_camera or next((c for c in cams if "wrist" in c.lower()), None)
        others = [c for c in cams if c != wrist]
        ref = rgb_camera or ("top" if "top" in others else (others[0] if others else None))
        key_of = {c: ("rgb" if c == ref else "wrist" if c == wrist else safe_key("image." + c)) for c in cams}
        meta = EpisodeMeta(fps=float(fps or ACT_FPS), task=task or "",
                           source={"format": "act", "src": str(path), "sim": sim,
                                   "keys": {v: f"observations/images/{k}" for k, v in key_of.items()}})
        yield EpisodeSource(name=safe_key(path.stem), meta=meta, length=n,
                            frames=_frames_fn(path, n, key_of, compressed, extras))


def _frames_fn(path: Path, n: int, key_of: dict[str, str], compressed: bool, extras: list[str]):
    def frames() -> Iterator[dict[str, np.ndarray]]:
        with open_h5(path) as f:
            images = f["observations/images"]
            iters: dict[str, Any] = {}
            for cam, key in key_of.items():
                ds = images[cam]
                if ds.shape[0] != n:
                    raise ImportFormatError(f"{path}: camera {cam} has {ds.shape[0]} frames, action {n}")
                if not compressed and (ds.ndim != 4 or ds.shape[-1] != 3):
                    raise ImportFormatError(f"{path}: camera {cam} is {ds.shape}, expected (T, H, W, 3) "
                                            "(or set the file's compress attribute for encoded rows)")
                iters[key] = (cam, h5_blocks(ds, n))
            vec = {"state": h5_blocks(f["observations/qpos"], n), "action": h5_blocks(f["action"], n)}
            for k in extras:
                vec[k] = h5_blocks(f[f"observations/{k}"], n)
            for _ in range(n):
                frame: dict[str, np.ndarray] = {}
                for key, (cam, it) in iters.items():
                    row = next(it)
                    frame[key] = (decode_image_bytes(row, f"observations/images/{cam}", file=path)
                                  if compressed else row)
                for key, it in vec.items():
                    frame[key] = next(it)
                yield frame

    return frames
