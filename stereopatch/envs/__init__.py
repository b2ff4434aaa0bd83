"""Environments: the Env protocol (``base``), the built-in MuJoCo tabletop tasks (``tasks``), their
scripted experts (``experts``) and demonstration collection (``collect``).

``make_env`` and ``make_expert`` are imported lazily so that ``import stereopatch.envs.base`` does
not import mujoco.
"""

from __future__ import annotations

from typing import Any

from .base import Env, EnvSpec, StepInfo

__all__ = ["Env", "EnvSpec", "StepInfo", "make_env", "make_expert", "TASKS"]


def __getattr__(name: str) -> Any:
    if name in ("make_env", "TASKS"):
        from . import tasks

        return getattr(tasks, name)
    if name == "make_expert":
        from .experts import make_expert

        return make_expert
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
