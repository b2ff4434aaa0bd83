"""Checking data read from files or given by a user: the error type and the value checks that the
config dataclasses, the normalisation statistics, the checkpoint reader and the episode reader share.

Every check raises :class:`DataError` (a ``ValueError``), whose message names where the value came
from (``file``), which value it is (``field``, a dotted path such as ``policy.act.d_model`` or
``action.std[0]``) and what is wrong with it (``problem``)::

    /ckpts/p1/config.json: policy.act.d_model: expected an integer, got '128' (a string)

``DataError.kind`` says what kind of failure it is, so that a caller can react without parsing
text (the HTTP API maps it to a status code): ``"invalid"`` (the content is wrong), ``"missing"``
(a file or folder is not there) or ``"not_allowed"`` (a path leads somewhere it must not go).

Callers that parse nested records catch the error of an inner record and :meth:`DataError.locate`
it (set the file, prefix the field path) before re-raising, so the outermost message names the
whole path.
"""

from __future__ import annotations

import math
import numbers
import os
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

KINDS = ("invalid", "missing", "not_allowed")


class DataError(ValueError):
    """A value read from a file or given by a user is invalid, missing or not allowed (see the
    module docstring). ``str(e)`` is ``"FILE: FIELD: PROBLEM"`` with absent parts left out."""

    kind: str = "invalid"

    def __init__(self, problem: str, *, file: str | os.PathLike | None = None, field: str | None = None,
                 kind: str | None = None):
        if kind is not None:
            if kind not in KINDS:
                raise ValueError(f"DataError kind must be one of {KINDS}, got {kind!r}")
            self.kind = kind
        self.problem = str(problem)
        self.file = None if file is None else str(file)
        self.field = field
        super().__init__(self.message)

    @property
    def message(self) -> str:
        return ": ".join(p for p in (self.file, self.field, self.problem) if p)

    def locate(self, *, file: str | os.PathLike | None = None, prefix: str | None = None) -> "DataError":
        """Set the file (when not set yet) and prefix the field path; returns ``self`` to re-raise."""
        if file is not None and self.file is None:
            self.file = str(file)
        if prefix:
            self.field = prefix if not self.field else (
                f"{prefix}{self.field}" if self.field.startswith("[") else f"{prefix}.{self.field}")
        self.args = (self.message,)
        return self

    def __str__(self) -> str:
        return self.args[0] if self.args else self.message


# ----------------------------------------------------------------------------------------------
# describing values in messages


def shown(v: Any, limit: int = 60) -> str:
    """A short description of ``v`` for an error message: its repr (shortened) and, when that does
    not make it obvious, its type: ``'128' (a string)``, ``[1, 2] (a list)``, ``inf``."""
    r = repr(v)
    if len(r) > limit:
        r = r[:limit - 3] + "..."
    names = {str: "a string", list: "a list", tuple: "a list", dict: "an object", bool: "a boolean"}
    t = names.get(type(v))
    if t is None and not isinstance(v, (int, float)) and v is not None:
        t = type(v).__name__
    return f"{r} ({t})" if t else r


def known(names: Iterable[Any]) -> str:
    return ", ".join(str(n) for n in names)


# ----------------------------------------------------------------------------------------------
# value checks: each returns the value in its plain Python form or raises DataError(field=where)


def check_int(v: Any, where: str, *, min: int | None = None, max: int | None = None) -> int:  # noqa: A002
    """An integer (not a boolean, not a float) in ``[min, max]``."""
    if isinstance(v, bool) or not isinstance(v, numbers.Integral):
        raise DataError(f"expected an integer, got {shown(v)}", field=where)
    v = int(v)
    if min is not None and v < min:
        raise DataError(f"must be >= {min}, got {v}", field=where)
    if max is not None and v > max:
        raise DataError(f"must be <= {max}, got {v}", field=where)
    return v


def check_number(v: Any, where: str, *, min: float | None = None, max: float | None = None,
                 positive: bool = False, below: float | None = None) -> float:  # noqa: A002
    """A finite real number (an integer is accepted) in ``[min, max]``; ``positive``: ``> 0``;
    ``below``: ``< below``."""
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        raise DataError(f"expected a number, got {shown(v)}", field=where)
    v = float(v)
    if not math.isfinite(v):
        raise DataError(f"must be finite, got {v}", field=where)
    if positive and not v > 0:
        raise DataError(f"must be > 0, got {v}", field=where)
    if min is not None and v < min:
        raise DataError(f"must be >= {min}, got {v}", field=where)
    if max is not None and v > max:
        raise DataError(f"must be <= {max}, got {v}", field=where)
    if below is not None and not v < below:
        raise DataError(f"must be < {below}, got {v}", field=where)
    return v


