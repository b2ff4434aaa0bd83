"""The viewer through a headless client speaking viser's websocket protocol (no browser)."""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest
from servers import Served

from workbench.viewer.images import RGB_LABEL
from workbench.viewer.relay import RELAY_LABEL
from workbench.viewer.wsclient import HeadlessViewer

pytestmark = pytest.mark.slow


def _marker(v: HeadlessViewer) -> float | None:
    """The frame the timeline figure the client holds marks as current (its magenta line), or None."""
    for f in v.plotly.values():
        fig = json.loads(f) if f else {}
        if fig.get("layout", {}).get("meta") == "timeline":
            xs = [s["x0"] for s in fig["layout"]["shapes"] if s.get("line", {}).get("color") == "magenta"]
            return float(xs[0]) if xs else None
    return None


def test_viewer_frames_episodes_and_compare(app_data):
    pols = app_data["policies"]
    with Served(["--policy", str(pols / "tiny_sp"), str(pols / "tiny_mlp"), str(pols / "tiny_sp_g2"),
                 "--episodes", str(app_data["stack"]), "--no-warm"]) as s:
        url = f"ws://127.0.0.1:{s.info['viewer_port']}"

        async def run() -> dict:
            async with HeadlessViewer(url) as v:
                await v.wait_markdown("ready t=0", timeout=120)
                # the first draw (Images tab) sends no plot and no plotly.js: only the click relay script
                assert v.plotly == {} and v.scripts == 1
                # no image-based lighting: its preparation stalls software-rendered WebGL for seconds
                assert v.environment_maps and v.environment_maps[-1] is None
                # the browser reports the Timeline tab shown: its plot is added with the current frame marked
                await v.set(RELAY_LABEL, "tab:Timeline|0|0|0|0|9")
                await v.wait(lambda v: _marker(v) is not None, timeout=30)
                assert len(v.plotly) == 1 and v.scripts == 2  # plotly.js, then only this tab's plot
                assert _marker(v) == 0.0
                assert {"Frame", "Episode", "Policy", "Attention maps", "Second policy"} <= set(v.labels)
                assert {"Depth-edit region (auto or R0,C0,R1,C1)", "Deletion block"} <= set(v.labels)  # Probes tab
                # the toy episodes never close the gripper: the grid's centre of the first StereoPatch policy
                assert v.has_markdown("**Selected patch (2, 4)** at pixel (72, 40) on the 4x8 grid of tiny_sp")
                # a click on the Images tab's RGB picture (scale 2), as the browser relays it
                await v.set(RELAY_LABEL, f"{RGB_LABEL}|201|21|256|128|1")
                await v.wait_markdown("**Selected patch (0, 6)** at pixel (100, 10) on the 4x8 grid of tiny_sp")
                await v.wait_markdown("RGB patch **(0, 6)** at pixel (100, 10)", timeout=60)
                # another grid over the same image: the same pixel, that grid's cell, and the label says so
                await v.set("Policy", "tiny_sp_g2")
                await v.wait_markdown("**Selected patch (0, 3)** at pixel (100, 10) on the 2x4 grid of tiny_sp_g2 · "
                                      "carried over from the 4x8 grid", timeout=10)
                await v.wait_markdown("RGB patch **(0, 3)** at pixel (100, 10) on the 2x4 grid", timeout=60)
                assert not v.has_markdown("on the 4x8 grid of tiny_sp_g2")
                await v.set("Policy", "tiny_sp")
                # a click on the episode timeline at frame 3, as the browser relays plotly clicks
                await v.set(RELAY_LABEL, "plot:timeline|3.000|0.1|0|0|2")
                await v.wait_markdown("stack_extract:ep0 frame 3 · tiny_sp", timeout=60)
                await v.set("Frame", 2)
                await v.wait_markdown("frame 2 · tiny_sp", timeout=60)
                # the shown timeline follows the frame (its marker at frame 2)
                await v.wait(lambda v: _marker(v) == 2.0, timeout=30)
                await v.set("Second policy", "tiny_mlp")
                await v.wait_markdown("RMS difference of the normalised chunks", timeout=60)
                await v.set("Policy", "tiny_mlp")  # a control: no attention maps, says so
                await v.wait_markdown("has no cross-attention", timeout=60)
                await v.set("Episode", "stack_extract:ep2")
                await v.wait_markdown("stack_extract:ep2 frame 0", timeout=60)
                return dict(v.markdown)

        md = asyncio.run(run())
        assert not any("**error:**" in c for c in md.values()), [c for c in md.values() if "error" in c]


