"""Export routes: any map the viewer draws as PNG or SVG with its colour bar (or its values as CSV),
and the tables as CSV (``workbench/imaging.py``: ``map_png``, ``map_svg``, ``map_csv``).

    GET /api/export/depth.{png|svg|csv}       ?episode=&frame=           depth (m, turbo, the frame's 1..99 % range)
    GET /api/export/attention.{png|svg|csv}   ?policy=&episode=&frame=&row=&col=&block=&head=
                                              one block's head (or, without head, the heads' mean) over
                                              the depth cells for the RGB patch (row, col); viridis on
                                              vmin..vmax (default 0..max)
    GET /api/export/saliency.{png|svg|csv}    ?policy=&episode=&frame=   the StereoPatch tokens' saliency over
                                              the map's max (inferno, 0..1)
    GET /api/export/attention_heads.csv       ?policy=&episode=&frame=&row=&col=   the head statistics table
"""

from __future__ import annotations

import csv
import io
from typing import Any, Optional

import numpy as np
from fastapi import APIRouter, Path, Query
from fastapi.responses import Response

from .. import imaging
from ..errors import SessionError
from .deps import SessionDep
from .models import FRAME_RULE, responses

router = APIRouter(tags=["exports"])

FMT = Path(pattern="^(png|svg|csv)$", description="png, svg (both with the colour bar) or csv (the values)")
MEDIA = {"png": "image/png", "svg": "image/svg+xml", "csv": "text/csv"}
FILE = {200: {"content": {m: {"schema": {"type": "string"}} for m in MEDIA.values()},
              "description": "the map as PNG / SVG with its colour bar, or its values as CSV"}}


def _answer(name: str, fmt: str, values: np.ndarray, vmin: float, vmax: float, cmap: str, title: str, unit: str,
            scale: int = 1) -> Response:
    if fmt == "png":
        body: Any = imaging.map_png(values, vmin, vmax, cmap, title, scale=scale)
    elif fmt == "svg":
        body = imaging.map_svg(values, vmin, vmax, cmap, title, scale=scale)
    else:
        body = imaging.map_csv(values, unit)
    return Response(body, media_type=MEDIA[fmt], headers={"Content-Disposition": f'attachment; filename="{name}.{fmt}"'})


