"""``stereopatch episodes info``, ``stereopatch import`` and ``stereopatch export``: the data layer's commands."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Literal, Optional

import tyro


def episodes_info(dir: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="DIR")],
                  json: bool = False) -> int:
    """List the episodes under DIR: frames, fps, cameras (calibrated or not), outcome, complete flag.

    Args:
        dir: an episode folder or a folder holding episode folders (searched recursively).
        json: print one JSON document (a list of per-episode records) instead of a table.
    """
    import json as _json

    from .store import EpisodeError, EpisodeSet

    try:
        rows = EpisodeSet(dir).summaries()
    except EpisodeError as e:
        print(f"stereopatch episodes info: {e}", file=sys.stderr)
        return 2
    for r in rows:
        if "error" not in r:
            r["calibration"] = _calibration_record(r["path"])
    if json:
        print(_json.dumps(rows, indent=1))
        return 1 if any("error" in r for r in rows) else 0
    if not rows:
        print(f"no episodes under {dir}")
        return 0
    head = f"{'episode':<28} {'frames':>6} {'fps':>5} {'status':<10} {'camera':<12} {'success':<7} {'failure':<10} task"
    print(head)
    for r in rows:
        if "error" in r:
            print(f"{r['name']:<28} ERROR: {r['error']}")
            continue
        cam = r["cameras"].get("rgb")
        cam_s = f"{cam['width']}x{cam['height']}" if cam else "uncalibrated"
        status = "complete" if r["complete"] else "incomplete"
        succ = r["outcome"].get("success")
        succ_s = "-" if succ is None else ("yes" if succ else "no")
        fail = r["outcome"].get("failure_class") or "-"
        print(f"{r['name']:<28} {r['frames']:>6} {r['fps']:>5g} {status:<10} {cam_s:<12} {succ_s:<7} "
              f"{fail:<10} {r['task']}")
        for line in _calibration_lines(r["calibration"]):
            print("    " + line)
    total = sum(r.get("frames", 0) for r in rows)
    print(f"{len(rows)} episodes, {total} frames")
    return 1 if any("error" in r for r in rows) else 0


def _calibration_record(path: str) -> dict:
    """Where an episode's calibration and depth units came from (manifest ``source``), and what
    each source camera's stored matrices are (importers' ``camera_report``)."""
    from .store import EpisodeError, read_manifest

    try:
        src = read_manifest(path).get("source") or {}
    except EpisodeError:
        return {}
    out = {k: src[k] for k in ("calibration", "depth_units") if k in src}
    if isinstance(src.get("camera_report"), dict):
        out["cameras"] = src["camera_report"]
    return out


def _calibration_lines(rec: dict) -> list[str]:
    lines = []
    for cam, r in (rec.get("cameras") or {}).items():
        target = f" -> {r['native_key']}" if r.get("native_key") else ""
        status = {"pose": "pose", "not_a_pose": "not a pose (not used to place points)",
                  "unused": "not used"}.get(r.get("status"), str(r.get("status")))
        lines.append(f"camera {cam}{target}: {status}: {r.get('why', '')}")
    du = rec.get("depth_units")
    if isinstance(du, dict):
        lines.append(f"depth: {du.get('key')} in {du.get('unit')} ({du.get('basis')})")
    return lines


def _one_line(e: BaseException) -> str:
    """An error's message on one line (a foreign library's message may span several)."""
    return " ".join(str(e).split()) or type(e).__name__


def import_episodes(
    format: Literal["lerobot", "act", "robomimic"],
    src: Path,
    out: Path,
    episodes: Optional[list[int]] = None,
    calibration: Optional[Path] = None,
    overwrite: bool = False,
    task: Optional[str] = None,
    rgb_key: Optional[str] = None,
    wrist_key: Optional[str] = None,
    depth_key: Optional[str] = None,
    fps: Optional[float] = None,
    zero_depth_code_invalid: bool = False,
    flip_vertical: bool = False,
) -> int:
    """Import a LeRobot v3, ACT or robomimic dataset from a local folder as native episodes.

    Args:
        format: the source format.
        src: the dataset folder (robomimic and ACT also accept a single .hdf5 file).
        out: folder that receives one native episode folder per source episode.
        episodes: import only these episodes (LeRobot episode_index; position for ACT/robomimic).
        calibration: JSON file of cameras ({"rgb": {K, T_world_from_cam, width, height}}); it replaces
            what the source records (robomimic camera_info). Without either, episodes are flagged
            uncalibrated (no point cloud, everything else works).
        overwrite: replace episode folders that already exist.
        task: task text for every episode (overrides what the source records).
        rgb_key: source image used as the reference rgb (LeRobot feature / ACT or robomimic camera).
        wrist_key: source image used as the wrist view.
        depth_key: source depth used as metric depth (LeRobot: default the first is_depth_map
            feature; robomimic: default the reference camera's *_depth when the file carries
            robomimic's camera_info, whose writer stores metres; otherwise none unless named).
        fps: frame rate for formats that do not record it (ACT default 50, robomimic control_freq).
        zero_depth_code_invalid: LeRobot depth: read code 0 as invalid depth instead of depth_min.
        flip_vertical: robomimic: flip images/depth stored upside down (robomimic's own writer
            already stores them right way up).
    """
    from stereopatch.core.validation import DataError
    from .importers import import_dataset

    opts: dict = {}
    if format == "lerobot":
        opts = {"rgb_key": rgb_key, "wrist_key": wrist_key, "depth_key": depth_key,
                "zero_code_invalid": zero_depth_code_invalid}
        if fps is not None:
            print("stereopatch import: --fps is ignored for LeRobot (info.json records it)", file=sys.stderr)
    elif format == "act":
        opts = {"rgb_camera": rgb_key, "wrist_camera": wrist_key, "fps": fps}
        if depth_key:
            print("stereopatch import: ACT files have no depth; --depth-key ignored", file=sys.stderr)
    else:
        opts = {"rgb_camera": rgb_key, "wrist_camera": wrist_key, "depth_key": depth_key, "fps": fps,
                "flip_vertical": flip_vertical}

    noted: list[str] = []

    def progress(source, path):
        print(f"{source.name}: {source.length} frames -> {path}")
        note = (source.meta.source or {}).get("depth_note")
        if note and note not in noted:  # once: a lossy depth profile
            noted.append(note)
            print(f"stereopatch import: note: {note}", file=sys.stderr)

    try:
        written = import_dataset(format, src, out, episodes=episodes, calibration=calibration,
                                 overwrite=overwrite, task=task, progress=progress, **opts)
    except (DataError, OSError) as e:  # ImportFormatError, the store's EpisodeError: one line, exit 2
        print(f"stereopatch import: {_one_line(e)}", file=sys.stderr)
        return 2
    except ImportError as e:
        print(f"stereopatch import: {e} (install the importer extras: pip install -e '.[importers]')",
              file=sys.stderr)
        return 2
    print(f"imported {len(written)} episodes into {out}")
    return 0


def export_episodes(
    src: list[Path],
    out: Path,
    format: Literal["lerobot"] = "lerobot",
    fps: Optional[float] = None,
    depth_codec: Literal["hevc-lossless", "hevc-lossy", "none"] = "hevc-lossless",
    depth_profile: Literal["native", "lerobot-0.4", "none"] = "native",
    rgb_codec: Literal["av1", "h264", "hevc"] = "av1",
    overwrite: bool = False,
    include_incomplete: bool = False,
    robot_type: Optional[str] = None,
    depth_min: float = 0.01,
    depth_max: float = 10.0,
    depth_shift: float = 3.5,
    progress: bool = True,
) -> int:
    """Export native episodes (demonstrations, imports, recorded rollouts) as a LeRobot v3.0 dataset.

    Writes meta/info.json, meta/stats.json, meta/tasks.parquet, meta/episodes/, data/ and one mp4
    stream per camera under videos/ (none with B-frames, so every frame can be sought); depth as
    LeRobot >= 0.6 writes it (is_depth_map, 12-bit log-quantised codes in lossless HEVC gray12le),
    or with --depth-profile lerobot-0.4 as an RGB video that LeRobot 0.4.x trains on as is. Each
    episode's outcome (success, failure class), cameras and source id go into its row of
    meta/episodes. Prints one JSON line with the summary.

    Args:
        src: episode folders, or folders holding them (searched recursively).
        out: the dataset folder to create (refused if it exists, unless --overwrite).
        format: the target format.
        fps: frame rate to declare (default: the episodes'; LeRobot needs one integer rate).
        depth_codec: hevc-lossless (LeRobot's default: exact codes), hevc-lossy (CRF 30,
            smaller, codes change), or none (no depth feature).
        depth_profile: native (one channel, 12-bit codes, is_depth_map: read losslessly by our
            importer and LeRobot >= 0.6.0; LeRobot 0.4.x/0.5.x cannot train on it), lerobot-0.4
            (8-bit codes of the same quantiser as a grey RGB video with (3, 1, 1) stats: what
            LeRobot 0.4.x/0.5.x accept as is; lossy, about 22 mm per code at 0.7 m with the default
            range, narrower with --depth-min/--depth-max), or none (no depth feature).
        rgb_codec: av1 (LeRobot's default, libsvtav1 CRF 30), h264 or hevc.
        overwrite: replace an existing dataset at OUT (only once the new one is complete).
        include_incomplete: also export episodes whose recording did not finish.
        robot_type: info.json robot_type.
        depth_min: depth (m) at code 0 of the depth quantiser.
        depth_max: depth (m) at code 4095.
        depth_shift: the log quantiser's shift (m).
        progress: show a progress bar (frames).
    """
    import json as _json

    from tqdm import tqdm

    from stereopatch.core.validation import DataError
    from .exporters import export_lerobot

    bar = tqdm(total=0, unit="frame", desc=f"export {format}", disable=not progress)

    def step(done: int, total: int) -> None:
        if bar.total != total:
            bar.total = total
        bar.update(done - bar.n)

    try:
        summary = export_lerobot(src, out, fps=fps, depth_codec=depth_codec, depth_profile=depth_profile,
                                 rgb_codec=rgb_codec,
                                 overwrite=overwrite, include_incomplete=include_incomplete,
                                 robot_type=robot_type, depth_min=depth_min, depth_max=depth_max,
                                 depth_shift=depth_shift, progress=step)
    except (DataError, OSError) as e:  # ExportError, the store's EpisodeError: one line, exit 2
        bar.leave = False  # the error replaces the progress bar's line
        bar.close()
        print(f"stereopatch export: {_one_line(e)}", file=sys.stderr)
        return 2
    except ImportError as e:
        bar.close()
        print(f"stereopatch export: {e} (install the importer extras: pip install -e '.[importers]')",
              file=sys.stderr)
        return 2
    bar.close()
    print(_json.dumps(summary))
    return 0
