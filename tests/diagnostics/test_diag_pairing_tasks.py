"""Automatic swap pairs by task (``pairing.plan_pairs``): the pairs of the open episode's task, among
that task's episodes only: stack_extract stacks of different heights at one location, pick_place
each episode with the next one (the last with the first) at the same phases."""

import pytest
from test_diag_pairing import _write

from workbench.diagnostics.pairing import episode_task, plan_object_pairs, plan_pairs, plan_stack_pairs


def test_pairs_follow_the_task_and_use_only_its_episodes(tmp_path):
    stack = [_write(tmp_path / "s1", 1, 0), _write(tmp_path / "s2", 3, 0)]
    pick = [_write(tmp_path / n, 1, 0, frames=f, extra=False, task="pick_place") for n, f in
            (("p3", 9), ("p1", 5), ("p2", 7))]
    eps = stack + pick
    assert [episode_task(e) for e in eps] == ["stack_extract"] * 2 + ["pick_place"] * 3
    refs = plan_pairs("pick_place", eps, phases=(0.0, 1.0))
    # by name: p1 <- p2, p2 <- p3 and p3 <- p1, each at tau 0 and 1 (the last frame of each)
    assert [(r.base_episode, r.donor_episode, r.tau) for r in refs] == [
        ("p1", "p2", 0.0), ("p1", "p2", 1.0), ("p2", "p3", 0.0), ("p2", "p3", 1.0), ("p3", "p1", 0.0), ("p3", "p1", 1.0)]
    assert [(r.base_frame, r.donor_frame) for r in refs if r.tau == 1.0] == [(4, 6), (6, 8), (8, 4)]
    assert {r.location for r in refs} == {"object"}
    # stack_extract: only the stack episodes take part (as plan_stack_pairs over them alone)
    st = plan_pairs("stack_extract", eps, phases=(0.0,))
    assert [(r.base_episode, r.donor_episode) for r in st] == [("s1", "s2")]
    assert [r.to_dict() for r in st] == [r.to_dict() for r in plan_stack_pairs(stack, phases=(0.0,))]
    # two episodes: one pair per phase, not both directions; one episode: none
    assert [(r.base_episode, r.donor_episode) for r in plan_object_pairs(pick[1:], phases=(0.5,))] == [("p1", "p2")]
    assert plan_object_pairs(pick[:1]) == []
    assert len(plan_object_pairs(pick, phases=(0.0, 0.25, 0.5, 0.75), max_pairs=5)) == 5
    with pytest.raises(ValueError, match="no automatic swap pairs for task 'lift'; known: stack_extract, pick_place"):
        plan_pairs("lift", eps)


def test_pairs_join_only_episodes_whose_images_have_one_size(tmp_path):
    """A swap needs base and donor images of one size: episodes recorded at another camera size (a
    campaign's recordings beside the bundled ones) pair among themselves, never across."""
    small = [_write(tmp_path / n, 1, 0, extra=False, task="pick_place") for n in ("a1", "a2")]
    big = [_write(tmp_path / n, 1, 0, extra=False, task="pick_place", hw=(24, 48)) for n in ("b1", "b2", "b3")]
    refs = plan_pairs("pick_place", small + big, phases=(0.0,))
    assert [(r.base_episode, r.donor_episode) for r in refs] == [
        ("a1", "a2"), ("b1", "b2"), ("b2", "b3"), ("b3", "b1")]
    assert len(plan_pairs("pick_place", small + big, phases=(0.0, 1.0), max_pairs=3)) == 3
    assert plan_pairs("pick_place", small[:1] + big[:1]) == []  # one of each size: nothing to pair
