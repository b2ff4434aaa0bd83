"""What every importer shares: the episode source record, calibration files, the write loop, and
the bounds every importer checks before it allocates anything for a frame.

Limits (checked from metadata -- an HDF5 dataset's shape, a LeRobot feature's ``shape``, a video
stream's header, an encoded image's header -- before any pixel is read or decoded):

    MAX_IMAGE_SIDE   4096 pixels: the largest height or width of an image, depth map or video
    MAX_FRAME_BYTES  256 MiB: the largest size of one array of one frame (any key)

Anything larger, an image with a zero side, and an episode of 0 frames are refused with an
:class:`ImportFormatError` naming the file, the field and the problem.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from stereopatch.core.types import CameraModel
from stereopatch.core.validation import DataError
from ..episode_format import EpisodeMeta, PathEscapeError
from ..store import EpisodeWriter

MAX_IMAGE_SIDE = 4096
MAX_FRAME_BYTES = 256 * 2**20
READ_BLOCK_BYTES = 64 * 2**20  # h5_blocks reads at most this much (or one row) per I/O call


class ImportFormatError(DataError):
    """The source dataset does not have the layout its format promises, or holds values no episode
    can be made of; the message says where (a :class:`DataError`: ``file``, ``field``, ``problem``)."""


def check_frame_shape(shape: Iterable[int], itemsize: int, what: str, *, file: Any = None,
                      image_dims: int = 2) -> tuple[int, ...]:
    """Refuse a per-frame array shape before anything of that size is allocated: an image whose
    first ``image_dims`` sides are 0 or above MAX_IMAGE_SIDE, or more than MAX_FRAME_BYTES per
    frame. ``shape`` is one frame's (no time axis); returns it as ints."""
    try:
        shp = tuple(int(s) for s in shape)
    except (TypeError, ValueError):
        raise ImportFormatError(f"shape {shape!r} is not a list of integers", file=file, field=what) from None
    if any(s < 0 for s in shp):
        raise ImportFormatError(f"shape {list(shp)} has a negative side", file=file, field=what)
    sides = shp[:image_dims]
    if image_dims and len(shp) >= image_dims:
        if any(s == 0 for s in sides):
            raise ImportFormatError(f"image of {' x '.join(map(str, sides))} pixels is empty", file=file, field=what)
        if any(s > MAX_IMAGE_SIDE for s in sides):
            raise ImportFormatError(f"image of {' x '.join(map(str, sides))} pixels exceeds the limit of "
                                    f"{MAX_IMAGE_SIDE} pixels per side", file=file, field=what)
    nbytes = int(np.prod(shp, dtype=np.float64)) * int(itemsize) if shp else int(itemsize)
    if nbytes > MAX_FRAME_BYTES:
        raise ImportFormatError(f"one frame of shape {list(shp)} holds {nbytes / 2**20:.0f} MiB, over the limit "
                                f"of {MAX_FRAME_BYTES // 2**20} MiB per frame", file=file, field=what)
    return shp


