"""StereoPatch: patch-aligned RGB-depth fusion for robot manipulation policies."""

__version__ = "0.1.0"