def test_attention_on_the_point_cloud(app_data):
    """Each point of the 3-D cloud, as the browser receives it, has the colour of its depth cell's
    weight alpha[l][h, p, cell] through the Attention tab's colour map and scale, following the chosen
    block/head and the frame; the top-3 readout lists the most attended cells with weight and depth;
    toggling it off removes it (the RGB cloud is back), and a control policy gets none."""
    from app_toys import H, W, camera

    from stereopatch.core.geometry import cell_depths, project
    from workbench import imaging
    from workbench.session import Session
    from workbench.viewer import attention, scene3d
    from workbench.viewer.app import ViewerApp
    from workbench.viewer.state import ViewState

    pols = app_data["policies"]
    session = Session([pols / "tiny_sp", pols / "tiny_mlp"], [app_data["stack"]])
    app = ViewerApp(session, port=0)
    try:
        url = f"ws://127.0.0.1:{app.port}"

        async def run() -> None:
            async with HeadlessViewer(url) as v:
                await v.wait_markdown("ready t=", timeout=60)
                assert v.cloud(scene3d.CLOUD_NODE) is None  # the cloud opens in its RGB colours
                # the browser shows the Attention tab (its checkbox and texts are there; hidden, its
                # texts wait for the tab to be shown)
                await v.set(RELAY_LABEL, "tab:Attention|0|0|0|0|1")
                await v.set(attention.CLOUD_LABEL, True)
                await v.wait(lambda v: v.cloud(scene3d.CLOUD_NODE) is not None
                             and v.clouds["/world/points"]["visible"] is False, timeout=30)
                (cv,) = app.clients.values()
                st = ViewState(**vars(cv.state))  # what it opened on (the live state changes below)
                r, c = st.patch
                grid = (4, 8)
                p = r * grid[1] + c
                alpha = session.analysis(st.policy, st.episode, st.frame).attention.alpha  # (L, heads, N_p, N_p)
                hi = float(alpha[:, :, p, :].max())  # the shared scale: every block and head of this patch

                def expected(weights: np.ndarray) -> np.ndarray:
                    """The colour of every point of the cloud: its pixel (back through the camera), that
                    pixel's cell, the cell's weight through viridis on [0, hi]."""
                    pts, _ = v.cloud(scene3d.CLOUD_NODE)
                    uv, z = project(pts.astype(np.float64), camera())
                    u, vv = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
                    assert np.abs(uv - np.stack([u, vv], -1)).max() < 0.1 and (z > 0).all()  # float16 on the wire
                    cell = (vv * grid[0] // H) * grid[1] + u * grid[1] // W
                    return imaging.colormap(weights.reshape(-1)[cell][None, :], 0.0, hi, "viridis")[0]

                def check(weights: np.ndarray) -> None:
                    pts, cols = v.cloud(scene3d.CLOUD_NODE)
                    base, _ = v.cloud("/world/points")
                    np.testing.assert_array_equal(pts, base)  # the RGB cloud's points, which it hides
                    assert v.clouds["/world/points"]["visible"] is False
                    np.testing.assert_array_equal(cols, expected(weights))
                    assert len(np.unique(cols, axis=0)) > 3  # the colours do vary over the cells

                check(alpha[0, :, p, :].mean(0))  # block 0, mean over heads (the default)
                # the three most attended cells with their weight and depth
                mean0 = alpha[0, :, p, :].mean(0)
                top = np.argsort(-mean0, kind="stable")[:3]
                depth = cell_depths(session.observation(st.episode, st.frame).depth.astype(np.float64), grid)
                k = top[0]
                row1 = f"| 1 | ({k // 8}, {k % 8}) | {float(mean0[k]):.4g} | {depth[k // 8, k % 8]:.3f} |"
                await v.wait_markdown(row1, timeout=10)
                # another block and head: the colours follow
                await v.set("Highlight", "block 1, head 1")
                await v.wait_markdown("block 1, head 1:", timeout=20)
                await v.wait(lambda v: np.array_equal(v.cloud(scene3d.CLOUD_NODE)[1], expected(alpha[1, 1, p, :])),
                             timeout=20)
                check(alpha[1, 1, p, :])
                # another frame: its points and its attention
                t = 2 if st.frame != 2 else 1
                await v.set("Frame", t)
                await v.wait_markdown(f"ready t={t}", timeout=60)
                alpha = session.analysis(st.policy, st.episode, t).attention.alpha
                hi = float(alpha[:, :, p, :].max())
                await v.wait(lambda v: np.array_equal(v.cloud(scene3d.CLOUD_NODE)[1], expected(alpha[1, 1, p, :])),
                             timeout=20)
                check(alpha[1, 1, p, :])
                # off: the node is removed and the RGB cloud is visible again
                await v.set(attention.CLOUD_LABEL, False)
                await v.wait(lambda v: v.cloud(scene3d.CLOUD_NODE) is None, timeout=20)
                assert v.clouds["/world/points"]["visible"] is True
                await v.set(attention.CLOUD_LABEL, True)
                await v.wait(lambda v: v.cloud(scene3d.CLOUD_NODE) is not None
                             and v.clouds["/world/points"]["visible"] is False, timeout=20)
                check(alpha[1, 1, p, :])
                # a control policy: no attention on the cloud, the checkbox disabled with a note
                await v.set("Policy", "tiny_mlp")
                await v.wait_markdown(attention.NO_CLOUD_NOTE, timeout=60)
                await v.wait(lambda v: v.cloud(scene3d.CLOUD_NODE) is None, timeout=20)
                assert v.clouds["/world/points"]["visible"] is True
                assert v.value(attention.CLOUD_LABEL).get("disabled") is True

        asyncio.run(run())
    finally:
        app.stop()


def _picture(v: HeadlessViewer, label: str) -> np.ndarray:
    """The GUI picture labelled ``label`` as the browser holds it, ``(H, W, 3)`` BGR."""
    import cv2

    data = v.value(label).get("_data")
    buf = np.frombuffer(data, np.uint8) if isinstance(data, (bytes, bytearray)) else np.asarray(data, np.uint8)
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)


