"""The viewer through a headless client speaking viser's websocket protocol (no browser)."""

from __future__ import annotations

import asyncio

import pytest
from servers import Served

from workbench.viewer.images import RGB_LABEL
from workbench.viewer.relay import RELAY_LABEL
from workbench.viewer.wsclient import HeadlessViewer

pytestmark = pytest.mark.slow


def test_viewer_frames_episodes_and_compare(app_data):
    pols = app_data["policies"]
    with Served(["--policy", str(pols / "tiny_sp"), str(pols / "tiny_mlp"), str(pols / "tiny_sp_g2"),
                 "--episodes", str(app_data["stack"]), "--no-warm"]) as s:
        url = f"ws://127.0.0.1:{s.info['viewer_port']}"

        async def run() -> dict:
            async with HeadlessViewer(url) as v:
                await v.wait_markdown("ready t=0", timeout=120)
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
                await v.set("Second policy", "tiny_mlp")
                await v.wait_markdown("RMS difference of the normalised chunks", timeout=60)
                await v.set("Policy", "tiny_mlp")  # a control: no attention maps, says so
                await v.wait_markdown("has no cross-attention", timeout=60)
                await v.set("Episode", "stack_extract:ep2")
                await v.wait_markdown("stack_extract:ep2 frame 0", timeout=60)
                return dict(v.markdown)

        md = asyncio.run(run())
        assert not any("**error:**" in c for c in md.values()), [c for c in md.values() if "error" in c]