def _scale(hw: tuple[int, int], target: int = 320) -> int:
    return max(1, target // max(hw[1], 1))


@router.get("/api/export/depth.{fmt}", response_class=Response,
            responses={**FILE, **responses(404, 422, rules={400: FRAME_RULE})})
def depth(session: SessionDep, fmt: str = FMT, episode: str = Query(min_length=1, max_length=1000),
          frame: int = Query(ge=0)) -> Response:
    """The frame's depth in metres (invalid pixels black / empty)."""
    obs = session.observation(episode, frame)
    d = np.asarray(obs.depth, np.float64)
    ok = np.isfinite(d) & (d > 0)
    lo, hi = (float(np.percentile(d[ok], 1)), float(np.percentile(d[ok], 99))) if ok.any() else (0.0, 1.0)
    return _answer(f"depth_{frame}", fmt, np.where(ok, d, np.nan), lo, hi, "turbo", "depth (m)", "m")


def _attention(session, policy: str, episode: str, frame: int, row: int, col: int):
    session.observation(episode, frame)
    b = session.analysis(policy, episode, frame).attention
    if b is None:
        raise SessionError(f"policy {policy!r} has no cross-attention to export")
    if not (row < b.grid[0] and col < b.grid[1]):
        raise SessionError(f"patch ({row}, {col}) is outside the {b.grid[0]}x{b.grid[1]} grid of {policy!r}")
    return b, b.patch(row, col)


@router.get("/api/export/attention.{fmt}", response_class=Response,
            responses={**FILE, **responses(404, 422, rules={400: f"{FRAME_RULE}; a patch, block or head the policy "
                                                                 "does not have; a policy without cross-attention; "
                                                                 "vmax not above vmin"})})
def attention(session: SessionDep, fmt: str = FMT, policy: str = Query(min_length=1, max_length=200),
              episode: str = Query(min_length=1, max_length=1000), frame: int = Query(ge=0),
              row: int = Query(ge=0), col: int = Query(ge=0), block: int = Query(0, ge=0),
              head: Optional[int] = Query(None, ge=0),
              vmin: Optional[float] = Query(None, description="the colour scale's low end (default 0)"),
              vmax: Optional[float] = Query(None, description="its high end (default: the map's max)")) -> Response:
    """One block's attention map for RGB patch (row, col): a head, or the mean of its heads; on the
    scale ``vmin``..``vmax`` (the viewer's colour scale) or 0..max."""
    b, pa = _attention(session, policy, episode, frame, row, col)
    maps = np.asarray(pa.maps, np.float64)
    if block >= maps.shape[0]:
        raise SessionError(f"block {block} does not exist: {policy!r} has {maps.shape[0]} blocks")
    if head is not None and head >= maps.shape[1]:
        raise SessionError(f"head {head} does not exist: {policy!r} has {maps.shape[1]} heads per block")
    m = maps[block, head] if head is not None else maps[block].mean(0)
    what = f"head {head}" if head is not None else "head mean"
    lo = 0.0 if vmin is None else vmin
    hi = (float(m.max()) if m.size else 1.0) if vmax is None else vmax
    if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
        raise SessionError(f"the colour scale vmin={lo:g}, vmax={hi:g} is not a finite range with vmax > vmin")
    return _answer(f"attention_{frame}_p{row}-{col}_b{block}_{'h' + str(head) if head is not None else 'mean'}", fmt, m,
                   lo, hi, "viridis", f"attention weight, block {block} {what}",
                   "weight", _scale(m.shape))


@router.get("/api/export/saliency.{fmt}", response_class=Response,
            responses={**FILE, **responses(404, 422, rules={400: FRAME_RULE})})
def saliency(session: SessionDep, fmt: str = FMT, policy: str = Query(min_length=1, max_length=200),
             episode: str = Query(min_length=1, max_length=1000), frame: int = Query(ge=0)) -> Response:
    """The StereoPatch tokens' saliency (summed over token groups) over its max."""
    session.observation(episode, frame)
    s = np.asarray(session.analysis(policy, episode, frame).saliency.map, np.float64)
    mx = float(s.max()) if s.size else 0.0
    m = s / mx if mx > 0 else s
    return _answer(f"saliency_{frame}", fmt, m, 0.0, 1.0, "inferno", "saliency / its max", "fraction of max",
                   _scale(m.shape))


@router.get("/api/export/attention_heads.csv", response_class=Response, responses={
    200: {"content": {"text/csv": {"schema": {"type": "string"}}}, "description": "the head statistics as CSV"},
    **responses(404, 422, rules={400: f"{FRAME_RULE}; a patch outside the grid; a policy without cross-attention"})})
def attention_heads(session: SessionDep, policy: str = Query(min_length=1, max_length=200),
                    episode: str = Query(min_length=1, max_length=1000), frame: int = Query(ge=0),
                    row: int = Query(ge=0), col: int = Query(ge=0)) -> Response:
    """The Attention tab's head statistics table for RGB patch (row, col)."""
    _, pa = _attention(session, policy, episode, frame, row, col)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["block", "head", "entropy", "mean_distance_cells", "self_mass", "neighbourhood_mass", "peak_row",
                "peak_col", "peak_weight"])
    for s in pa.stats:
        w.writerow([s.block, s.head, f"{s.entropy:.6g}", f"{s.mean_distance:.6g}", f"{s.self_mass:.6g}",
                    f"{s.neighbourhood_mass:.6g}", s.peak_cell[0], s.peak_cell[1], f"{s.peak_weight:.6g}"])
    return Response(buf.getvalue(), media_type="text/csv",
                    headers={"Content-Disposition": f'attachment; filename="attention_heads_{frame}_p{row}-{col}.csv"'})
