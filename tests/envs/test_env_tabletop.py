"""The MuJoCo tabletop: camera geometry against the renderer, reproducibility, spec, errors."""

from __future__ import annotations

import numpy as np
import pytest

from stereopatch.envs import Env, make_env
from stereopatch.envs.tabletop import TABLE_Z
from stereopatch.core.geometry import backproject, intrinsics_from_fovy, project


@pytest.fixture(scope="module")
def stack_env():
    env = make_env("stack_extract")
    yield env
    env.close()


def test_observation_shapes_and_spec(stack_env):
    obs = stack_env.reset(0)
    obs.validate()
    spec = stack_env.spec
    assert isinstance(stack_env, Env)
    assert obs.rgb.shape == (160, 320, 3) and obs.depth.dtype == np.float32
    assert obs.rgb_right.shape == obs.rgb.shape and obs.wrist.shape == (64, 64, 3)
    assert obs.state.shape == (spec.state_dim,) == (4,) and spec.action_dim == 4
    assert spec.camera_names[0] == "left" and spec.image_sizes["wrist"] == (64, 64)
    assert np.allclose(obs.camera.K, intrinsics_from_fovy(stack_env.config.fovy, 320, 160))
    # right camera: the left one shifted by the baseline along the left camera's x axis
    right = obs.extras["camera_right"]
    d = right.T_world_from_cam[:3, 3] - obs.camera.T_world_from_cam[:3, 3]
    assert np.allclose(d, spec.stereo_baseline * obs.camera.T_world_from_cam[:3, 0])
    assert np.allclose(right.T_world_from_cam[:3, :3], obs.camera.T_world_from_cam[:3, :3])
    assert spec.to_dict()["task"] == "stack_extract"
    near, far = spec.depth_range
    valid = obs.depth[obs.depth > 0]
    assert near <= valid.min() and valid.max() <= far


def test_table_plane_backprojects_to_its_height(stack_env):
    obs = stack_env.reset(1)
    seg = stack_env.render_segmentation("left")
    table = seg == stack_env.model.geom("table").id
    assert table.mean() > 0.5
    pts, mask = backproject(obs.depth, obs.camera)
    err = np.abs(pts[table & mask][:, 2] - TABLE_Z)
    assert err.max() < 0.002, f"table plane off by up to {err.max() * 1000:.2f} mm"


@pytest.mark.parametrize("n_blocks,location", [(1, 0), (4, 2)])
def test_block_corners_project_onto_the_rendered_block(stack_env, n_blocks, location):
    obs = stack_env.reset(2, options={"n_blocks": n_blocks, "location": location})
    seg = stack_env.render_segmentation("left")
    top = stack_env._blocks[n_blocks - 1]
    vs, us = np.nonzero(seg == top)
    assert us.size > 50
    uv, z = project(stack_env.block_corners(-1), obs.camera)
    assert (z > 0).all()
    # the silhouette of a box is the hull of its projected corners: the first / last pixel centres
    # inside it lie less than one pixel inside the projected extents (never outside them)
    lo = np.array([us.min(), vs.min()]) - uv.min(axis=0)
    hi = uv.max(axis=0) - np.array([us.max(), vs.max()])
    assert (lo > -0.05).all() and (lo < 1.0).all(), lo
    assert (hi > -0.05).all() and (hi < 1.0).all(), hi
    # the top block's centre projects onto its own pixels, at its rendered depth
    c = stack_env.task_state()["top_pos"] + np.array([0, 0, stack_env.task_state()["block_half"][2]])
    (u, v), zc = project(c[None], obs.camera)[0][0], project(c[None], obs.camera)[1][0]
    assert seg[int(round(v)), int(round(u))] == top
    assert abs(obs.depth[int(round(v)), int(round(u))] - zc) < 1e-3


def test_seeded_reset_is_reproducible(stack_env):
    a = [0.1, 0.0, 0.15, 0.0]
    o1 = stack_env.reset(7)
    s1, _ = stack_env.step(a)
    o2 = stack_env.reset(7)
    s2, _ = stack_env.step(a)
    for x, y in ((o1, o2), (s1, s2)):
        assert np.array_equal(x.rgb, y.rgb) and np.array_equal(x.depth, y.depth)
        assert np.array_equal(x.wrist, y.wrist) and np.array_equal(x.state, y.state)
    o3 = stack_env.reset(8)
    assert not np.array_equal(o1.depth, o3.depth) or not np.array_equal(o1.state, o3.state)


def test_step_moves_towards_the_target_and_clips(stack_env):
    obs = stack_env.reset(3)
    start = obs.state[:3].copy()
    goal = start + np.array([-0.05, 0.0, 0.0])
    for _ in range(6):
        obs, info = stack_env.step([*goal, 0.0])
    assert np.linalg.norm(obs.state[:3] - goal) < 0.004
    assert info.step == 6 and not info.done and set(info.milestones) == {"reach", "grasp", "lift"}
    # out-of-bounds targets are clipped to the workspace
    for _ in range(15):
        obs, _ = stack_env.step([5.0, 0.0, 0.2, 0.0])
    assert obs.state[0] <= stack_env.spec.workspace_high[0] + 0.003
    with pytest.raises(ValueError, match="4 values"):
        stack_env.step([0.0, 0.0])
    with pytest.raises(ValueError, match="non-finite"):
        stack_env.step([np.nan, 0.0, 0.1, 0.0])


