"""Policy checkpoints: saving and loading (``store``), the on-disk format and its validation
(``format``) and ``stereopatch checkpoint`` (``cli``).

``stereopatch.checkpoint`` was one module before the library's folders followed its layers; its names
(``load_policy``, ``save_policy``, ...) are still found here for one release, read from ``store``
when first asked for, so that importing ``stereopatch.checkpoint.format`` stays light.
"""
from __future__ import annotations

from typing import Any


def __getattr__(name: str) -> Any:
    if name.startswith("__"):
        raise AttributeError(name)
    import importlib

    store = importlib.import_module("stereopatch.checkpoint.store")
    try:
        return getattr(store, name)
    except AttributeError:
        raise AttributeError(f"module 'stereopatch.checkpoint' has no attribute {name!r}") from None