def test_hidden_tabs_are_drawn_when_shown_and_a_frame_change_runs_no_backward(app_data):
    """A frame change draws what the user sees: the shown tab's pictures (Images) and the 3-D scene;
    the pictures of the hidden tabs wait and are drawn, for the frame shown, when the browser shows
    their tab. The frame change runs the forward pass only; the saliency's backward runs when a
    panel that shows saliency is drawn (the Saliency tab shown), and its numbers are the frame's."""
    from workbench.session import Session
    from workbench.viewer.app import ViewerApp
    from workbench.viewer.attention import highlight
    from workbench.viewer.saliency import OVERLAY_LABEL

    pols = app_data["policies"]
    session = Session([pols / "tiny_sp"], [app_data["stack"]])
    app = ViewerApp(session, port=0)
    try:
        url = f"ws://127.0.0.1:{app.port}"

        async def run() -> None:
            async with HeadlessViewer(url) as v:
                await v.wait_markdown("ready t=", timeout=60)
                (cv,) = app.clients.values()
                pol, eid, t0 = cv.state.policy, cv.state.episode, cv.state.frame
                blank = (8, 8, 3)
                assert _picture(v, "Attention maps").shape == blank  # hidden: never drawn
                assert _picture(v, OVERLAY_LABEL).shape == blank
                assert _picture(v, RGB_LABEL).shape != blank  # the Images tab, shown
                att = cv.attention
                built = []  # the Attention tab's costly texts (top cells, head table) as they are built
                top_cells, stats_table = att.top_cells, att.stats_table
                att.top_cells = lambda *a: built.append(("top", a[1].frame)) or top_cells(*a)
                att.stats_table = lambda *a: built.append(("stats",)) or stats_table(*a)
                t = 2 if t0 != 2 else 1
                await v.set("Frame", t)
                await v.wait_markdown(f"ready t={t}", timeout=60)
                assert _picture(v, "Attention maps").shape == blank
                assert session.cached_analysis(pol, eid, t) is None  # no backward ran
                assert session.cached_prediction(pol, eid, t).saliency is None
                await v.wait_markdown(f"grid, frame {t}.", timeout=10)  # the tab's text follows the frame
                # ... but its head table and most attended cells are not built while the tab is hidden
                assert built == [] and all(cv.pictures.deferred(h) for h in (att.stats, att.top, att.save))
                assert att.top.content == att.stats.content == "" and not v.has_markdown("Most attended depth cells")
                # the browser shows the Attention tab: its pictures and texts of frame t are drawn
                await v.set(RELAY_LABEL, "tab:Attention|0|0|0|0|5")
                await v.wait(lambda v: _picture(v, "Attention maps").shape != blank, timeout=30)
                await v.wait_markdown("Most attended depth cells", timeout=10)
                assert sorted(built) == [("stats",), ("top", t)]  # built once, for the frame shown
                hl_t = highlight(cv, cv.state)
                assert att.top.content == top_cells(cv.obs, cv.state, hl_t) and v.has_markdown(att.top.content)
                assert att.stats.content == stats_table(cv.analysis.attention.patch(*hl_t.patch).stats)
                await v.wait_markdown(att.stats.content, timeout=10)  # its own message, maybe after the top cells'
                assert not cv.pictures.deferred(att.top)
                at_t = _picture(v, "Attention maps")
                np.testing.assert_array_equal(at_t[..., ::-1], cv.attention.maps.image)  # what the panel drew
                # while it is shown, a frame change draws it before the status line says ready
                await v.set("Frame", t0)
                await v.wait_markdown(f"ready t={t0}", timeout=60)
                assert not np.array_equal(_picture(v, "Attention maps"), at_t)
                np.testing.assert_array_equal(_picture(v, "Attention maps")[..., ::-1], cv.attention.maps.image)
                assert ("top", t0) in built and att.top.content == top_cells(cv.obs, cv.state, highlight(cv, cv.state))
                await v.wait_markdown(att.top.content, timeout=10)
                assert session.cached_analysis(pol, eid, t0) is None
                # the Saliency tab: the backward runs now, and the panel shows that frame's numbers
                await v.set(RELAY_LABEL, "tab:Saliency|0|0|0|0|6")
                await v.wait(lambda v: _picture(v, OVERLAY_LABEL).shape != blank, timeout=60)
                full = session.cached_analysis(pol, eid, t0)
                assert full is not None
                d = full.saliency.to_dict(include_maps=False)
                await v.wait_markdown(f"objective 0.5‖A‖² = {d['objective']:.4g}", timeout=10)
                np.testing.assert_array_equal(full.actions, session.cached_prediction(pol, eid, t0).actions)
                # a support box drawn on the Images tab: the Support tab computes and shows it when shown
                await v.set("Draw a target box (click two corners on the RGB image)", True)
                await v.wait_markdown("Click the **first corner**", timeout=10)
                await v.set(RELAY_LABEL, "tab:Images|0|0|0|0|8")
                await v.set(RELAY_LABEL, f"{RGB_LABEL}|60|30|256|128|9")
                await v.wait_markdown("click the **opposite corner**", timeout=10)
                await v.set(RELAY_LABEL, f"{RGB_LABEL}|150|90|256|128|10")
                await v.wait(lambda v: cv.state.box is not None, timeout=10)
                await asyncio.sleep(0.5)
                assert _picture(v, "Saliency response, target cells and hot cells").shape == blank
                await v.set(RELAY_LABEL, "tab:Support|0|0|0|0|11")
                await v.wait_markdown("N_eff", timeout=30)
                await v.wait(lambda v: _picture(v, "Saliency response, target cells and hot cells").shape != blank,
                             timeout=10)
                await v.set(RELAY_LABEL, "tab:Saliency|0|0|0|0|12")
                # a pop-out window's tab is not a tab of the panels: the Saliency tab stays the shown one
                await v.set(RELAY_LABEL, "tab:Saliency (pop-out)|0|0|0|0|13")
                await v.set("Frame", t)
                await v.wait_markdown(f"ready t={t}", timeout=60)
                assert session.cached_analysis(pol, eid, t) is not None  # drawn: the tab is still shown

        asyncio.run(run())
    finally:
        app.stop()
