"""Exporters: native episodes -> foreign dataset formats.

    export_lerobot(episodes, out)      LeRobot v3.0 (parquet + mp4; depth profiles: native
                                       is_depth_map video, lerobot-0.4 RGB video, none)
"""

from __future__ import annotations

from .lerobot import DEPTH_CODECS, DEPTH_PROFILES, RGB_CODECS, ExportError, export_lerobot

FORMATS = ("lerobot",)

__all__ = ["DEPTH_CODECS", "DEPTH_PROFILES", "FORMATS", "RGB_CODECS", "ExportError", "export_lerobot"]
