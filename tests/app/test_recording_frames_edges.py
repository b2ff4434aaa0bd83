"""Frames of an episode that a live rollout recorded, at its edges, through a real ``workbench serve``.

A rollout stopped before its first control step (started paused, then stopped) leaves a recorded,
registered episode with no frames. Asking it for a frame is the same client error as asking any
episode for a frame past its last one: one status (the 400 the frame routes document), one message
naming the range, on the JSON route and the image route alike; the episode itself is listed and
answered normally.
"""

from __future__ import annotations

import re
import time
from urllib.parse import quote

import httpx
import pytest
from servers import Served
from test_api_fuzz import UNSTATABLE

from workbench.episodes import check_frame

pytestmark = pytest.mark.slow
PAST_THE_END = UNSTATABLE["frame past the episode's end"]  # the rule the fuzz test lets a valid request be refused for


def test_an_empty_episode_refuses_every_frame_as_past_its_end():
    with pytest.raises(ValueError) as e:
        check_frame("served:expert_x_stopped", 0, 0)
    assert re.search(PAST_THE_END, str(e.value)) and "with 0 frames" in str(e.value), str(e.value)
    with pytest.raises(ValueError, match=r"frame -1 is out of range .* with 0 frames"):
        check_frame("e", 0, -1, negative=True)
    assert check_frame("e", 3, -1, negative=True) == 2


def _wait(fn, timeout: float = 90.0, what: str = ""):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        got = fn()
        if got:
            return got
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


def test_frames_of_a_rollout_stopped_before_its_first_step(app_data):
    args = ["--episodes", str(app_data["stack"]), "--data-root", str(app_data["root"]), "--no-warm"]
    with Served(args) as s, httpx.Client(base_url=s.api, timeout=120) as c:
        r = c.post("/api/rollout/start", json={"env": "sim:stack_extract", "policy": "expert", "episodes": 1,
                                               "seed": 4, "rate": 0, "max_steps": 3, "start_paused": True})
        assert r.status_code == 200, r.text
        # reset and recording opened, then it waits for a start or a step: no frame written yet
        _wait(lambda: (st := c.get("/api/rollout/status").json())["state"] == "paused" and st["recording"],
              what="the paused run's open recording")
        assert c.post("/api/rollout/stop").status_code == 200
        ids = _wait(lambda: c.get("/api/rollout/status").json()["run_recorded"], what="the stopped run's episode")
        assert len(ids) == 1 and ids[0].endswith("_stopped"), ids
        eid = quote(ids[0], safe="/:")
        ep = c.get(f"/api/episodes/{eid}")
        assert ep.status_code == 200 and ep.json()["frames"] == 0, ep.text
        assert ids[0] in [e["id"] for e in c.get("/api/episodes").json()["episodes"]]
        for path in (f"/api/episodes/{eid}/frames/0", f"/api/episodes/{eid}/frames/2",
                     f"/api/episodes/{eid}/frames/0/rgb.png", f"/api/episodes/{eid}/frames/1/depth.png"):
            r = c.get(path)
            assert r.status_code == 400, (path, r.status_code, r.text)
            msg = r.json()["detail"]
            assert re.search(PAST_THE_END, msg) and ids[0] in msg and "with 0 frames" in msg, (path, msg)
        # the same rule, the same answer, as a frame past the end of an episode with frames
        n = c.get("/api/episodes/stack_extract:ep0").json()["frames"]
        r = c.get(f"/api/episodes/stack_extract:ep0/frames/{n}")
        assert r.status_code == 400 and re.search(PAST_THE_END, r.json()["detail"]), r.text
        # both routes document that 400 (the rule the schema cannot state)
        doc = c.get("/openapi.json").json()
        for route in ("/api/episodes/{episode_id}/frames/{t}", "/api/episodes/{episode_id}/frames/{t}/{image}.png"):
            assert "400" in doc["paths"][route]["get"]["responses"], route
        # the gallery's thumbnail of that recording: the same rule (it was a server error)
        rows = c.get("/api/gallery/episodes", params={"source": "recordings"}).json()
        idx = [r["index"] for r in rows["rows"] if r["recorded"]]
        assert len(idx) == 1, rows  # the stopped run is the only recording of this data root
        for q in ({}, {"frame": 0}):
            r = c.get("/api/gallery/thumb.png", params={"source": "recordings", "index": idx[0], "width": 288, **q})
            assert r.status_code == 400 and re.search(PAST_THE_END, r.json()["detail"]), (q, r.status_code, r.text)
        assert c.get("/api/health").status_code == 200  # and the server is fine
