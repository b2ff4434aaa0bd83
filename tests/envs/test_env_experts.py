"""Scripted experts: success on a few seeds per task, bounded phases, failure classes."""

from __future__ import annotations

import numpy as np
import pytest

from stereopatch.envs import make_env, make_expert
from stereopatch.envs.experts import run_expert_episode


@pytest.fixture(scope="module")
def envs():
    out = {t: make_env(t, render=False) for t in ("stack_extract", "pick_place")}
    yield out
    for e in out.values():
        e.close()


@pytest.mark.parametrize("task,max_steps", [("stack_extract", 60), ("pick_place", 100)])
def test_expert_succeeds_quickly(envs, task, max_steps):
    env = envs[task]
    expert = make_expert(env)
    for seed in range(6):
        info = run_expert_episode(env, expert, seed)
        assert info.success and info.failure is None and info.done, (seed, info)
        assert all(info.milestones.values()), info.milestones
        assert set(info.milestones) == set(env.milestone_names)
        assert info.step <= max_steps  # every phase is bounded in time: no hovering


def test_expert_every_stack_height_and_location(envs):
    env = envs["stack_extract"]
    expert = make_expert(env, seed=0)
    for n in range(1, 5):
        info = run_expert_episode(env, expert, 10 + n, options={"n_blocks": n, "location": n})
        assert info.success, (n, info)
        assert info.extras["n_blocks"] == n
        lift = info.extras["lift_m"]
        assert lift[-1] >= 0.05 and all(abs(x) < 0.01 for x in lift[:-1])


def test_pick_place_held_out_positions(envs):
    env = envs["pick_place"]
    expert = make_expert(env)
    kinds = set()
    for seed, split in ((0, "between"), (1, "beyond"), (2, "heldout")):
        info = run_expert_episode(env, expert, seed, options={"split": split})
        assert info.success, (split, info)
        kinds.add(env.task_state()["position_kind"])
    assert {"between", "beyond"} <= kinds
    lo = np.min(env.anchors, axis=0) - env.BEYOND - 1e-9
    hi = np.max(env.anchors, axis=0) + env.BEYOND + 1e-9
    rng = np.random.default_rng(0)
    for _ in range(50):
        p, kind = env.sample_position(rng, "beyond")
        assert kind == "beyond" and (p >= lo).all() and (p <= hi).all()
        p, _ = env.sample_position(rng, "between")
        assert np.min(np.linalg.norm(env.anchors - p, axis=1)) >= 0.02


@pytest.mark.parametrize("dz,failure", [(-0.042, "multi"), (0.04, "empty")])
def test_stack_extract_failure_classes(envs, dz, failure):
    env = envs["stack_extract"]
    expert = make_expert(env, noise=0.0, grasp_dz=dz)
    info = run_expert_episode(env, expert, 3, options={"n_blocks": 3})
    assert not info.success and info.failure == failure and info.done


def test_expert_noise_varies_demonstrations(envs):
    env = envs["pick_place"]
    acts = []
    for s in (0, 1):
        env.reset(5)
        ex = make_expert(env, seed=s)
        ex.reset()
        acts.append(np.array([ex.act() for _ in range(5)]))
    assert not np.allclose(acts[0], acts[1])
    assert np.abs(acts[0] - acts[1]).max() < 0.02


def test_stack_top_stays_visible_while_the_grasp_height_is_decided():
    env = make_env("stack_extract", image_size=(80, 160))
    try:
        expert = make_expert(env)
        for seed in (0, 1):
            obs = env.reset(seed, options={"n_blocks": 4 - seed})
            expert.reset(seed)
            top = env._blocks[env.task_state()["n_blocks"] - 1]
            n0 = (env.render_segmentation() == top).sum()
            info = env.info
            seen = []
            while expert.phase_name == "to_side":  # descends beside the stack to the grasp height
                obs, info = env.step(expert.act(obs, info))
                seen.append((env.render_segmentation() == top).sum() / n0)
            assert abs(obs.state[2] - env.task_state()["top_pos"][2]) < 0.01  # at grasp height
            assert min(seen) > 0.95, seen  # the palm never hides the stack top
    finally:
        env.close()
