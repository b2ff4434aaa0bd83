"""The one conversion of Python / numpy values to what JSON can hold.

:func:`jsonable` walks dicts, lists and tuples and returns plain ``dict`` / ``list`` / ``str`` /
``int`` / ``float`` / ``bool`` / ``None`` values:

- numpy arrays become (nested) lists, numpy scalars their Python value;
- NaN and infinities become ``None`` (JSON has no such numbers; ``json.dumps(..., allow_nan=False)``
  then never fails on a stray NaN);
- mapping keys become strings (a key must be a string, number, boolean, ``None``, enum member or
  path), tuples lists, ``pathlib`` paths strings, enum members their value, dataclass instances a
  dict of their fields;
- anything else is refused: ``TypeError`` naming its type and where it was found (``what`` and the
  key path, e.g. ``summary['cells'][3]['policy']: Foo is not JSON-serialisable``). Nothing is
  written as its ``str()``: a value JSON cannot hold is a bug to see, not text to store.

With ``numeric_arrays=True`` an array whose dtype is not boolean or numeric (strings, objects) is
refused with ``TypeError`` as well. :func:`dumps` is ``json.dumps`` of :func:`jsonable`'s result
with ``allow_nan=False``. It is the only converter of the model library and the workbench: a
writer whose data may hold numpy values, paths, NaN, enums or dataclasses passes it through here,
and no ``json.dump`` / ``json.dumps`` elsewhere brings its own (``default=``, ``cls=``;
``tests/core/test_jsonsafe.py`` checks the source).
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
from collections.abc import Mapping
from pathlib import PurePath
from typing import Any

import numpy as np


class _Refused(Exception):
    """Raised inside the walk; carries the key path (innermost first) out to :func:`jsonable`."""

    def __init__(self, why: str) -> None:
        super().__init__(why)
        self.why = why
        self.path: list[str] = []


def _refuse(x: Any) -> _Refused:
    return _Refused(f"{type(x).__name__} is not JSON-serialisable")


def _key(k: Any) -> str:
    if isinstance(k, enum.Enum):
        k = k.value
    if isinstance(k, str):
        return str(k)
    if k is None or isinstance(k, bool):
        return json.dumps(k)  # as json.dumps writes such a key: "null", "true", "false"
    if isinstance(k, (int, np.integer)):
        return str(int(k))
    if isinstance(k, (float, np.floating)):
        return json.dumps(float(k))
    if isinstance(k, PurePath):
        return str(k)
    raise _Refused(f"key {k!r} ({type(k).__name__}) is not a JSON key")


def _walk(x: Any, numeric_arrays: bool) -> Any:
    if isinstance(x, enum.Enum):
        return _walk(x.value, numeric_arrays)
    if x is None or type(x) in (bool, int, str):
        return x
    if isinstance(x, float):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, int):  # subclasses (bool cannot be subclassed): their plain value
        return int(x)
    if isinstance(x, str):
        return str(x)
    if isinstance(x, Mapping):
        out = {}
        for k, v in x.items():
            key = _key(k)  # a refused key is named at this mapping's path
            try:
                out[key] = _walk(v, numeric_arrays)
            except _Refused as e:
                e.path.append(f"[{k!r}]")
                raise
        return out
    if isinstance(x, (list, tuple)):
        items = []
        for i, v in enumerate(x):
            try:
                items.append(_walk(v, numeric_arrays))
            except _Refused as e:
                e.path.append(f"[{i}]")
                raise
        return items
    if isinstance(x, np.ndarray):
        if x.dtype.kind in "biu":
            return x.tolist()  # plain ints / bools already
        if numeric_arrays and x.dtype.kind != "f":
            raise _Refused(f"arrays must be numeric, got dtype {x.dtype}")
        return _walk(x.tolist(), numeric_arrays)
    if isinstance(x, np.generic):
        return _walk(x.item(), numeric_arrays)
    if isinstance(x, PurePath):
        return str(x)
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return _walk({f.name: getattr(x, f.name) for f in dataclasses.fields(x)}, numeric_arrays)
    raise _refuse(x)


def jsonable(x: Any, *, what: str = "value", numeric_arrays: bool = False) -> Any:
    """``x`` with every part JSON can hold as it is and the rest converted (see the module docstring);
    ``TypeError`` naming ``what``, the key path and the type of a part JSON cannot hold."""
    try:
        return _walk(x, numeric_arrays)
    except _Refused as e:
        raise TypeError(f"{what}{''.join(reversed(e.path))}: {e.why}") from None


def dumps(x: Any, *, what: str = "value", numeric_arrays: bool = False, **kw: Any) -> str:
    """``json.dumps`` of :func:`jsonable` (``x``), never writing NaN; ``kw`` go to ``json.dumps``
    (``indent``, ``sort_keys``, ...)."""
    return json.dumps(jsonable(x, what=what, numeric_arrays=numeric_arrays), allow_nan=False, **kw)
