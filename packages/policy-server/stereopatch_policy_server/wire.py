"""The protocol's wire layer (``protocol.py`` re-exports all of it): typed errors, the array codec and
msgpack frames. It imports numpy and msgpack only; see ``protocol.py`` ("Transport", "Arrays",
"Errors") for the rules it implements."""

from __future__ import annotations

import math
from typing import Any, Mapping

import msgpack
import numpy as np

ERROR_CODES = ("version_mismatch", "unauthorized", "too_large", "malformed", "unknown_type",
               "capability_missing", "policy_error", "nan_output")
FATAL_CODES = frozenset({"version_mismatch", "unauthorized"})
LOCAL_ERROR_CODES = ("connection_lost", "timeout")

ND = "__nd__"
DTYPES: dict[str, np.dtype] = {name: np.dtype(name).newbyteorder("<") for name in (
    "bool", "uint8", "int8", "uint16", "int16", "uint32", "int32", "uint64", "int64", "float16", "float32",
    "float64")}
MAX_NDIM = 8
MAX_DIM = 2 ** 31 - 1
MAX_ELEMENTS = 2 ** 40
MAX_DEPTH = 32


class ProtocolError(Exception):
    """A typed protocol error: ``code`` (one of :data:`ERROR_CODES` or :data:`LOCAL_ERROR_CODES`),
    a one-line ``message``, the request ``id`` it answers (or None) and whether it is ``fatal``."""

    def __init__(self, code: str, message: str, id: int | None = None, fatal: bool | None = None):
        message = " ".join(str(message).split()) or code
        super().__init__(f"{code}: {message}")
        self.code, self.message, self.id = code, message, id
        self.fatal = code in FATAL_CODES if fatal is None else bool(fatal)

    def to_message(self) -> dict[str, Any]:
        """The ``error`` frame of this error."""
        return error(self.code, self.message, self.id, self.fatal)


def _malformed(msg: str, id: int | None = None) -> ProtocolError:
    return ProtocolError("malformed", msg, id)


def error(code: str, message: str, id: int | None = None, fatal: bool | None = None) -> dict[str, Any]:
    return {"type": "error", "id": id, "code": code, "message": " ".join(str(message).split()),
            "fatal": code in FATAL_CODES if fatal is None else bool(fatal)}


# ----------------------------------------------------------------------------------------------
# arrays and frames


def encode_array(a: Any) -> dict[str, Any]:
    """A numpy array as the tagged map ``{"__nd__": dtype, "shape": [...], "data": bytes}``; raises
    ProtocolError (malformed) for object, string, void and complex dtypes."""
    a = np.asarray(a)
    name = a.dtype.name
    if name not in DTYPES:
        raise _malformed(f"array dtype {a.dtype} cannot travel (allowed: {', '.join(DTYPES)})")
    if a.ndim > MAX_NDIM:
        raise _malformed(f"array has {a.ndim} dimensions, at most {MAX_NDIM} travel")
    a = np.asarray(a, dtype=DTYPES[name], order="C")
    return {ND: name, "shape": [int(s) for s in a.shape], "data": a.tobytes()}


def decode_array(d: Mapping[str, Any]) -> np.ndarray:
    """The inverse of :func:`encode_array`; raises ProtocolError (malformed)."""
    if set(d) != {ND, "shape", "data"}:
        raise _malformed(f"array map must have exactly the keys {ND!r}, 'shape', 'data'; got {sorted(map(str, d))}")
    name, shape, data = d[ND], d["shape"], d["data"]
    if not isinstance(name, str) or name not in DTYPES:
        raise _malformed(f"array dtype {_short(name)} is not allowed (allowed: {', '.join(DTYPES)})")
    if (not isinstance(shape, list) or len(shape) > MAX_NDIM
            or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s <= MAX_DIM for s in shape)):
        raise _malformed(f"array shape must be a list of at most {MAX_NDIM} ints in 0..{MAX_DIM}, got {_short(shape)}")
    if math.prod(max(s, 1) for s in shape) > MAX_ELEMENTS:
        raise _malformed(f"array shape {shape} is too large")
    if not isinstance(data, bytes):
        raise _malformed(f"array data must be bin, got {type(data).__name__}")
    dt = DTYPES[name]
    n = math.prod(shape) * dt.itemsize
    if n != len(data):
        raise _malformed(f"array of {name} {shape} needs {n} bytes, the message holds {len(data)}")
    try:
        return np.frombuffer(data, dtype=dt).reshape(tuple(shape)).astype(dt.newbyteorder("="), copy=True)
    except (ValueError, MemoryError) as e:
        raise _malformed(f"array of {name} {shape} cannot be built: {e}") from None


