"""Importers: foreign datasets in local folders -> native episodes (stereopatch.data.store).

    import_dataset("lerobot", src, out)      LeRobot v3 (parquet + mp4, is_depth_map depth)
    import_dataset("act", src, out)          ACT / ALOHA episode_*.hdf5
    import_dataset("robomimic", src, out)    robomimic HDF5 (data/demo_N/...)

Each format module also offers ``<format>_sources(src, ...)`` yielding EpisodeSource records
(name, meta, length, lazy frame iterator) for callers that want frames without writing them.
Missing calibration is accepted: the manifest then records camera None and
``source.calibration = "missing"`` (no point cloud; everything else works).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

from .common import EpisodeSource, ImportFormatError, load_calibration, write_sources

FORMATS = ("lerobot", "act", "robomimic")


def sources(fmt: str, src: str | os.PathLike, episodes: Sequence[int] | None = None,
            **options: Any) -> Iterator[EpisodeSource]:
    """EpisodeSource records of a dataset in format ``fmt`` (options: see each format module)."""
    if fmt == "lerobot":
        from .lerobot import lerobot_sources as fn
    elif fmt == "act":
        from .act import act_sources as fn
    elif fmt == "robomimic":
        from .robomimic import robomimic_sources as fn
    else:
        raise ImportFormatError(f"unknown dataset format {fmt!r} (known: {', '.join(FORMATS)})")
    import inspect

    known = set(inspect.signature(fn).parameters) - {"src", "episodes", "options"}
    if fmt == "lerobot":
        from .lerobot import LeRobotDataset

        known |= set(inspect.signature(LeRobotDataset).parameters) - {"root"}
    unknown = sorted(set(options) - known)
    if unknown:
        raise ImportFormatError(f"options {unknown} do not apply to {fmt} (known: {sorted(known)})")
    return fn(Path(src), episodes, **options)


def import_dataset(fmt: str, src: str | os.PathLike, out: str | os.PathLike, *,
                   episodes: Sequence[int] | None = None, calibration: str | os.PathLike | None = None,
                   overwrite: bool = False, task: str | None = None,
                   progress: Callable[[EpisodeSource, Path], None] | None = None,
                   **options: Any) -> list[Path]:
    """Convert the dataset at ``src`` into native episodes under ``out``; returns their folders.

    ``calibration``: a JSON file of cameras (see ``load_calibration``) applied to every episode.
    ``task`` overrides the task text. Other options go to the format's reader."""
    if not Path(src).exists():
        raise ImportFormatError(f"source {src} does not exist")
    cams = load_calibration(calibration)
    return write_sources(sources(fmt, src, episodes, **options), out, cameras=cams,
                         overwrite=overwrite, task=task, progress=progress)


__all__ = ["FORMATS", "EpisodeSource", "ImportFormatError", "import_dataset", "load_calibration",
           "sources", "write_sources"]
