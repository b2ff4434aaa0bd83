"""The Closed loop tab's *Actions per inference* through the headless viewer client, on a real
``workbench serve`` with the bundled ``patch_mlp_act`` (chunk 10): a value over the chunk is refused
with the reason and starts nothing; 4 reaches the started probe (its settings, both arms' results
headers, the summary and the tab's own lines); 0 starts one with the policy's own execution."""

from __future__ import annotations

import asyncio
import json
import re
from pathlib import Path

import pytest
from servers import Served

from stereopatch.evaluation.paired import arm_paths
from stereopatch.evaluation.results import read_results
from workbench.viewer.closed_loop import CELLS, N_STEPS, START, reuse_steps
from workbench.viewer.wsclient import HeadlessViewer

pytestmark = pytest.mark.slow

ACT = Path(__file__).resolve().parents[2] / "sample_data" / "policies" / "patch_mlp_act"


def _started(v: HeadlessViewer, before: set[str]) -> str | None:
    """The id of a probe the tab says it started, other than those in ``before``."""
    for c in v.markdown.values():
        m = re.match(r"started probe \*\*(\S+?)\*\*", c)
        if m and m.group(1) not in before:
            return m.group(1)
    return None


def test_the_tabs_actions_per_inference_reach_the_started_probe(app_data, tmp_path):
    rec = tmp_path / "rec"
    with Served(["--policy", str(app_data["policies"] / "tiny_sp"), str(ACT), "--episodes", str(app_data["stack"]),
                 "--no-warm", "--recordings", str(rec)], timeout=180) as s:

        async def run() -> list[str]:
            async with HeadlessViewer(f"ws://127.0.0.1:{s.info['viewer_port']}") as v:
                await v.wait(lambda v: START in v.labels and N_STEPS in v.labels, timeout=180)
                await v.set("Probe policy", "patch_mlp_act")
                await v.set("Intervention", "depth-edit")
                await v.set(CELLS, "")  # the target's region
                await v.set("Start states", 1)
                await v.set(N_STEPS, 11)
                await v.set(START, True)
                await v.wait_markdown("cannot start the probe:** Actions per inference must be in 1..10 (the "
                                      "policy's chunk length is 10), got 11", timeout=120)
                assert not (rec / ".closed-loop").exists()  # nothing started
                ids: list[str] = []
                for n, seed in ((4, 100004), (0, 100000)):  # a seed of its own: the tab's line of this probe
                    await v.set(N_STEPS, n)
                    await v.set("First seed", seed)
                    await v.set(START, True)
                    await v.wait(lambda v: _started(v, set(ids)) is not None, timeout=120)
                    ids.append(_started(v, set(ids)))
                    line = next(c for c in v.markdown.values() if c.startswith(f"started probe **{ids[-1]}**"))
                    assert line.endswith("; 4 actions per inference)") is (n == 4), line

                    def this(c: str, seed: int = seed) -> bool:
                        return c.startswith("**patch_mlp_act**") and f"from seed {seed}; " in c

                    await v.wait(lambda v: any(this(c) and "state finished;" in c for c in v.markdown.values()),
                                 timeout=300)
                    head = next(c for c in v.markdown.values() if this(c))
                    assert ("4 actions per inference; state finished" in head) is (n == 4), head
                return ids

        ids = asyncio.run(run())
    for pid, want in zip(ids, (4, None)):
        folder = rec / ".closed-loop" / pid
        assert json.loads((folder / "settings.json").read_text())["n_action_steps"] == want
        assert json.loads((folder / "probe.json").read_text())["n_action_steps"] == want
        for arm, path in arm_paths(folder / "probe.json").items():
            rf = read_results(path)
            assert rf.campaign.get("n_action_steps") == want and rf.campaign["probe"]["arm"] == arm


@pytest.mark.parametrize("value, want", [(0, None), (None, None), ("", None), (0.0, None), (3, 3), (3.0, 3)])
def test_the_input_as_n_action_steps(value, want):
    assert reuse_steps(value) == want


@pytest.mark.parametrize("value", [2.5, "abc"])
def test_a_value_that_is_no_whole_number_is_refused_naming_the_input(value):
    from stereopatch.evaluation.paired import ProbeError

    with pytest.raises(ProbeError, match=r"^Actions per inference must be a whole number \(0: the policy's own "
                                         r"execution\), got "):
        reuse_steps(value)
