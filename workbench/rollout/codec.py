"""Wire encoding of the robot bridge: msgpack frames carrying numpy arrays (docs/rollout.md).

A frame is one WebSocket *binary* message holding one msgpack map with a string ``"type"``.
Values are plain msgpack (nil, bool, int, float, str, bin, array, map with string keys) plus one
tagged map for numpy arrays::

    {"__nd__": "float32", "shape": [160, 320], "data": <bin: little-endian C-order bytes>}

Only the dtypes in ``DTYPES`` travel; object, string, void and big-endian arrays never do (the
encoder converts byte order, the decoder refuses anything else). The decoder checks that the byte
count equals ``prod(shape) * itemsize``, that every dimension is at most ``MAX_DIM`` and the product
of the non-zero ones at most ``MAX_ELEMENTS`` (so an empty array cannot claim an absurd shape), and
that a frame stays within ``max_bytes``; msgpack ext types (including msgpack timestamps) are
refused. Every problem is a :class:`CodecError`, nothing else escapes ``unpack``. No pickle is
involved anywhere.

Cameras travel as plain maps (``CameraModel.to_dict``: ``K`` 3x3 and ``T_world_from_cam`` 4x4 as
nested lists, ``width``, ``height``), observations and step results as the maps described by
``encode_observation`` / ``encode_info``.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

from stereopatch.envs.base import StepInfo
from stereopatch.core.types import CameraModel, Observation

ND = "__nd__"
DTYPES: dict[str, np.dtype] = {name: np.dtype(name).newbyteorder("<") for name in (
    "bool", "uint8", "int8", "uint16", "int16", "uint32", "int32", "uint64", "int64", "float16", "float32",
    "float64")}
MAX_NDIM = 8
MAX_DIM = 2 ** 31 - 1  # one dimension
MAX_ELEMENTS = 2 ** 40  # product of the non-zero dimensions (zero-size arrays included)
MAX_DEPTH = 32  # nesting of maps/lists in one frame


class CodecError(ValueError):
    """A frame cannot be encoded or is not a valid bridge frame (the message says why)."""


# ----------------------------------------------------------------------------------------------
# arrays


def encode_array(a: np.ndarray) -> dict[str, Any]:
    """A numpy array as the tagged map ``{"__nd__": dtype, "shape": [...], "data": bytes}``."""
    a = np.asarray(a)
    name = a.dtype.name
    if name not in DTYPES:
        raise CodecError(f"array dtype {a.dtype} cannot travel over the bridge (allowed: {', '.join(DTYPES)})")
    if a.ndim > MAX_NDIM:
        raise CodecError(f"array has {a.ndim} dimensions, at most {MAX_NDIM} travel")
    a = np.asarray(a, dtype=DTYPES[name], order="C")  # (ascontiguousarray would make 0-d arrays 1-d)
    return {ND: name, "shape": [int(s) for s in a.shape], "data": a.tobytes()}


def decode_array(d: dict[str, Any], max_bytes: int | None = None) -> np.ndarray:
    """The inverse of ``encode_array``; raises CodecError for anything malformed."""
    if set(d) != {ND, "shape", "data"}:
        raise CodecError(f"array map must have exactly the keys {ND!r}, 'shape', 'data'; got {sorted(map(str, d))}")
    name, shape, data = d[ND], d["shape"], d["data"]
    if not isinstance(name, str) or name not in DTYPES:
        raise CodecError(f"array dtype {name!r} is not allowed (allowed: {', '.join(DTYPES)})")
    if (not isinstance(shape, list) or len(shape) > MAX_NDIM
            or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s <= MAX_DIM for s in shape)):
        raise CodecError(f"array shape must be a list of at most {MAX_NDIM} ints in 0..{MAX_DIM}, "
                         f"got {_short(shape)}")
    if math.prod(max(s, 1) for s in shape) > MAX_ELEMENTS:
        raise CodecError(f"array shape {shape} is too large (the non-zero dimensions multiply to more than "
                         f"{MAX_ELEMENTS})")
    if not isinstance(data, bytes):
        raise CodecError(f"array data must be bin, got {type(data).__name__}")
    dt = DTYPES[name]
    n = math.prod(shape) * dt.itemsize
    if n != len(data):
        raise CodecError(f"array of {name} {shape} needs {n} bytes, the frame holds {len(data)}")
    if max_bytes is not None and n > max_bytes:
        raise CodecError(f"array of {n} bytes exceeds the limit of {max_bytes}")
    try:  # copy: a writable array that does not pin the frame buffer
        return np.frombuffer(data, dtype=dt).reshape(tuple(shape)).astype(dt.newbyteorder("="), copy=True)
    except (ValueError, MemoryError) as e:  # numpy's own limits, should the checks above ever miss one
        raise CodecError(f"array of {name} {shape} cannot be built: {e}") from None


def _short(x: Any, n: int = 80) -> str:
    r = repr(x)
    return r if len(r) <= n else r[:n] + "..."


# ----------------------------------------------------------------------------------------------
# frames


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return encode_array(obj)
    if isinstance(obj, np.generic):
        if obj.dtype.kind in "biuf":
            return obj.item()
        raise CodecError(f"numpy scalar of dtype {obj.dtype} cannot travel over the bridge")
    if isinstance(obj, CameraModel):
        return obj.to_dict()
    raise CodecError(f"{type(obj).__name__} cannot travel over the bridge (numbers, strings, bytes, lists, "
                     "string-keyed maps and numeric numpy arrays only)")


def pack(msg: dict[str, Any]) -> bytes:
    """Encode one frame (a dict with a string ``type``)."""
    if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
        raise CodecError("a frame must be a map with a string 'type'")
    try:
        return msgpack.packb(msg, default=_default, use_bin_type=True, strict_types=False)
    except CodecError:
        raise
    except (TypeError, ValueError, OverflowError) as e:
        raise CodecError(f"frame cannot be encoded: {e}") from None


def _refuse_ext(code: int, data: bytes) -> Any:
    raise CodecError(f"msgpack ext type {code} is not part of the bridge protocol")


def _walk(x: Any, depth: int, max_bytes: int | None) -> Any:
    if depth > MAX_DEPTH:
        raise CodecError(f"frame nests deeper than {MAX_DEPTH} levels")
    if isinstance(x, dict):
        if ND in x:
            return decode_array(x, max_bytes)
        for k in x:
            if not isinstance(k, str):
                raise CodecError(f"map keys must be strings, got {type(k).__name__}")
        return {k: _walk(v, depth + 1, max_bytes) for k, v in x.items()}
    if isinstance(x, list):
        return [_walk(v, depth + 1, max_bytes) for v in x]
    if x is None or isinstance(x, (bool, int, float, str, bytes)):
        return x
    raise CodecError(f"value of type {type(x).__name__} is not part of the bridge protocol")


def unpack(data: Any, max_bytes: int | None = None) -> dict[str, Any]:
    """Decode one frame; raises CodecError unless it is a binary msgpack map with a string
    ``type`` whose arrays are all valid."""
    if isinstance(data, str):
        raise CodecError("text frames are not part of the bridge protocol (send binary msgpack)")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CodecError(f"frame must be bytes, got {type(data).__name__}")
    if max_bytes is not None and len(data) > max_bytes:
        raise CodecError(f"frame of {len(data)} bytes exceeds the limit of {max_bytes}")
    try:
        # object_hook stays off: arrays are decoded by the walk, which also checks every value type
        obj = msgpack.unpackb(bytes(data), raw=False, strict_map_key=False, ext_hook=_refuse_ext, use_list=True,
                              timestamp=0)
    except CodecError:
        raise
    except Exception as e:  # msgpack raises several unrelated types for garbage
        raise CodecError(f"frame is not valid msgpack ({type(e).__name__}: {e})") from None
    if not isinstance(obj, dict) or not isinstance(obj.get("type"), str):
        raise CodecError("a frame must be a map with a string 'type'")
    try:
        return _walk(obj, 0, max_bytes)
    except CodecError:
        raise
    except Exception as e:  # a decoder bug must still read as a refused frame, never escape
        raise CodecError(f"frame cannot be decoded ({type(e).__name__}: {e})") from None


# ----------------------------------------------------------------------------------------------
# observations and step results


def _plain(x: Any, cameras: dict[str, Any], key: str = "") -> Any:
    """Extras to wire values: CameraModels go to ``cameras`` (``camera_<name>`` -> ``<name>``),
    tuples become lists, values that cannot travel are dropped."""
    if isinstance(x, CameraModel):
        return None
    if isinstance(x, dict):
        out = {}
        for k, v in x.items():
            if isinstance(v, CameraModel):
                name = str(k)[len("camera_"):] if str(k).startswith("camera_") else str(k)
                cameras[name] = v.to_dict()
                continue
            pv = _plain(v, cameras, str(k))
            if pv is not _DROP:
                out[str(k)] = pv
        return out
    if isinstance(x, (list, tuple)):
        return [v for v in (_plain(v, cameras) for v in x) if v is not _DROP]
    if isinstance(x, np.ndarray):
        return x if x.dtype.name in DTYPES else _DROP
    if isinstance(x, np.generic):
        return x.item() if x.dtype.kind in "biuf" else _DROP
    if x is None or isinstance(x, (bool, int, float, str, bytes)):
        return x
    return _DROP


_DROP = object()


def encode_observation(obs: Observation) -> dict[str, Any]:
    """An Observation as a wire map: ``rgb``, ``depth``, ``wrist``, ``state`` (arrays),
    ``rgb_right`` (array or nil), ``timestamp`` (s), ``camera`` (the reference camera map or nil),
    ``cameras`` (other cameras by name, from ``extras["camera_<name>"]``), ``extras``."""
    cams: dict[str, Any] = {}
    extras = _plain(dict(obs.extras), cams)
    return {"rgb": obs.rgb, "depth": obs.depth, "wrist": obs.wrist, "state": obs.state,
            "rgb_right": obs.rgb_right, "timestamp": float(obs.timestamp),
            "camera": obs.camera.to_dict() if obs.camera is not None else None,
            "cameras": cams, "extras": extras}


def _camera(d: Any, what: str) -> CameraModel | None:
    if d is None:
        return None
    if not isinstance(d, dict):
        raise CodecError(f"{what} must be a camera map or nil")
    try:
        return CameraModel.from_dict(d)
    except (ValueError, TypeError) as e:
        raise CodecError(f"{what}: {e}") from None


def decode_observation(d: Any) -> Observation:
    """The inverse of ``encode_observation`` (validated: shapes and dtypes as in Observation)."""
    if not isinstance(d, dict):
        raise CodecError("observation must be a map")
    for k in ("rgb", "depth", "wrist", "state"):
        if not isinstance(d.get(k), np.ndarray):
            raise CodecError(f"observation.{k} must be an array")
    extras = d.get("extras") or {}
    if not isinstance(extras, dict):
        raise CodecError("observation.extras must be a map")
    cams = d.get("cameras") or {}
    if not isinstance(cams, dict):
        raise CodecError("observation.cameras must be a map")
    for name, c in cams.items():
        extras[f"camera_{name}"] = _camera(c, f"observation.cameras.{name}")
    right = d.get("rgb_right")
    ts = d.get("timestamp", 0.0)
    if not isinstance(ts, (int, float)) or isinstance(ts, bool):
        raise CodecError("observation.timestamp must be a number")
    obs = Observation(rgb=d["rgb"], depth=d["depth"].astype(np.float32, copy=False), wrist=d["wrist"],
                      state=d["state"].astype(np.float32, copy=False),
                      camera=_camera(d.get("camera"), "observation.camera"),
                      rgb_right=right if isinstance(right, np.ndarray) else None, timestamp=float(ts),
                      extras=extras)
    try:
        return obs.validate()
    except ValueError as e:
        raise CodecError(f"observation: {e}") from None


def encode_info(info: StepInfo) -> dict[str, Any]:
    """A StepInfo as a wire map (``success``, ``milestones``, ``failure``, ``done``, ``step``, ``extras``)."""
    return {"success": bool(info.success), "milestones": {str(k): bool(v) for k, v in info.milestones.items()},
            "failure": info.failure, "done": bool(info.done), "step": int(info.step),
            "extras": _plain(dict(info.extras), {})}


def decode_info(d: Any) -> StepInfo:
    if not isinstance(d, dict):
        raise CodecError("info must be a map")
    ms = d.get("milestones") or {}
    failure = d.get("failure")
    step = d.get("step", 0)
    if (not isinstance(ms, dict) or (failure is not None and not isinstance(failure, str))
            or not isinstance(step, int) or not isinstance(d.get("extras") or {}, dict)):
        raise CodecError("info: milestones must be a map, failure a string or nil, step an int, extras a map")
    return StepInfo(success=bool(d.get("success", False)), milestones={str(k): bool(v) for k, v in ms.items()},
                    failure=failure, done=bool(d.get("done", False)), step=int(step),
                    extras=dict(d.get("extras") or {}))