def _short(x: Any, n: int = 60) -> str:
    r = repr(x)
    return r if len(r) <= n else r[:n] + "..."


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return encode_array(obj)
    if isinstance(obj, np.generic):
        if obj.dtype.kind in "biuf":
            return obj.item()
        raise _malformed(f"numpy scalar of dtype {obj.dtype} cannot travel")
    if isinstance(obj, tuple):
        return list(obj)
    raise _malformed(f"{type(obj).__name__} cannot travel (numbers, strings, bytes, lists, string-keyed maps "
                     "and numeric numpy arrays only)")


def pack(msg: Mapping[str, Any]) -> bytes:
    """Encode one message (a map with a string ``type``); numpy arrays become tagged maps."""
    if not isinstance(msg, Mapping) or not isinstance(msg.get("type"), str):
        raise _malformed("a message must be a map with a string 'type'")
    try:
        return msgpack.packb(dict(msg), default=_default, use_bin_type=True, strict_types=False)
    except ProtocolError:
        raise
    except (TypeError, ValueError, OverflowError) as e:
        raise _malformed(f"message cannot be encoded: {e}") from None


def _refuse_ext(code: int, data: bytes) -> Any:
    raise _malformed(f"msgpack ext type {code} is not part of the protocol")


def _walk(x: Any, depth: int) -> Any:
    if depth > MAX_DEPTH:
        raise _malformed(f"message nests deeper than {MAX_DEPTH} levels")
    if isinstance(x, dict):
        if ND in x:
            return decode_array(x)
        for k in x:
            if not isinstance(k, str):
                raise _malformed(f"map keys must be strings, got {type(k).__name__}")
        return {k: _walk(v, depth + 1) for k, v in x.items()}
    if isinstance(x, list):
        return [_walk(v, depth + 1) for v in x]
    if x is None or isinstance(x, (bool, int, float, str, bytes)):
        return x
    raise _malformed(f"value of type {type(x).__name__} is not part of the protocol")


def unpack(data: Any, max_bytes: int | None = None) -> dict[str, Any]:
    """Decode one message. The size is checked first (``too_large``, before any decoding); then it
    must be a binary msgpack map with a string ``type`` whose arrays are valid (``malformed``).
    Nothing but :class:`ProtocolError` escapes."""
    if isinstance(data, str):
        raise _malformed("text frames are not part of the protocol (send binary msgpack)")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise _malformed(f"a message must be bytes, got {type(data).__name__}")
    if max_bytes is not None and len(data) > max_bytes:
        raise ProtocolError("too_large", f"message of {len(data)} bytes exceeds the limit of {max_bytes} bytes")
    try:
        obj = msgpack.unpackb(bytes(data), raw=False, strict_map_key=False, ext_hook=_refuse_ext, use_list=True,
                              timestamp=0)
    except ProtocolError:
        raise
    except Exception as e:  # msgpack raises several unrelated types for garbage
        raise _malformed(f"not valid msgpack ({type(e).__name__})") from None
    if not isinstance(obj, dict) or not isinstance(obj.get("type"), str):
        raise _malformed("a message must be a map with a string 'type'")
    try:
        return _walk(obj, 0)
    except ProtocolError as e:
        e.id = _int_or_none(obj.get("id"))
        raise
    except Exception as e:  # a decoder bug must still read as a refused message
        raise _malformed(f"message cannot be decoded ({type(e).__name__}: {e})") from None


def _int_or_none(x: Any) -> int | None:
    return x if isinstance(x, int) and not isinstance(x, bool) else None
