"""Automatic stack_extract pairing on small stored episodes."""

import numpy as np
import pytest

from stereopatch.data.store import EpisodeMeta, EpisodeWriter, open_episode
from workbench.diagnostics.pairing import approach_end, load_pairs, phase_frame, plan_stack_pairs, stack_info


def _write(path, n_blocks, location, frames=9, close_at=5, extra=True, task="stack_extract", height_m=None,
           hw=(16, 32)):
    rng = np.random.default_rng(n_blocks * 10 + location)
    meta = EpisodeMeta(fps=10, task=task, action_names=["x", "y", "z", "gripper"],
                       extra={"task_state": {"n_blocks": n_blocks, "location": location}} if extra else {})
    with EpisodeWriter(path, meta, fsync=False) as w:
        for t in range(frames):
            depth = np.full(hw, 1.2, np.float32)
            if height_m is not None:
                depth[6:10, 4 + 6 * location:8 + 6 * location] = 1.2 - height_m
            w.append({"rgb": rng.integers(0, 255, (*hw, 3), dtype=np.uint8), "depth": depth,
                      "wrist": np.zeros((8, 8, 3), np.uint8), "state": np.zeros(4, np.float32),
                      "action": np.array([0, 0, 0, 1.0 if t < close_at else 0.0], np.float32)})
        w.close({"success": True})
    return open_episode(path)


def test_pairs_same_location_different_heights(tmp_path):
    eps = [_write(tmp_path / "a", 1, 0), _write(tmp_path / "b", 3, 0), _write(tmp_path / "c", 2, 1),
           _write(tmp_path / "d", 2, 1, frames=5), _write(tmp_path / "e", 4, 1)]
    assert stack_info(eps[0]).to_dict() == {"location": 0, "height": 1.0, "source": "manifest.extra"}
    refs = plan_stack_pairs(eps, phases=(0.0, 0.5, 1.0))
    names = {(r.base_episode, r.donor_episode) for r in refs}
    assert names == {("a", "b"), ("c", "e"), ("d", "e")}  # c/d: same height; a/c: other location
    assert len(refs) == 9
    r = next(r for r in refs if r.base_episode == "d" and r.tau == 0.5)
    assert (r.base_frame, r.donor_frame) == (2, 4)  # round(0.5 * 4), round(0.5 * 8)
    pairs = load_pairs(refs, {e.name: e for e in eps})
    assert pairs[0].base.rgb.shape == (16, 32, 3) and pairs[0].base_ref["episode"] == refs[0].base_episode
    two = plan_stack_pairs(eps, max_pairs=2)
    assert len(two) == 2 and {r.location for r in two} == {0, 1}  # spread over the list, not its head


def test_gripper_phase_and_task_string_and_depth_fallback(tmp_path):
    ep = _write(tmp_path / "g", 2, 0, frames=12, close_at=8)
    assert approach_end(ep) == 8
    assert phase_frame(ep, 0.5, "gripper") == 4 and phase_frame(ep, 1.0, "time") == 11
    with pytest.raises(ValueError):
        phase_frame(ep, 0.5, "banana")
    t = _write(tmp_path / "t", 2, 0, extra=False, task="stack_extract n_blocks=3 location=2")
    assert stack_info(t).to_dict() == {"location": 2, "height": 3.0, "source": "task"}
    lo = _write(tmp_path / "lo", 1, 1, extra=False, height_m=0.04)
    hi = _write(tmp_path / "hi", 3, 1, extra=False, height_m=0.12)
    si_lo, si_hi = stack_info(lo), stack_info(hi)
    assert si_lo.source == "depth" and si_lo.height == pytest.approx(0.04, abs=1e-3)
    assert si_lo.location == si_hi.location
    refs = plan_stack_pairs([lo, hi], min_height_diff=0.02)
    assert refs and refs[0].base_episode == "lo"
    flat = _write(tmp_path / "flat", 1, 1, extra=False)
    assert stack_info(flat) is None


def test_simulator_replay_gives_exact_stack_facts(tmp_path):
    from stereopatch.envs import make_env

    env = make_env("stack_extract", render=False)
    try:
        want = []
        for seed in (3, 4):
            env.reset(seed)
            st = env.task_state()
            want.append((int(st["location"]), float(st["n_blocks"])))
    finally:
        env.close()
    for seed, (loc, n) in zip((3, 4), want):
        meta = EpisodeMeta(fps=10, task="stack_extract",
                           source={"recorder": "stereopatch collect", "simulator": "mujoco", "seed": seed, "options": {}})
        with EpisodeWriter(tmp_path / f"s{seed}", meta, fsync=False) as w:
            w.append({"depth": np.ones((8, 16), np.float32), "state": np.zeros(4, np.float32)})
        si = stack_info(open_episode(tmp_path / f"s{seed}"))
        assert si.source == "replay" and (si.location, si.height) == (loc, n)
