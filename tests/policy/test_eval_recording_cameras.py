"""A recorded evaluation episode stores the cameras of the episode itself: read after the reset.
Before an environment's first reset the simulator has not placed its cameras yet (their poses are
all zeros), so a campaign that read them first recorded an episode marked calibrated whose point
cloud collapses onto the origin."""

from __future__ import annotations

import numpy as np

from stereopatch.data.episode import open_episode
from stereopatch.envs import make_env
from stereopatch.evaluation.evaluate import Campaign, EpisodeRunner


def test_the_first_recorded_episode_stores_the_camera_pose_after_the_reset(tmp_path):
    env_kw = {"preset": "compact", "max_steps": 3}
    runner = EpisodeRunner(Campaign("expert", "stack_extract", 2, 7000, env_kw, str(tmp_path)))
    try:
        runner.run(0)  # the runner's first episode: its env was never reset before
    finally:
        runner.close()
    ep = open_episode(tmp_path / "eval_007000")
    ref = make_env("stack_extract", **env_kw)
    try:
        ref.reset(seed=7000, options={})
        want = {"rgb": ref.camera("left"), "rgb_right": ref.camera("right")}
    finally:
        ref.close()
    for key, cam in want.items():
        got = ep.cameras[key]
        assert got is not None, key
        assert np.abs(got.T_world_from_cam[:3]).sum() > 0, f"{key}: an all-zero pose"
        np.testing.assert_allclose(got.T_world_from_cam, cam.T_world_from_cam, atol=1e-9)
        np.testing.assert_allclose(got.K, cam.K, atol=1e-9)
    # a real rigid pose: rotation orthonormal, last row 0 0 0 1
    T = ep.camera.T_world_from_cam
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
    np.testing.assert_allclose(T[3], [0, 0, 0, 1], atol=1e-12)