def check_length(n: int, what: str, *, file: Any = None) -> int:
    """An episode must hold at least one frame."""
    if n <= 0:
        raise ImportFormatError("the episode holds 0 frames (nothing to import)", file=file, field=what)
    return n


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
    ``camera None`` and ``source.calibration = "missing"``. A source refused while its frames
    are written (an ImportFormatError) leaves no episode folder behind."""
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
        w = None
        try:
            with EpisodeWriter(path, meta, flush_every=flush_every, overwrite=overwrite) as w:
                for frame in src.frames():
                    w.append(frame)
                if len(w) != src.length:
                    raise ImportFormatError(f"{src.name}: the source promised {src.length} frames "
                                            f"but {len(w)} were read")
                w.close(src.outcome)
        except DataError as e:  # ImportFormatError and the store's EpisodeError (FrameError, ...)
            if w is not None:  # the folder this writer made: a refused source leaves no half episode
                shutil.rmtree(path, ignore_errors=True)
            if isinstance(e, PathEscapeError):
                raise PathEscapeError(f"importing {src.name}: {e}") from e
            raise ImportFormatError(f"importing {src.name}: {e}", kind=e.kind) from e
        written.append(path)
        if progress is not None:
            progress(src, path)
    return written


def open_h5(path: Path):
    """``h5py.File(path, "r")``; a file HDF5 cannot open is an ImportFormatError naming it."""
    import h5py

    try:
        return h5py.File(path, "r")
    except OSError as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ImportFormatError(f"not a readable HDF5 file ({first})", file=path) from None


def h5_blocks(ds, n: int, block: int = 32) -> Iterator[np.ndarray]:
    """Rows of an HDF5 dataset one at a time, read ``block`` rows per I/O call (fewer when that
    would exceed READ_BLOCK_BYTES). A dataset of fewer than ``n`` rows is an ImportFormatError."""
    if not ds.shape or ds.shape[0] < n:
        raise ImportFormatError(f"holds {ds.shape[0] if ds.shape else 0} rows, the episode {n}",
                                file=getattr(ds.file, "filename", None), field=ds.name)
    row_bytes = int(np.prod(ds.shape[1:], dtype=np.float64)) * ds.dtype.itemsize
    block = max(1, min(block, READ_BLOCK_BYTES // max(row_bytes, 1)))
    for s in range(0, n, block):
        chunk = ds[s:min(n, s + block)]
        yield from chunk


def encoded_image_size(buf: bytes) -> tuple[int, int] | None:
    """(height, width) from the header of a PNG, JPEG or TIFF image, or None if ``buf`` is none of
    them (read without decoding a pixel)."""
    b = bytes(buf[:8])
    if b.startswith(b"\x89PNG\r\n\x1a\n"):
        if len(buf) < 24 or bytes(buf[12:16]) != b"IHDR":
            return (0, 0)
        return int.from_bytes(buf[20:24], "big"), int.from_bytes(buf[16:20], "big")
    if b.startswith(b"\xff\xd8"):
        i, L = 2, len(buf)
        while i + 4 <= L:
            if buf[i] != 0xFF:
                return (0, 0)
            m = buf[i + 1]
            if m == 0xFF:  # fill byte
                i += 1
                continue
            if m in (0xD8, 0x01) or 0xD0 <= m <= 0xD7:
                i += 2
                continue
            seg = int.from_bytes(buf[i + 2:i + 4], "big")
            if 0xC0 <= m <= 0xCF and m not in (0xC4, 0xC8, 0xCC):
                if i + 9 > L:
                    return (0, 0)
                return int.from_bytes(buf[i + 5:i + 7], "big"), int.from_bytes(buf[i + 7:i + 9], "big")
            if m in (0xD9, 0xDA) or seg < 2:  # end of image / start of scan before any frame header
                return (0, 0)
            i += 2 + seg
        return (0, 0)
    if b[:4] in (b"II*\x00", b"MM\x00*"):
        order = "little" if b[:2] == b"II" else "big"
        try:
            off = int.from_bytes(buf[4:8], order)
            count = int.from_bytes(buf[off:off + 2], order)
            size: dict[int, int] = {}
            for k in range(count):
                e = off + 2 + 12 * k
                tag, typ = int.from_bytes(buf[e:e + 2], order), int.from_bytes(buf[e + 2:e + 4], order)
                if tag in (256, 257):
                    w = 2 if typ == 3 else 4
                    size[tag] = int.from_bytes(buf[e + 8:e + 8 + w], order)
            return size.get(257, 0), size.get(256, 0)
        except (IndexError, ValueError):
            return (0, 0)
    return None


def decode_image_bytes(buf: bytes | np.ndarray, what: str, *, file: Any = None) -> np.ndarray:
    """An encoded image (PNG/JPEG/TIFF, as OpenCV reads it) -> array; colour images come back in the
    channel order they were encoded from (the caller knows whether that was RGB or BGR).

    The size in the image's header is checked against MAX_IMAGE_SIDE before it is decoded; other
    encodings (whose header is not read here) are refused."""
    import cv2

    if isinstance(buf, np.ndarray):
        arr = buf.astype(np.uint8, copy=False).ravel()
    elif isinstance(buf, (bytes, bytearray, memoryview)):
        arr = np.frombuffer(bytes(buf), np.uint8)
    else:
        raise ImportFormatError(f"expected encoded image bytes, got {type(buf).__name__}", file=file, field=what)
    hw = encoded_image_size(arr.tobytes()[:65536] if arr.size > 65536 else arr.tobytes())
    if hw is None:
        raise ImportFormatError("the stored image is not PNG, JPEG or TIFF (the encodings read)", file=file, field=what)
    if 0 in hw:
        raise ImportFormatError("the stored image has no readable size in its header (damaged or empty)",
                                file=file, field=what)
    check_frame_shape(hw, 1, what, file=file)
    img = cv2.imdecode(arr, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ImportFormatError("cannot decode the stored image bytes", file=file, field=what)
    check_frame_shape(img.shape, img.dtype.itemsize, what, file=file)
    return img


def numeric_key_order(names: Iterable[str]) -> list[str]:
    """Sort names like demo_2, demo_10 by their trailing number (then by name)."""
    def k(s: str):
        m = re.search(r"(\d+)$", Path(s).stem)
        return (int(m.group(1)) if m else -1, s)
    return sorted(names, key=k)
