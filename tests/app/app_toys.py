"""Small fixtures for the app tests: synthetic calibrated episodes and untrained tiny policies."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from stereopatch.core.types import CameraModel

H, W = 64, 128  # image size of the tiny policies: grid (4, 8) x patch 16


def tiny_config(grid=(4, 8), variant: str = "stereopatch", head: str = "act"):
    from stereopatch.core.config import ACTConfig, DPConfig, FusionConfig, WristConfig, compact_perception, get_preset

    perc = dataclasses.replace(compact_perception(variant, grid), fusion=FusionConfig(width=32, heads=2, blocks=2))
    return dataclasses.replace(
        get_preset("compact"), head=head, perception=perc, n_obs_steps=1,
        wrist=WristConfig(image_size=(16, 16), channels=(8, 16), tokens=4),
        act=ACTConfig(d_model=32, nheads=2, enc_layers=1, dec_layers=1, cvae_layers=1, ffn_dim=64, latent_dim=8,
                      dropout=0.0, token_pool=1),
        dp=DPConfig(down_dims=(16, 32), token_pool=2, token_dim=16, cond_dim=32, step_embed_dim=16),
        chunk=6, n_action_steps=3)


def save_tiny_policy(path: Path, grid=(4, 8), variant: str = "stereopatch", seed: int = 0) -> Path:
    from stereopatch.checkpoint.store import save_policy
    from stereopatch.model.policy import build_policy

    pol = build_policy(tiny_config(grid, variant), seed=seed)
    save_policy(pol, path, training_state=False)
    return path


def camera() -> CameraModel:
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking straight down
    T[:3, 3] = (0.0, 0.0, 1.0)
    K = np.array([[110.0, 0, (W - 1) / 2], [0, 110.0, (H - 1) / 2], [0, 0, 1]])
    return CameraModel(K=K, T_world_from_cam=T, width=W, height=H)


def write_episode(path: Path, frames: int = 4, seed: int = 0, n_blocks: int = 1, location: int = 0) -> Path:
    from stereopatch.data.store import EpisodeMeta, EpisodeWriter

    rng = np.random.default_rng(seed)
    meta = EpisodeMeta(fps=10, task="stack_extract", cameras={"rgb": camera()},
                       state_names=["x", "y", "z", "opening"], action_names=["x", "y", "z", "gripper"],
                       extra={"n_blocks": n_blocks, "location": location})
    with EpisodeWriter(path, meta, fsync=False) as w:
        for t in range(frames):
            rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
            u0 = 20 + 12 * t  # a bright block moving right: frames differ visibly
            rgb[20:40, u0:u0 + 20] = (230, 60, 40)
            depth = np.full((H, W), 1.0, np.float32)
            depth[20:40, u0:u0 + 20] = 1.0 - 0.03 * n_blocks
            depth[0, 0] = 0.0  # one invalid pixel
            w.append({"rgb": rgb, "depth": depth, "wrist": rng.integers(0, 256, (16, 16, 3), dtype=np.uint8),
                      "state": np.array([0.01 * t, 0.0, 0.2, 0.04], np.float32),
                      "action": np.array([0.01 * t, 0.0, 0.2 - 0.01 * t, 0.0], np.float32)})
    return path


def make_data(root: Path) -> dict[str, Path]:
    """``root/policies/{tiny_sp, tiny_sp_g2, tiny_mlp}`` and ``root/episodes/stack_extract/ep{0,1,2}``."""
    pols = root / "policies"
    eps = root / "episodes" / "stack_extract"
    save_tiny_policy(pols / "tiny_sp", (4, 8))
    save_tiny_policy(pols / "tiny_sp_g2", (2, 4))
    save_tiny_policy(pols / "tiny_mlp", (4, 8), variant="patch_mlp")
    for i, nb in enumerate((1, 3, 2)):
        write_episode(eps / f"ep{i}", frames=4, seed=i, n_blocks=nb)
    return {"policies": pols, "episodes": root / "episodes", "stack": eps, "root": root}
