"""StereoPatch: patch-aligned RGB-depth fusion for robot manipulation policies.

The library's folders follow its layers (docs/architecture.md): ``core`` (foundations), ``data``,
``envs`` and ``encoders`` (sensors, data, the simulator), ``model`` and ``heads`` (the networks),
``checkpoint``, ``evaluation`` and ``training`` (what uses a whole policy), ``study`` (grids of
cells). The modules that lived directly in ``stereopatch/`` before are still importable under their
old names for one release (``stereopatch.evaluate`` is ``stereopatch.evaluation.evaluate``, the same
module object), with a DeprecationWarning; :data:`MOVED` lists them.
"""
from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings

__version__ = "0.1.0"

MOVED: dict[str, str] = {
    "stereopatch.types": "stereopatch.core.types", "stereopatch.geometry": "stereopatch.core.geometry",
    "stereopatch.config": "stereopatch.core.config", "stereopatch.jsonsafe": "stereopatch.core.jsonsafe",
    "stereopatch.cliutil": "stereopatch.core.cliutil", "stereopatch.normalize": "stereopatch.core.normalize",
    "stereopatch.validation": "stereopatch.core.validation", "stereopatch.device": "stereopatch.core.device",
    "stereopatch.distributed": "stereopatch.core.distributed", "stereopatch.raynet": "stereopatch.core.raynet",
    "stereopatch.executor": "stereopatch.core.executor", "stereopatch.ema": "stereopatch.core.ema",
    "stereopatch.depth": "stereopatch.data.depth", "stereopatch.pointcloud": "stereopatch.data.pointcloud",
    "stereopatch.fusion": "stereopatch.model.fusion", "stereopatch.controls": "stereopatch.model.controls",
    "stereopatch.wrist": "stereopatch.model.wrist", "stereopatch.perception": "stereopatch.model.perception",
    "stereopatch.policy": "stereopatch.model.policy",
    "stereopatch.checkpoint_format": "stereopatch.checkpoint.format",
    "stereopatch.checkpoint_cli": "stereopatch.checkpoint.cli",
    "stereopatch.evaluate": "stereopatch.evaluation.evaluate", "stereopatch.eval_ray": "stereopatch.evaluation.on_ray",
    "stereopatch.eval_results": "stereopatch.evaluation.results",
    "stereopatch.eval_report": "stereopatch.evaluation.report",
    "stereopatch.controllers": "stereopatch.evaluation.controllers",
    "stereopatch.train": "stereopatch.training.train", "stereopatch.train_cli": "stereopatch.training.cli",
    "stereopatch.features": "stereopatch.training.features", "stereopatch.taskcheck": "stereopatch.training.taskcheck",
}
"""Old module path -> new module path (``stereopatch.checkpoint`` is now a package that still
answers the old module's names)."""


class _MovedModules(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds an old module path and answers it with the moved module itself (one module object under
    two names, so patching either patches both)."""

    def find_spec(self, fullname: str, path: object = None, target: object = None):  # noqa: D102
        if fullname in MOVED:
            return importlib.util.spec_from_loader(fullname, self)
        return None

    def create_module(self, spec):  # noqa: D102
        new = MOVED[spec.name]
        warnings.warn(f"{spec.name} moved to {new}; the old path goes in the next release",
                      DeprecationWarning, stacklevel=2)
        return importlib.import_module(new)

    def exec_module(self, module) -> None:  # noqa: D102
        pass  # already executed under its new name


if not any(isinstance(f, _MovedModules) for f in sys.meta_path):
    sys.meta_path.append(_MovedModules())
