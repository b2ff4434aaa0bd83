"""Readability of the viewer's pictures and scene, measured on what is drawn: the ink of map labels
and colour-bar ticks (its height in pixels at the size the column shows the picture, its columns
never reaching over a neighbouring tile), the diverging map of signed quantities (neutral at 0,
limits +-max|v|), the 3-D cloud's colours at start (the RGB), and the recorded scene hidden while
a live rollout's layer is shown."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from workbench import imaging

CSS_CAP = 0.72  # capital height / font size of a common sans font: a 13-px font has 9.4-px capitals
TITLE_MIN_PX, TICK_MIN_PX = 13.0, 11.0
COLUMN_PX = 720  # the viewer's control column shows a GUI picture at most this wide at 1600x1000 (measured)


def _ink(img: np.ndarray) -> np.ndarray:
    """Dark text pixels (the ink, INK = (40, 40, 40) antialiased on white)."""
    return (np.asarray(img, np.int32)[..., :3].max(-1) < 128)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``[start, end)`` of the runs of True in a 1-D mask."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    return list(zip(np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]))


def _shown(img: np.ndarray) -> float:
    """How much the viewer's column shrinks the picture."""
    return min(1.0, COLUMN_PX / img.shape[1])


def _attention_mosaic(shared: bool) -> tuple[np.ndarray, int, int]:
    """The Attention tab's maps of a 10x20 grid, 2 blocks x 4 heads, with the panel's tile size."""
    rng = np.random.default_rng(3)
    maps = rng.random((8, 10, 20)) * 0.00684
    cols, w = 4, 20
    cell = max(2, (COLUMN_PX - 12 - (76 * cols if not shared else 110)) // (cols * w))  # as the panel sizes it
    labels = [f"block {i // 4} head {i % 4}" for i in range(8)]
    pic = imaging.mosaic(maps, labels, cell_px=cell, cols=cols, marker=(3, 8), unit="attention weight (sums to 1)",
                         vrange=(0.0, 0.00684) if shared else None)
    return pic, cell * w, cell * 10


def _first_tile_row(pic: np.ndarray, tw: int) -> int:
    """The first pixel row of the first row of tiles (map colours, not grey ink)."""
    coloured = (np.abs(np.diff(pic.astype(np.int32), axis=-1)).sum(-1) > 30)
    return int(np.nonzero(coloured[:, :tw].sum(1) >= tw // 2)[0][0])


@pytest.mark.parametrize("shared", [True, False], ids=["one-scale", "each-its-own"])
def test_map_labels_stay_above_their_tile_and_read_at_least_13px(shared):
    pic, tw, th = _attention_mosaic(shared)
    ink = _ink(pic)
    # the tiles: the first row of coloured pixels, and in it the runs at least a tile wide
    coloured = (np.abs(np.diff(pic.astype(np.int32), axis=-1)).sum(-1) > 30)  # not grey: map colours
    y_tile = _first_tile_row(pic, tw)
    mid = coloured[y_tile + th // 2]
    starts = [a for a, b in _runs(mid) if b - a >= tw - 2][:4]
    assert len(starts) == 4, starts
    band = ink[:y_tile]  # the label lines above the first row of tiles
    for s in starts:
        assert band[:, s:s + tw].any(), f"no label above the tile at x={s}"
    for s in starts[1:]:  # the columns just left of each tile belong to no label: nothing runs over
        assert not band[:, s - 5:s].any(), f"a label runs into the tile at x={s}"
    # two lines (name, max) above the first tile; each line's capitals as tall as a >= 13-px font's
    lines = _runs(band[:, starts[0]:starts[0] + tw].any(1))
    assert len(lines) == 2, lines
    for a, b in lines:
        assert (b - a) * _shown(pic) >= TITLE_MIN_PX * CSS_CAP, (b - a, pic.shape)


def test_long_labels_are_cut_with_an_ellipsis_not_run_over():
    maps = np.random.default_rng(0).random((3, 4, 6))
    long = ["a very long label for a narrow tile, much longer than it"] * 3
    pic = imaging.mosaic(maps, long, cell_px=10, cols=3)
    ink = _ink(pic)
    y_tile = _first_tile_row(pic, 60)
    for c in (1, 2):  # the 6-px gaps before tiles 1 and 2 (tiles 60 px wide) stay free of ink
        x = 6 + c * (60 + 6)
        assert not ink[:y_tile, x - 6:x].any()
    assert imaging.fit_text(long[0], 60, imaging.font_scale(14)).endswith("...")


def test_colour_bar_ticks_read_at_least_11px():
    bar = imaging.colorbar(220, 0.0, 0.00684, "viridis", title="attention weight (sums to 1)")
    ink = _ink(bar)
    x0 = 2 + imaging.BAR_W + 6  # the tick labels, right of the strip and its tick marks
    labels = _runs(ink[:, x0:x0 + 30].any(1))
    assert len(labels) >= 3, labels
    for a, b in labels:
        assert (b - a) * _shown(bar) >= TICK_MIN_PX * CSS_CAP, (a, b)
    # the depth picture of the Images tab: the same ticks, shown at the column's width
    photo = np.zeros((320, 640, 3), np.uint8)
    pic = imaging.with_colorbar(photo, 0.85, 1.2, "turbo", "depth (m)")
    ink = _ink(pic[:, 640 + 6 + x0:])
    for a, b in _runs(ink[:, :30].any(1)):
        assert (b - a) * _shown(pic) >= TICK_MIN_PX * CSS_CAP, (a, b, pic.shape)


def test_the_diverging_map_is_neutral_at_zero_on_symmetric_limits():
    assert imaging.symmetric_range(np.array([-0.2, 0.05, np.nan, 0.7])) == (-0.7, 0.7)
    lo, hi = imaging.symmetric_range(np.array([-3.0, 1.0]))
    assert (lo, hi) == (-3.0, 3.0)
    c = imaging.colormap(np.array([[lo, -1.0, 0.0, 1.0, hi]]), lo, hi, "diverging")[0].astype(int)
    assert tuple(c[2]) == imaging.NEUTRAL  # 0 is the neutral colour
    assert c[0][2] > c[0][0] + 80 and c[4][0] > c[4][2] + 80  # -max blue, +max red
    assert c[1][2] > c[1][0] and c[3][0] > c[3][2]  # the sign reads at once
    # the further from 0, the further from the neutral colour, on either side
    ramp = imaging.colormap(np.linspace(lo, hi, 13)[None], lo, hi, "diverging")[0].astype(int)
    d = np.abs(ramp - np.array(imaging.NEUTRAL)).sum(-1)
    assert d[6] == 0 and (np.diff(d[6:]) > 0).all() and (np.diff(d[:7]) < 0).all()


def test_the_bias_maps_are_centred_on_zero_with_a_colour_bar():
    """The Attention tab's relative-bias maps: zero cells are drawn neutral, the range is +-max|bias|
    (the bar's middle is the neutral colour, its ends read -max and +max)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "e2e"))
    from tests_e2e_helpers import colorbar_strips

    from workbench.viewer import attention

    bias = np.zeros((2, 10, 20))  # the grid of the sample policies
    bias[0, 0, 0], bias[1, 9, 19] = 0.9, -0.3  # mostly positive: a range from min to max would shift 0
    pic = imaging.mosaic(bias, ["block 0", "block 1"], cell_px=10, cols=2, cmap=attention.BIAS_CMAP,
                         shared_scale=True, unit=attention.BIAS_UNIT)
    y, x = 6 + imaging.mosaic_label_band() + 45, 6 + 45  # a zero cell of tile 0
    assert tuple(pic[y, x]) == imaging.NEUTRAL
    strips = colorbar_strips(pic)
    assert strips and strips[0][3] == "diverging"
    sx, y0, y1, _ = strips[0]
    mid = pic[(y0 + y1 - 1) // 2, sx + 2].astype(int)
    assert np.abs(mid - np.array(imaging.NEUTRAL)).sum() <= 12
    top, bottom = pic[y0, sx + 2].astype(int), pic[y1 - 1, sx + 2].astype(int)
    assert top[0] > top[2] + 80 and bottom[2] > bottom[0] + 80  # +0.9 red at the top, -0.9 blue at the bottom


# -- the 3-D scene: RGB at start, the recorded scene hidden while live -------------------------------

async def _until(pred, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return
        await asyncio.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def _decoded(v, label: str) -> np.ndarray:
    """The GUI picture ``label`` as the browser holds it, ``(H, W, 3)`` BGR (an empty one if none yet)."""
    import cv2

    data = v.value(label).get("_data")
    if data is None:
        return np.zeros((0, 0, 3), np.uint8)
    buf = np.frombuffer(data, np.uint8) if isinstance(data, (bytes, bytearray)) else np.asarray(data, np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return np.zeros((0, 0, 3), np.uint8) if img is None else img


def test_the_cloud_starts_in_rgb_and_a_live_run_hides_the_recorded_scene(app_data):
    """The browser receives the point cloud in the colours of the RGB image (no attention overlay
    until it is asked for; asked for, a legend with its colour bar shows under the box); while a live rollout draws its layer (/live) the recorded episode's
    nodes are hidden (one table, one gripper), and they show again once the run stops."""
    from stereopatch.data.pointcloud import observation_points
    from workbench.session import Session
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "e2e"))
    from tests_e2e_helpers import colorbar_strips

    from workbench.viewer import attention, scene3d
    from workbench.viewer.app import ViewerApp
    from workbench.viewer.relay import RELAY_LABEL
    from workbench.viewer.wsclient import HeadlessViewer

    pols = app_data["policies"]
    session = Session([pols / "tiny_sp"], [app_data["stack"]])
    app = ViewerApp(session, port=0)
    recorded = ["/world/points", "/world/gripper", "/world/camera"]
    try:
        async def run() -> None:
            async with HeadlessViewer(f"ws://127.0.0.1:{app.port}") as v:
                await v.wait_markdown("ready t=", timeout=60)
                (cv,) = app.clients.values()
                st = cv.state
                await _until(lambda: v.cloud("/world/points") is not None and len(v.cloud("/world/points")[0]) > 1,
                             30, "the point cloud")
                pts, cols = v.cloud("/world/points")
                want_pts, want_cols = observation_points(session.observation(st.episode, st.frame), stride=2)
                np.testing.assert_allclose(pts, want_pts, atol=2e-3)  # float16 on the wire
                np.testing.assert_array_equal(cols, want_cols)  # the RGB of each point's pixel
                assert v.cloud(scene3d.CLOUD_NODE) is None and v.nodes["/world/points"] is True
                assert all(v.nodes.get(n) is True for n in recorded), {n: v.nodes.get(n) for n in recorded}
                # the attention colours are an explicit option; on, a legend with the overlay's colour bar shows
                await v.set(RELAY_LABEL, "tab:Attention|0|0|0|0|5")
                assert v.value(attention.CLOUD_LEGEND).get("visible") is False
                await v.set(attention.CLOUD_LABEL, True)
                await _until(lambda: v.cloud(scene3d.CLOUD_NODE) is not None, 30, "the attention cloud")
                await _until(lambda: v.value(attention.CLOUD_LEGEND).get("visible") is True
                             and _decoded(v, attention.CLOUD_LEGEND).shape[0] > 8, 30, "the cloud's legend")
                strips = colorbar_strips(_decoded(v, attention.CLOUD_LEGEND)[..., ::-1])
                assert strips and strips[0][3] == attention.CMAP  # the colours of the cloud
                await v.set(attention.CLOUD_LABEL, False)
                await _until(lambda: v.cloud(scene3d.CLOUD_NODE) is None and v.nodes["/world/points"] is True, 30,
                             "the RGB cloud back")
                assert v.value(attention.CLOUD_LEGEND).get("visible") is False
                # a live run: its layer appears and the recorded nodes go
                svc = cv.rollout.svc
                svc.start(env="sim:stack_extract", policy="expert", episodes=1, max_steps=400, rate=5.0)
                try:
                    await _until(lambda: v.nodes.get("/live/points") is True, 120, "the live layer's cloud")
                    await _until(lambda: all(v.nodes.get(n) is False for n in recorded), 10, "the recorded scene hidden")
                    assert v.nodes.get("/world/table") is not False  # the shared table stays
                finally:
                    svc.command("stop")
                await _until(lambda: not svc.active, 60, "the run stopped")
                await _until(lambda: "/live" not in v.nodes, 60, "the live layer removed")
                await _until(lambda: all(v.nodes.get(n) is True for n in recorded), 10, "the recorded scene back")
                assert v.clouds["/world/points"]["visible"] is True

        asyncio.run(run())
    finally:
        app.stop()
