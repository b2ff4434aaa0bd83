"""Exporters: native episodes -> foreign dataset formats.

    export_lerobot(episodes, out)      LeRobot v3.0 (parquet + mp4, depth as is_depth_map video)
"""

from __future__ import annotations

from .lerobot import DEPTH_CODECS, RGB_CODECS, ExportError, export_lerobot

FORMATS = ("lerobot",)

__all__ = ["DEPTH_CODECS", "FORMATS", "RGB_CODECS", "ExportError", "export_lerobot"]
