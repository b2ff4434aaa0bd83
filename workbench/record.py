"""rerun recordings of episodes (the only module that imports rerun).

:func:`export_episode` writes an ``.rrd`` file with a blueprint; per frame (timeline ``frame``):

    world/table, world/axes                    static: table outline, world axes
    world/camera                               Transform3D (T_world_from_cam) + Pinhole (K, RDF)
    world/camera/rgb, world/camera/depth       reference image, metric depth (DepthImage, meter=1)
    world/points                               RGB-coloured point cloud (stride 2)
    world/gripper                              gripper position from the state
    world/actions/predicted, world/actions/demo  predicted chunk vs demonstrated chunk (LineStrips3D)
    world/attention                            attended depth cells of the chosen patch (block 0, head mean)
    images/wrist, images/right                 wrist view, right stereo image
    attention/block{l}/head{h}                 attention maps of the chosen patch (colourised)
    saliency/overlay, saliency/wrist           saliency maps (independently normalised)
    plots/saliency/{perception,wrist}          saliency totals; plots/actions/{name} predicted action 0

Everything drawn comes from the Session's cached frame analyses (diagnostics engine + Policy).
Live viewing: ``workbench/rerun_web.py`` (one ``rerun --serve-web`` process bound to 127.0.0.1 that
loads recordings from the API; rerun's Python ``serve_*`` functions bind 0.0.0.0 and are never used).
"""

from __future__ import annotations

import os
import re
import threading
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from stereopatch.data.pointcloud import observation_points

from . import imaging
from .episodes import xyz_dims

ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,120}$")


def recording_id(policy: str | None, episode: str, patch: tuple[int, int] | None) -> str:
    """A file-name-safe id for (policy, episode, patch): the name an export is first given."""
    raw = f"{policy or 'nopolicy'}__{episode}" + (f"__p{patch[0]}-{patch[1]}" if patch else "")
    return re.sub(r"[^A-Za-z0-9_.\-]", "_", raw)[:BASE_CHARS].lstrip("._-") or "recording"


BASE_CHARS = 112  # room for a "-<n>" suffix within ID_RE's 121 characters