def test_unknown_task_lists_the_known_ones():
    with pytest.raises(KeyError, match="known tasks: pick_place, robosuite/Lift, robosuite/NutAssemblySquare, robosuite/PickPlaceCan, "
                                        "robosuite/Stack, stack_extract"):
        make_env("stack_extrac")
    with pytest.raises(KeyError, match="known presets"):
        make_env("pick_place", preset="huge")


def test_paper_preset_and_options():
    env = make_env("pick_place", preset="paper", render=False, split="held_out")
    try:
        assert env.spec.image_sizes["left"] == (320, 640)
        assert env.camera("left").width == 640
        obs = env.reset(0)
        assert env.task_state()["position_kind"] in ("between", "beyond")
        env.reset(0, options={"anchor": 4})
        assert np.allclose(env.task_state()["object_pos"][:2], env.anchors[4], atol=1e-3)
        assert obs.rgb.shape == (320, 640, 3)
    finally:
        env.close()
    with pytest.raises(TypeError, match="unknown options"):
        make_env("stack_extract", resolution=3)


def test_spec_and_outcome_round_trip(stack_env):
    import json

    from stereopatch.envs.base import EnvSpec, StepInfo

    spec = stack_env.spec
    back = EnvSpec.from_dict(json.loads(json.dumps(spec.to_dict())))
    assert back.to_dict() == spec.to_dict()
    assert np.array_equal(spec.clip_action([9, -9, 9, 2]), spec.action_high * [1, 0, 1, 1] + spec.action_low * [0, 1, 0, 0])
    out = StepInfo(success=False, milestones={"reach": True}, failure="multi", done=True, step=5).outcome()
    assert out == {"success": False, "milestones": {"reach": True}, "failure_class": "multi", "steps": 5}


def test_reach_is_the_block_between_the_fingers(stack_env):
    """``between_fingers``: the box overlaps the space between the pads (2 mm tolerance), any yaw."""
    import mujoco

    env = stack_env
    env.reset(seed=3, options={"n_blocks": 1})
    m, d = env.model, env.data
    top = env._blocks[0]
    pl, pr = m.geom("pad_l").id, m.geom("pad_r").id
    pad = m.geom_size[pl][:3]
    centre = 0.5 * (d.geom_xpos[pl] + d.geom_xpos[pr])
    gap = 0.5 * abs(d.geom_xpos[pl][1] - d.geom_xpos[pr][1]) - pad[1]
    half = m.geom_size[top][:3].copy()
    qadr = m.jnt_qposadr[m.body_jntadr[m.geom_bodyid[top]]]

    def place(offset, yaw=0.0):
        d.qpos[qadr:qadr + 3] = centre + np.asarray(offset, dtype=np.float64)
        d.qpos[qadr + 3:qadr + 7] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
        mujoco.mj_forward(m, d)
        return env.between_fingers(top)

    assert place((0, 0, 0))
    for axis, reach in [(0, pad[0] + half[0]), (1, gap + half[1]), (2, pad[2] + half[2])]:
        for sign in (1, -1):
            off = np.zeros(3)
            off[axis] = sign * (reach + 0.001)
            assert place(off), (axis, sign)
            off[axis] = sign * (reach + 0.003)
            assert not place(off), (axis, sign)
    # yawed by 90 degrees, the box's y size is what reaches along x
    assert place((pad[0] + half[1] + 0.001, 0, 0), yaw=np.pi / 2)
    assert not place((pad[0] + half[1] + 0.003, 0, 0), yaw=np.pi / 2)


def test_a_grasp_high_on_the_block_has_reached_it():
    """Closing with the grasp point 2.8 cm above the block's centre still grasps and lifts it; reach
    must hold too (a test on the grasp point near the centre would miss it)."""
    env = make_env("pick_place", render=False)
    try:
        env.reset(seed=1, options={"anchor": 4})
        p = env.data.geom_xpos[env._obj].copy()
        assert env.HALF + 0.005 < 0.028  # outside the block's box, even grown by 5 mm
        for z, grip, n in [(0.08, 0.0, 40), (0.028, 0.0, 40), (0.028, 1.0, 15), (0.088, 1.0, 20)]:
            for _ in range(n):
                _, info = env.step(np.array([p[0], p[1], p[2] + z, grip]))
        assert info.milestones["grasp"] and info.milestones["lift"]
        assert info.milestones["reach"]
    finally:
        env.close()


@pytest.mark.parametrize("preset", ["compact", "paper", "pretrained", "pretrained_vitdepth"])
def test_every_policy_preset_has_an_env(preset):
    """An env made for any named policy preset renders the observation size that preset's policy
    takes (a study or `collect` with a new preset must not fail at env construction)."""
    from stereopatch.core.config import PRESETS

    env = make_env("stack_extract", preset=preset, render=False)
    try:
        assert env.spec.image_sizes["left"] == tuple(PRESETS[preset].perception.image_size)
    finally:
        env.close()
