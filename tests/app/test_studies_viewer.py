"""The Studies panel through the headless viewer client, on a tiny real pick_place study whose cell
keeps its policy: Open enables for it, records the episode again (its cameras those of the episode,
not all zeros), and then the viewer shows what was opened: the Policy and Episode dropdowns select
the opened policy and episode, the patch label names what a pick_place episode grasps (the object,
never the stack of the stack_extract episode shown before) and the automatic swap pairs are
pick_place pairs among the pick_place episodes. The study's stages run in-process (no Ray)."""

from __future__ import annotations

import asyncio
import re
import shutil

import numpy as np
import pytest
from servers import Served

from workbench.viewer.wsclient import HeadlessViewer

pytestmark = pytest.mark.slow

RAW = {"study": {"name": "tinypp", "task": "pick_place", "variants": ["stereopatch"]},
       "coverage": [{"anchors": 2, "demos_per_anchor": 1}],
       "train": {"steps": 4, "batch_size": 4, "val_fraction": 0.0, "threads": 1},
       "eval": {"seen": 1, "heldout": 1, "seed": 90000}}


@pytest.fixture(scope="module")
def studies(tmp_path_factory):
    """A finished pick_place study (2 demonstrations, 4 training steps, 2 evaluation episodes) and
    one stack_extract expert demonstration that closes the gripper (what the viewer opens on)."""
    import torch

    from stereopatch.envs.collect import collect_episodes
    from stereopatch.study import cells as C
    from stereopatch.study.runner import prepare
    from stereopatch.study.spec import parse_spec

    torch.set_num_threads(1)
    base = tmp_path_factory.mktemp("studies_viewer")
    root = base / "tinypp"
    cells = prepare(parse_spec(RAW), root, resume=False)
    C.collect_stage(cells[0], root)
    C.train_stage(cells[0], root)
    C.eval_stage(cells[0], root)
    stack = base / "stack"
    collect_episodes("stack_extract", 1, stack, seed=3, preset="compact", progress=False, fsync=False)
    return root, cells[0], stack


def _label(v: HeadlessViewer) -> str:
    return next((c for c in v.markdown.values() if c.startswith("**Selected patch")), "")


def test_open_selects_the_policy_and_episode_and_shows_the_episodes_task(studies, app_data):
    from stereopatch.data.episode import open_episode
    from stereopatch.envs import make_env
    from stereopatch.study import cells as C

    from workbench.viewer.studies import OPEN_LABEL
    from workbench.viewer.swaps import AUTO_LABEL

    root, cell, stack = studies
    shutil.rmtree(C.cell_dir(root, cell) / "episodes", ignore_errors=True)  # Open records it again
    demos = C.data_dir(root, cell)
    with Served(["--policy", str(app_data["policies"] / "tiny_sp"), "--episodes", str(stack), str(demos),
                 "--no-warm", "--study", str(root)], timeout=180) as s:

        async def run() -> dict:
            async with HeadlessViewer(f"ws://127.0.0.1:{s.info['viewer_port']}") as v:
                # opens on the stack_extract demonstration, its grasp patch: the stack
                await v.wait(lambda v: "· default: the stack grasped in this episode" in _label(v), timeout=180)
                # the cell keeps its policy: Open is enabled and no refusal is shown
                await v.wait_markdown(f"**{cell['name']}**: ", timeout=120)
                await v.wait(lambda v: v.value(OPEN_LABEL).get("disabled") is False, timeout=30)
                assert not v.has_markdown("Open is disabled")
                await v.set("Evaluation episode (index)", 1)
                await v.set(OPEN_LABEL, True)
                await v.wait_markdown("; see the Attention, Swaps and Support tabs", timeout=300)
                msg = next(c for c in v.markdown.values() if c.startswith("opened **"))
                eid, pol = re.match(r"opened \*\*(.+?)\*\* with policy \*\*(.+?)\*\* \(recorded again now\)", msg).groups()
                # a deep link to the opened view (workbench/viewer/links.py): its keys name it
                from urllib.parse import parse_qs, urlsplit

                q = parse_qs(urlsplit(re.search(r"\[link to this view\]\((.+?)\)$", msg).group(1)).query)
                assert (q["policy"], q["episode"], q["frame"]) == ([pol], [eid], ["0"])
                # the dropdowns select what was opened
                await v.wait(lambda v: v.value("Policy").get("value") == pol and v.value("Episode").get("value") == eid,
                             timeout=60)
                # the label: a pick_place episode's default is never the stack (the grasp of this
                # rollout, or the grid's centre when its gripper never closes)
                await v.wait(lambda v: f"of {pol} · default: " in _label(v), timeout=60)
                assert "the stack" not in _label(v)
                assert re.search(r"· default: (the object grasped in this episode|the grid's centre)$", _label(v))
                # the automatic pairs are the open episode's task's: 3 pick_place episodes, each with
                # the next, at 4 phases; the stack_extract demonstration takes no part
                await v.wait(lambda v: v.value(AUTO_LABEL).get("label") == "Automatic pairs (pick_place, all pick_place episodes)",
                             timeout=60)
                await v.set(AUTO_LABEL, True)
                await v.wait_markdown("automatic pairs** of pick_place episodes", timeout=300)
                auto = next(c for c in v.markdown.values() if "automatic pairs** of" in c)
                assert auto.startswith("**12 automatic pairs** of pick_place episodes"), auto
                assert "stack" not in auto.split("\n\n", 1)[1]
                # a pick_place demonstration: its expert grasps the object, and the label says so
                demo = next(e for e in v.value("Episode").get("options") if "tinypp" not in e and e != eid
                            and "stack" not in e)
                await v.set("Episode", demo)
                await v.wait(lambda v: _label(v).endswith("· default: the object grasped in this episode"), timeout=60)
                return {"episode": eid}

        asyncio.run(run())
    # the recorded episode's cameras are the episode's: as the simulator places them after the reset
    ep = open_episode(C.cell_dir(root, cell) / "episodes" / "eval_090001")
    assert ep.manifest.get("cameras", {}).get("rgb") is not None
    env = make_env("pick_place", preset=cell["preset"])
    try:
        env.reset(seed=90001, options={"split": "heldout"})
        want = env.camera("left").T_world_from_cam
    finally:
        env.close()
    got = ep.camera.T_world_from_cam
    assert np.abs(got[:3]).sum() > 0
    np.testing.assert_allclose(got, want, atol=1e-9)
