"""The one conversion of Python / numpy values to what JSON can hold.

:func:`jsonable` walks dicts, lists and tuples and returns plain ``dict`` / ``list`` / ``str`` /
``int`` / ``float`` / ``bool`` / ``None`` values:

- numpy arrays become (nested) lists, numpy scalars their Python value;
- NaN and infinities become ``None`` (JSON has no such numbers; ``json.dumps(..., allow_nan=False)``
  then never fails on a stray NaN);
- mapping keys become strings, tuples lists, ``pathlib`` paths strings;
- anything else is handled as ``unknown`` says: ``"keep"`` returns it as it is (a web framework's own
  encoder may know it), ``"str"`` writes its ``str()``, ``"raise"`` raises ``TypeError`` naming the
  type and ``what`` it was found in (so a caller can refuse data it cannot store).

With ``numeric_arrays=True`` an array whose dtype is not boolean or numeric (strings, objects) is
refused with ``TypeError`` as well. Every JSON writer of the model library and the workbench goes
through this function.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import PurePath
from typing import Any, Literal

import numpy as np

Unknown = Literal["keep", "str", "raise"]


def jsonable(x: Any, *, unknown: Unknown = "keep", what: str = "value", numeric_arrays: bool = False) -> Any:
    """``x`` with every part JSON can hold as it is and the rest converted (see the module docstring)."""
    if x is None or isinstance(x, (bool, int, str)):
        return x
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, Mapping):
        return {str(k): jsonable(v, unknown=unknown, what=what, numeric_arrays=numeric_arrays) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v, unknown=unknown, what=what, numeric_arrays=numeric_arrays) for v in x]
    if isinstance(x, np.ndarray):
        if numeric_arrays and x.dtype.kind not in "biuf":
            raise TypeError(f"{what}: arrays must be numeric, got dtype {x.dtype}")
        return jsonable(x.tolist(), unknown=unknown, what=what)
    if isinstance(x, np.generic):
        return jsonable(x.item(), unknown=unknown, what=what)
    if isinstance(x, PurePath):
        return str(x)
    if unknown == "str":
        return str(x)
    if unknown == "raise":
        raise TypeError(f"{what}: {type(x).__name__} is not JSON-serialisable")
    return x