def check_bool(v: Any, where: str) -> bool:
    if not isinstance(v, bool):
        raise DataError(f"expected true or false, got {shown(v)}", field=where)
    return v


def check_str(v: Any, where: str, *, nonempty: bool = False) -> str:
    if not isinstance(v, str):
        raise DataError(f"expected a string, got {shown(v)}", field=where)
    if nonempty and not v:
        raise DataError("must not be empty", field=where)
    return v


def check_choice(v: Any, where: str, choices: Sequence[Any]) -> Any:
    """One of ``choices`` (compared by value and type, so ``True`` is not ``1``)."""
    if not any(v == c and type(v) is type(c) for c in choices):
        raise DataError(f"{v!r} is not a known name; known: {known(choices)}" if isinstance(v, str) else
                        f"expected one of {known(choices)}, got {shown(v)}", field=where)
    return v


def check_mapping(v: Any, where: str) -> Mapping[str, Any]:
    if not isinstance(v, Mapping):
        raise DataError(f"expected an object, got {shown(v)}", field=where)
    return v


def check_list(v: Any, where: str, *, length: int | None = None, min_length: int = 0) -> list[Any]:
    """A JSON list (a tuple is accepted) of ``length`` items (or at least ``min_length``)."""
    if not isinstance(v, (list, tuple)):
        raise DataError(f"expected a list, got {shown(v)}", field=where)
    if length is not None and len(v) != length:
        raise DataError(f"expected {length} values, got {len(v)}", field=where)
    if len(v) < min_length:
        raise DataError(f"expected at least {min_length} values, got {len(v)}", field=where)
    return list(v)


def check_numbers(v: Any, where: str, *, length: int | None = None, min_length: int = 0) -> tuple[float, ...]:
    """A list of finite numbers; the error names the first bad index (``where[i]``)."""
    items = check_list(v, where, length=length, min_length=min_length)
    return tuple(check_number(x, f"{where}[{i}]") for i, x in enumerate(items))


def check_keys(d: Mapping[str, Any], where: str | None, allowed: Iterable[str], required: Iterable[str] = ()) -> None:
    """No key outside ``allowed``; every key of ``required`` present."""
    allowed = list(allowed)
    unknown = sorted(str(k) for k in d if k not in allowed)
    if unknown:
        raise DataError(f"unknown keys {unknown}; known: {known(allowed)}", field=where)
    missing = [k for k in required if k not in d]
    if missing:
        raise DataError(f"missing {', '.join(repr(k) for k in missing)}", field=where)


# ----------------------------------------------------------------------------------------------
# paths


def expand_user(path: str | os.PathLike) -> Path:
    """``Path(path).expanduser()`` that never raises anything but DataError: a ``~name`` whose user
    does not exist (or a ``~`` without a home folder) is a ``"missing"`` DataError naming it."""
    p = Path(path)
    s = str(path)
    if not s.startswith("~"):
        return p
    try:
        return p.expanduser()
    except (RuntimeError, KeyError, OSError):
        head = s.split("/", 1)[0]
        who = f"user {head[1:]!r}" if len(head) > 1 else "the current user"
        raise DataError(f"cannot expand {head!r}: {who} has no home folder on this machine", field=None,
                        kind="missing") from None


def check_inside(path: str | os.PathLike, folder: str | os.PathLike, what: str | None = None,
                 cls: type = DataError) -> Path:
    """``path`` resolved (symlinks followed), which must lie inside ``folder`` (resolved); else
    ``cls`` (a DataError subclass) of kind ``"not_allowed"``: ``"<what> resolves to X, outside F"``
    (``what`` defaults to the path)."""
    full = Path(os.path.realpath(path))
    root = Path(os.path.realpath(folder))
    if full != root and not full.is_relative_to(root):
        raise cls(f"{what or Path(path)} resolves to {full}, outside {root}; every file read must stay inside it",
                  kind="not_allowed")
    return full
