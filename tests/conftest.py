"""Shared fixtures. Tests run on the CPU with tiny configs; keep each file to seconds."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
# the default feature cache (~/.cache/stereopatch/features) is the user's: tests that do not pass a
# cache folder write into a throw-away one (subprocesses inherit it)
os.environ["STEREOPATCH_FEATURE_CACHE"] = _features = tempfile.mkdtemp(prefix="stereopatch-test-features-")
atexit.register(shutil.rmtree, _features, ignore_errors=True)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)
