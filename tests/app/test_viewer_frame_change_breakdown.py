"""The Latency tab says where the viewer's last frame change went on the server: the observation read,
the model (stored features read, frozen features, fusion and wrist, head) or "cached: not run", each
panel's drawing and the rest, adding up to the milliseconds of the status line; its text is built
only while the tab is shown, and follows the frame changes from then on. And what a frame change
reads before its model can be read ahead: the next frame, after an idle pause only."""

from __future__ import annotations

import asyncio
import re

import pytest
from servers import Served

from workbench.viewer.latency import frame_change_rows
from workbench.viewer.relay import RELAY_LABEL
from workbench.viewer.wsclient import HeadlessViewer, _ready

pytestmark = pytest.mark.slow
EID = "stack_extract:ep1"


def _rows(text: str) -> dict[str, float]:
    return {m.group(1).strip(): float(m.group(2)) for m in re.finditer(r"^\| ([^|]+?) \| ([0-9.]+) \|$", text, re.M)}


def _breakdown(v: HeadlessViewer) -> str | None:
    return next((c for c in v.markdown.values() if c.startswith("**Last frame change**")), None)


def _status_ms(v: HeadlessViewer, t: int) -> float:
    line = next(c for c in v.markdown.values() if c.rstrip().endswith(f"ready t={t}") and f"{EID} frame " in c)
    return float(re.search(r"· (\d+) ms · ready", line).group(1))


def test_rows_add_up_and_split_the_model():
    timings = {"observation": 4.0, "analysis": 50.0, "ImagesPanel.support": 3.0, "ScenePanel.frame": 2.0,
               "ScenePanel.patch": 1.5, "ComparePanel.patch": 0.01}
    model = {"features_read": 5.0, "features": 1.0, "tokens": 20.0, "forward": 40.0, "bundle": 0.5, "total": 40.5}
    rows = dict(frame_change_rows(70.0, timings, model))
    assert rows["model: head"] == pytest.approx(19.0)  # forward - frozen features - fusion and wrist
    assert rows["model: the rest of the call"] == pytest.approx(50.0 - 5.0 - 1.0 - 20.0 - 19.0)
    assert rows["drawing: 3-D scene"] == pytest.approx(3.5) and rows["drawing: Images"] == pytest.approx(3.0)
    assert "drawing: Compare" not in rows  # under 0.05 ms
    top = ["observation read", "model", "drawing", "other"]
    assert sum(rows[k] for k in top) == pytest.approx(70.0)
    cached = dict(frame_change_rows(10.0, {"observation": 1.0, "analysis": 0.2}, None))
    assert cached["model (cached: not run)"] == pytest.approx(0.2) and "model: head" not in cached


def test_latency_tab_shows_the_last_frame_change(app_data):
    pols = app_data["policies"]
    with Served(["--policy", str(pols / "tiny_sp"), "--episodes", str(app_data["stack"]), "--no-warm"]) as s:
        url = f"ws://127.0.0.1:{s.info['viewer_port']}"

        async def run() -> None:
            async with HeadlessViewer(url) as v:
                await v.wait(lambda v: any("ready t=" in c for c in v.markdown.values()), 120)
                await v.set("Episode", EID)
                await v.wait(lambda v: _ready(v, 0, EID), 120)
                await v.set("Frame", 2)
                await v.wait(lambda v: _ready(v, 2, EID), 60)
                assert _breakdown(v) is None  # the Latency tab is hidden: its text is not built
                status_ms = _status_ms(v, 2)
                await v.set(RELAY_LABEL, "tab:Latency|0|0|0|0|1")
                await v.wait(lambda v: _breakdown(v) is not None, 30)
                text = _breakdown(v)
                assert text.startswith("**Last frame change** (frame 2): ")
                rows = _rows(text)
                assert {"observation read", "model", "model: stored features read", "model: frozen features",
                        "model: fusion and wrist", "model: head", "drawing", "drawing: Images", "drawing: 3-D scene", "other"} <= set(rows)
                total = float(re.search(r"\(frame 2\): (\d+) ms", text).group(1))
                assert total == status_ms  # the status line's figure for that frame change
                top = sum(rows[k] for k in ("observation read", "model", "drawing", "other"))
                assert abs(top - total) <= 0.5 + 0.05 * 4  # one-decimal rows against a whole-ms total
                assert rows["model: head"] > 0 and rows["model"] >= rows["model: head"] + rows["model: fusion and wrist"] - 0.2
                # shown, the tab follows the frame changes; a frame analysed before runs no model
                await v.set("Frame", 3)
                await v.wait(lambda v: (_breakdown(v) or "").startswith("**Last frame change** (frame 3)"), 60)
                await v.set("Frame", 2)
                await v.wait(lambda v: (_breakdown(v) or "").startswith("**Last frame change** (frame 2)"), 60)
                assert "model (cached: not run)" in _rows(_breakdown(v))

        asyncio.run(run())


def test_the_next_frame_is_read_ahead_after_an_idle_pause_only(app_data, monkeypatch):
    """After 50 ms without a request the viewer reads the next frame in the direction of the last
    frame change ahead (``Session.read_ahead``); frame changes that follow each other at once read
    nothing ahead (the read would delay them)."""
    from workbench.session import Session
    from workbench.viewer import app as viewer_app
    from workbench.viewer.app import ViewerApp

    idle = 1.0  # a longer idle time than the viewer's 50 ms: "at once" holds on a loaded machine too
    monkeypatch.setattr(viewer_app, "READ_AHEAD_IDLE_S", idle)

    session = Session([app_data["policies"] / "tiny_sp"], [app_data["stack"]])
    asked: list[int] = []
    real = session.read_ahead
    session.read_ahead = lambda name, eid, t: asked.append(int(t)) or real(name, eid, t)
    app = ViewerApp(session, port=0)
    try:
        async def run() -> None:
            async with HeadlessViewer(f"ws://127.0.0.1:{app.port}") as v:
                await v.wait(lambda v: any("ready t=" in c for c in v.markdown.values()), 120)
                await v.set("Episode", EID)
                await v.wait(lambda v: _ready(v, 0, EID), 120)
                await asyncio.sleep(1.5 * idle)
                assert asked[-1:] == [1]  # idle after frame 0: frame 1 read ahead
                assert session.cached_prediction("tiny_sp", EID, 1) is None  # read, not analysed
                asked.clear()
                for t in (3, 2):  # each request sent as soon as the frame before is ready
                    await v.set("Frame", t)
                    await v.wait(lambda v, t=t: _ready(v, t, EID), 60)
                assert 4 not in asked  # frame 3 was followed at once: nothing read ahead after it
                await asyncio.sleep(1.5 * idle)
                assert asked[-1:] == [1]  # after 3 -> 2 the direction is backwards

        asyncio.run(run())
    finally:
        app.stop()