def _place(tmp: Path, out: Path, overwrite: bool) -> Path:
    """Move the finished file ``tmp`` to ``out``, or, unless ``overwrite``, to the first free name of
    ``out``, ``<stem>-2``, ``<stem>-3``, ... A name is taken atomically (a hard link, else an
    exclusive create), so two exports never share a name and an existing recording is never replaced."""
    if overwrite:
        os.replace(tmp, out)
        return out
    for i in range(1, 100000):
        cand = out if i == 1 else out.with_name(f"{out.stem}-{i}{out.suffix}")
        try:
            os.link(tmp, cand)
        except FileExistsError:
            continue
        except OSError:  # no hard links on this filesystem: reserve the name, then move over it
            try:
                fd = os.open(cand, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                continue
            os.close(fd)
            os.replace(tmp, cand)
            return cand
        tmp.unlink()
        return cand
    raise FileExistsError(f"no free recording name left for {out.name}")


def blueprint(blocks: int, heads: int) -> rrb.Blueprint:
    """3-D view beside the camera image, attention maps, saliency and plots."""
    att = [rrb.Spatial2DView(origin=f"attention/block{l}", name=f"attention block {l}") for l in range(blocks)]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="3-D"),
            rrb.Vertical(
                rrb.Spatial2DView(origin="world/camera", name="camera"),
                rrb.Horizontal(rrb.Spatial2DView(origin="saliency", name="saliency"),
                               rrb.Spatial2DView(origin="images", name="wrist / right")),
                *(att or [rrb.TextDocumentView(origin="notes", name="notes")]),
                rrb.TimeSeriesView(origin="plots", name="plots"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def _strip(points: np.ndarray) -> list[np.ndarray]:
    return [np.asarray(points, np.float32)] if len(points) > 1 else []


def export_episode(session: Any, policy: str | None, episode: str, path: str | os.PathLike, *,
                   patch: tuple[int, int] | None = None, frames: Sequence[int] | None = None,
                   progress: Callable[[str, float], None] | None = None, overwrite: bool = False) -> dict[str, Any]:
    """Write episode ``episode`` (frames ``frames``, default all) with ``policy``'s per-frame
    predictions, the chosen ``patch``'s attention maps and saliency to ``path`` (.rrd). Returns
    ``{"path", "frames", "entities", "bytes"}``. The file is written beside and renamed into place,
    so a failed export never leaves a half-written recording under its name. An existing file is
    never replaced unless ``overwrite``: the export takes the next free name (``<stem>-2.rrd``, ...),
    and ``path`` in the answer says which."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    ep = session.episode(episode)
    n = len(ep)
    idx = list(range(n)) if frames is None else [int(t) for t in frames]
    if not idx:
        raise ValueError("no frames to export")
    for t in idx:
        session.check_frame(episode, t)
    names = list(ep.manifest.get("action_names") or [])
    dims = xyz_dims(names)
    acts = ep.array("action") if "action" in ep.keys else None
    first = session.analysis(policy, episode, idx[0]) if policy else None
    att0 = first.attention if first is not None else None
    blocks, heads = (att0.blocks, att0.heads) if att0 is not None else (0, 0)
    if att0 is not None and patch is None:
        patch = (att0.grid[0] // 2, att0.grid[1] // 2)
    tmp = out.with_name(out.name + f".part{os.getpid()}-{threading.get_ident()}")
    rec = rr.RecordingStream("stereopatch_workbench", recording_id=recording_id(policy, episode, patch))
    entities: set[str] = set()

    def log(entity: str, obj: Any, static: bool = False) -> None:
        rec.log(entity, obj, static=static)
        entities.add(entity)

    try:
        rec.save(str(tmp), default_blueprint=blueprint(blocks, heads))
        log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        log("world/axes", rr.Arrows3D(vectors=np.eye(3) * 0.08, colors=[(255, 0, 0), (0, 255, 0), (0, 0, 255)]),
            static=True)
        table = np.array([[-0.325, -0.2, 0], [0.275, -0.2, 0], [0.275, 0.2, 0], [-0.325, 0.2, 0], [-0.325, -0.2, 0]])
        log("world/table", rr.LineStrips3D([table], colors=[(150, 140, 120)]), static=True)
        log("notes", rr.TextDocument(f"episode {episode}, policy {policy or '(none)'}, patch {patch}"), static=True)
        for i, t in enumerate(idx):
            rec.set_time("frame", sequence=int(t))
            obs = session.observation(episode, t)
            cam = obs.camera
            if cam is not None:
                T = cam.T_world_from_cam
                log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
                log("world/camera", rr.Pinhole(image_from_camera=cam.K, resolution=[cam.width, cam.height],
                                               camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.15))
                pts, cols = observation_points(obs, stride=2)
                log("world/points", rr.Points3D(pts, colors=cols, radii=0.0015))
            log("world/camera/rgb", rr.Image(obs.rgb))
            d = np.where(np.isfinite(obs.depth), obs.depth, 0).astype(np.float32)
            log("world/camera/depth", rr.DepthImage(d, meter=1.0))
            log("images/wrist", rr.Image(obs.wrist))
            if obs.rgb_right is not None:
                log("images/right", rr.Image(obs.rgb_right))
            s = np.asarray(obs.state)
            if len(s) >= 3:
                log("world/gripper", rr.Points3D([s[:3]], radii=0.008, colors=[(90, 90, 90)]))
            if policy:
                a = session.analysis(policy, episode, t)
                if dims is not None:
                    log("world/actions/predicted", rr.LineStrips3D(_strip(a.actions[:, dims]), colors=[(255, 120, 0)],
                                                                   radii=0.002))
                    if acts is not None:
                        demo = acts[t:t + len(a.actions)][:, dims]
                        log("world/actions/demo", rr.LineStrips3D(_strip(demo), colors=[(0, 170, 60)], radii=0.002))
                for j in range(a.actions.shape[1]):
                    nm = re.sub(r"[^A-Za-z0-9_]", "_", names[j]) if j < len(names) else f"a{j}"
                    log(f"plots/actions/{nm}", rr.Scalars(float(a.actions[0, j])))
                sal = a.saliency
                log("saliency/overlay", rr.Image(imaging.overlay(obs.rgb, sal.overlay()[0].clip(0, 1), 0.6)))
                log("plots/saliency/perception", rr.Scalars(float(sal.perception.sum())))
                log("plots/saliency/wrist", rr.Scalars(float(sal.wrist.sum())))
                b = a.attention
                if b is not None and patch is not None:
                    maps = b.maps(*patch)
                    for l in range(b.blocks):
                        for h in range(b.heads):
                            m = maps[l, h]
                            log(f"attention/block{l}/head{h}",
                                rr.Image(imaging.upscale(imaging.colormap(m, 0.0, float(m.max()) or 1.0), 4)))
                    if b.has_points:
                        ap = b.points(patch[0], patch[1], 0, None)
                        w = ap.weights / max(float(ap.weights.max()), 1e-12)
                        log("world/attention", rr.Points3D(ap.points, radii=0.002 + 0.006 * w,
                                                           colors=imaging.colormap(w[None], 0, 1, "magma")[0]))
            if progress is not None:
                progress(f"exporting {episode}: frame {i + 1}/{len(idx)}", (i + 1) / len(idx))
        rec.flush()
        rec.disconnect()
        out = _place(tmp, out, overwrite)
    except BaseException:
        try:
            rec.disconnect()
        finally:
            tmp.unlink(missing_ok=True)
        raise
    return {"path": str(out), "frames": len(idx), "entities": sorted(entities), "bytes": out.stat().st_size}


def read_back(path: str | os.PathLike) -> dict[str, Any]:
    """What an .rrd file holds, read with rerun's own reader: entity paths, the distinct values of
    the ``frame`` timeline, and whether a blueprint is stored."""
    from rerun.chunk import RrdReader

    reader = RrdReader(Path(path))
    entities: set[str] = set()
    frames: set[int] = set()
    for chunk in reader.stream():
        entities.add(chunk.entity_path.lstrip("/"))
        if "frame" in chunk.timeline_names:
            col = chunk.to_record_batch().column("frame")
            frames.update(int(x) for x in col.to_pylist() if x is not None)
    entities.discard("__properties")  # rerun's own recording properties
    return {"entities": sorted(entities), "frames": sorted(frames), "blueprints": len(reader.blueprints())}
