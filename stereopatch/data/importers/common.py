"""What every importer shares: the episode source record, calibration files, the write loop."""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from ...types import CameraModel
from ..episode_format import EpisodeError, EpisodeMeta
from ..store import EpisodeWriter


class ImportFormatError(ValueError):
    """The source dataset does not have the layout its format promises; the message says where."""


@dataclass
class EpisodeSource:
    """One episode of a foreign dataset, ready to be written as a native episode.

    name     folder name of the native episode
    meta     fps, task, names, provenance, cameras the source records (a calibration file
             replaces them)
    length   number of frames
    frames   callable returning an iterator of frame dicts (store.py's keys), read lazily
    outcome  success / milestones / failure_class as far as the source records them
    """

    name: str
    meta: EpisodeMeta
    length: int
    frames: Callable[[], Iterator[dict[str, np.ndarray]]]
    outcome: dict[str, Any] = field(default_factory=dict)


def safe_key(name: str) -> str:
    """A frame key (letters, digits, '_', '.', '-') for a foreign feature name."""
    key = re.sub(r"[^A-Za-z0-9_.\-]", "_", str(name)).strip("._-") or "feature"
    if not key[0].isalnum():
        key = "f" + key
    return key[:120]


def load_calibration(path: str | os.PathLike | None) -> dict[str, CameraModel | None]:
    """Cameras from a JSON file: ``{"rgb": {K, T_world_from_cam, width, height}, "wrist": ...}``
    (a single camera dict is taken as the ``rgb`` camera). None -> no calibration."""
    if path is None:
        return {}
    p = Path(path)
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ImportFormatError(f"calibration file {p} does not exist") from None
    except json.JSONDecodeError as e:
        raise ImportFormatError(f"calibration file {p} is not valid JSON ({e})") from None
    if isinstance(d, dict) and "K" in d:
        d = {"rgb": d}
    if not isinstance(d, dict):
        raise ImportFormatError(f"calibration file {p}: expected an object keyed by image name")
    try:
        return {str(k): (CameraModel.from_dict(v) if v is not None else None) for k, v in d.items()}
    except (ValueError, TypeError) as e:
        raise ImportFormatError(f"calibration file {p}: {e}") from None


def write_sources(sources: Iterable[EpisodeSource], out: str | os.PathLike, *,
                  cameras: dict[str, CameraModel | None] | None = None, overwrite: bool = False,
                  task: str | None = None, flush_every: int = 64,
                  progress: Callable[[EpisodeSource, Path], None] | None = None) -> list[Path]:
    """Write each source as a native episode ``out/<name>``; returns the episode folders.

    ``cameras`` (from ``load_calibration``) calibrate the episodes and replace any calibration the
    source records (``source.calibration = "provided"``); without them the source's own cameras
    stay (``source.calibration`` as the importer set it), and with none the manifest records
    ``camera None`` and ``source.calibration = "missing"``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for src in sources:
        meta = src.meta
        cams = dict(cameras or {})
        if cams:
            meta.cameras = {"rgb": cams.get("rgb"), **{k: v for k, v in cams.items() if k != "rgb"}}
            meta.source["calibration"] = "provided" if cams.get("rgb") is not None else "missing"
        else:
            own = dict(meta.cameras)
            meta.cameras = {"rgb": own.get("rgb"), **{k: v for k, v in own.items() if k != "rgb"}}
            if own.get("rgb") is None:
                meta.source["calibration"] = "missing"
            else:
                meta.source.setdefault("calibration", "source")
        if task:
            meta.task = task
        path = out / src.name
        try:
            with EpisodeWriter(path, meta, flush_every=flush_every, overwrite=overwrite) as w:
                for frame in src.frames():
                    w.append(frame)
                if len(w) != src.length:
                    raise ImportFormatError(f"{src.name}: the source promised {src.length} frames "
                                            f"but {len(w)} were read")
                w.close(src.outcome)
        except (EpisodeError, ImportFormatError) as e:
            raise ImportFormatError(f"importing {src.name}: {e}") from e
        written.append(path)
        if progress is not None:
            progress(src, path)
    return written


def h5_blocks(ds, n: int, block: int = 32) -> Iterator[np.ndarray]:
    """Rows of an HDF5 dataset one at a time, read ``block`` rows per I/O call."""
    for s in range(0, n, block):
        chunk = ds[s:min(n, s + block)]
        yield from chunk


def decode_image_bytes(buf: bytes | np.ndarray, what: str) -> np.ndarray:
    """An encoded image (PNG/JPEG, as OpenCV reads it) -> array; colour images come back in the
    channel order they were encoded from (the caller knows whether that was RGB or BGR)."""
    import cv2

    arr = np.frombuffer(bytes(buf), np.uint8) if not isinstance(buf, np.ndarray) else buf.astype(np.uint8).ravel()
    img = cv2.imdecode(arr, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ImportFormatError(f"{what}: cannot decode the stored image bytes")
    return img


def numeric_key_order(names: Iterable[str]) -> list[str]:
    """Sort names like demo_2, demo_10 by their trailing number (then by name)."""
    def k(s: str):
        m = re.search(r"(\d+)$", Path(s).stem)
        return (int(m.group(1)) if m else -1, s)
    return sorted(names, key=k)
