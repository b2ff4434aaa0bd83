"""The patch label names what the open episode's task grasps, and a default selection belongs to its
episode: a switch to another episode takes that episode's default rather than carrying the old
episode's patch under the old episode's words (a pick_place episode labelled with "the stack")."""

from __future__ import annotations

from pathlib import Path

import pytest

from workbench.viewer import defaults


def _episode(path: Path, task: str, close_at: int = 5, xyz=(0.02, -0.01, 0.0)) -> Path:
    import numpy as np
    from app_toys import H, W, camera

    from stereopatch.data.store import EpisodeMeta, EpisodeWriter

    meta = EpisodeMeta(fps=10, task=task, cameras={"rgb": camera()},
                       state_names=["x", "y", "z", "opening"], action_names=["x", "y", "z", "gripper"])
    with EpisodeWriter(path, meta, fsync=False) as w:
        for t in range(close_at + 3):
            p = xyz if t == close_at else (0.0, 0.0, 0.3)
            w.append({"rgb": np.zeros((H, W, 3), np.uint8), "depth": np.ones((H, W), np.float32),
                      "wrist": np.zeros((16, 16, 3), np.uint8), "state": np.array([*p, 0.04], np.float32),
                      "action": np.array([*p, 1.0 if t >= close_at else 0.0], np.float32)})
    return path


def test_the_default_note_names_what_the_episodes_task_grasps(tmp_path):
    from workbench.session import Session

    _episode(tmp_path / "a_stack", "stack_extract")
    _episode(tmp_path / "b_pick", "pick_place")
    _episode(tmp_path / "c_other", "wipe")
    s = Session([], [tmp_path])
    by = {e.rsplit("/", 1)[-1].split(":")[-1]: e for e in s.episode_ids()}
    assert defaults.grasp_note(s, by["a_stack"]) == "default: the stack grasped in this episode"
    assert defaults.grasp_note(s, by["b_pick"]) == "default: the object grasped in this episode"
    assert defaults.grasp_note(s, by["c_other"]) == "default: where the gripper first closes"
    assert defaults.grasp_note(s, None) == "default: where the gripper first closes"


def test_a_default_selection_is_not_carried_to_another_episode():
    carry = defaults.carry_selection
    stack_note = "default: the stack grasped in this episode"
    same = dict(old_grid=(4, 8), new_grid=(4, 8), old_hw=(64, 128), new_hw=(64, 128))
    grasp = lambda: (72.0, 40.0)  # noqa: E731 - the new episode's grasp pixel
    note = lambda: "default: the object grasped in this episode"  # noqa: E731
    # another episode of the same image size: its own default, under its own words
    cell, px, why = carry((100.0, 10.0), (0, 6), stack_note, same["old_grid"], same["new_grid"], same["old_hw"],
                          same["new_hw"], grasp, "p", new_episode=True, default_note=note)
    assert (cell, px, why) == ((2, 4), (72.0, 40.0), "default: the object grasped in this episode")
    # no grasp in the new episode: the grid's centre, said so
    cell, px, why = carry((100.0, 10.0), (0, 6), stack_note, (4, 8), (4, 8), (64, 128), (64, 128), lambda: None,
                          "p", new_episode=True, default_note=note)
    assert cell == (2, 4) and px == pytest.approx((71.5, 39.5)) and why == "default: the grid's centre"
    # a patch the user picked is carried over to the new episode (same image size), note kept
    assert carry((100.0, 10.0), (0, 6), "clicked", (4, 8), (4, 8), (64, 128), (64, 128), grasp, "p",
                 new_episode=True, default_note=note) == ((0, 6), (100.0, 10.0), "clicked")
    # the same episode (another policy): the default stays, words and all
    assert carry((100.0, 10.0), (0, 6), stack_note, (4, 8), (4, 8), (64, 128), (64, 128), grasp, "p",
                 new_episode=False, default_note=note) == ((0, 6), (100.0, 10.0), stack_note)
