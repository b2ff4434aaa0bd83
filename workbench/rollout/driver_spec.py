"""A robot driver from its command-line spec (``workbench bridge --driver SPEC``): ``sim:TASK`` (the
built-in simulator, drivers.py), ``sim:robosuite/TASK`` (robosuite_driver.py, run in
``.venv-robosuite``) or ``package.module:Factory`` (any class implementing
:class:`~workbench.rollout.drivers.RobotDriver`). Apart from drivers.py so that the drivers built on
:class:`~workbench.rollout.drivers.SimDriver` import it without a circle."""

from __future__ import annotations

import importlib
from typing import Any

from .drivers import SimDriver

def make_driver(spec: str, **kw: Any) -> Any:
    """A driver from a command-line spec: ``sim:TASK`` (the built-in simulator; ``kw`` go to
    ``make_env``), ``sim:robosuite/TASK`` (robosuite_driver.py) or ``package.module:Factory`` (called with ``kw``; must return a RobotDriver)."""
    if spec.startswith("sim:robosuite/"):  # robosuite (run in .venv-robosuite: docs/simulator.md)
        from .robosuite_driver import RobosuiteDriver

        return RobosuiteDriver(spec[len("sim:robosuite/"):], **kw)
    if spec.startswith("sim:"):
        return SimDriver(spec[4:], **kw)
    mod, sep, attr = spec.partition(":")
    if not sep or not mod or not attr:
        raise ValueError(f"driver {spec!r}: expected 'sim:TASK' or 'package.module:Factory'")
    try:
        factory = getattr(importlib.import_module(mod), attr)
    except (ImportError, AttributeError) as e:
        raise ValueError(f"driver {spec!r}: cannot import it ({e})") from None
    drv = factory(**kw)
    missing = [m for m in ("spec", "cameras", "reset", "send_action", "get_observation", "stop") if not hasattr(drv, m)]
    if missing:
        raise ValueError(f"driver {spec!r} lacks {', '.join(missing)} (see workbench.rollout.drivers.RobotDriver)")
    return drv
