"""``workbench serve`` given a broken policy checkpoint starts anyway: the broken one is listed as
unloadable with its reason (start-up notes, /api/policies, the viewer's Data tab and status line),
the others load and are picked by default."""

from __future__ import annotations

import asyncio
import json
import shutil

import httpx
import pytest
from servers import Served

from workbench.viewer.wsclient import HeadlessViewer

pytestmark = pytest.mark.slow


def test_serve_lists_a_broken_policy_and_serves_the_others(app_data, tmp_path):
    bad = tmp_path / "weights_x"
    shutil.copytree(app_data["policies"] / "tiny_sp", bad)
    meta = json.loads((bad / "config.json").read_text())
    meta["weights"] = "x"
    (bad / "config.json").write_text(json.dumps(meta))
    reason = f"{bad / 'config.json'}: weights: expected an object, got 'x' (a string)"
    with Served(["--policy", str(bad), str(app_data["policies"] / "tiny_sp"), "--episodes", str(app_data["stack"]),
                 "--data-root", str(tmp_path), "--data-root", str(app_data["root"])]) as s:
        assert s.info["policies"] == ["weights_x", "tiny_sp"]
        assert any("note: policy 'weights_x' cannot be loaded" in ln and reason in ln for ln in s.lines)
        pols = {p["name"]: p for p in httpx.get(s.api + "/api/policies", timeout=10).json()["policies"]}
        assert not pols["weights_x"]["loadable"] and reason in pols["weights_x"]["error"]
        assert pols["tiny_sp"]["loadable"]
        url = f"ws://127.0.0.1:{s.info['viewer_port']}"

        async def run() -> None:
            async with HeadlessViewer(url) as v:
                await v.wait_markdown("frame 0 · tiny_sp", timeout=120)  # the loadable policy is the default
                await v.wait_markdown("**weights_x** cannot be loaded", timeout=30)  # Data tab
                await v.set("Policy", "weights_x")
                await v.wait_markdown("policy 'weights_x' cannot be loaded", timeout=60)  # status line

        asyncio.run(run())
        r = httpx.get(s.api + "/api/episodes/stack_extract:ep0/frames/0", params={"policy": "weights_x"}, timeout=30)
        assert r.status_code == 422 and reason in r.json()["detail"]
    assert s.proc.returncode is not None
