"""Fixtures of the diagnostics tests (stand-ins live in diag_toys.py)."""

from __future__ import annotations

import numpy as np
import pytest
from diag_toys import CLI_HW, TinyTokenModel, tiny_policy


@pytest.fixture
def tiny_token_model():
    return TinyTokenModel()


@pytest.fixture(scope="session")
def setup(tmp_path_factory):
    """A tiny checkpoint (4x8 grid), a finer one (8x16) and four small stack_extract episodes."""
    from stereopatch.checkpoint.store import save_policy
    from stereopatch.data.store import EpisodeMeta, EpisodeWriter
    from stereopatch.core.types import CameraModel

    H, W = CLI_HW
    root = tmp_path_factory.mktemp("diag_cli")
    pol = save_policy(tiny_policy("act"), root / "policy")
    save_policy(tiny_policy("act", grid=(8, 16), seed=1), root / "policy_fine")
    K = np.array([[60.0, 0, (W - 1) / 2], [0, 60.0, (H - 1) / 2], [0, 0, 1]])
    cam = CameraModel(K=K, T_world_from_cam=np.eye(4), width=W, height=H)
    eps = root / "episodes"
    for name, n_blocks, loc in (("ep_a", 1, 0), ("ep_b", 3, 0), ("ep_c", 2, 1), ("ep_d", 4, 1)):
        rng = np.random.default_rng(n_blocks)
        meta = EpisodeMeta(fps=10, task="stack_extract", cameras={"rgb": cam}, action_names=["x", "y", "z", "gripper"],
                           extra={"task_state": {"n_blocks": n_blocks, "location": loc}})
        with EpisodeWriter(eps / name, meta, fsync=False) as w:
            for t in range(6):
                depth = np.full((H, W), 1.2, np.float32)
                depth[20:40, 30 + 40 * loc:50 + 40 * loc] = 1.2 - 0.04 * n_blocks
                w.append({"rgb": rng.integers(0, 255, (H, W, 3), dtype=np.uint8), "depth": depth,
                          "wrist": rng.integers(0, 255, (16, 16, 3), dtype=np.uint8),
                          "state": np.zeros(4, np.float32), "action": np.array([0, 0, 0, t < 4], np.float32)})
            w.close({"success": True})
    return {"policy": str(pol), "fine": str(root / "policy_fine"), "episodes": str(eps), "root": root}
