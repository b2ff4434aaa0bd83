"""StereoPatch Workbench: a browser-based diagnostic workbench for RGB-D visuomotor policies."""

__version__ = "0.1.0"
