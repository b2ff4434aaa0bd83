"""Tiny policy configs and synthetic observations for the policy tests (seconds on a CPU)."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from stereopatch.core.config import ACTConfig, DPConfig, EncoderConfig, FusionConfig, PerceptionConfig, PolicyConfig, WristConfig
from stereopatch.core.normalize import NormStats
from stereopatch.model.policy import build_policy
from stereopatch.core.types import CameraModel, Observation

H, W = 16, 32  # images for a 4x8 grid at patch 4
STATE, ACTION, CHUNK = 3, 2, 6


def tiny_cfg(head: str = "act", variant: str = "stereopatch", **kw) -> PolicyConfig:
    perc = PerceptionConfig(
        variant=variant, grid=(4, 8), image_size=(H, W),
        rgb=EncoderConfig(kind="compact_rgb", width=16, patch=4, layers=2, seed=1),
        depth=EncoderConfig(kind="compact_depth", width=16, patch=4, layers=2, seed=2),
        fusion=FusionConfig(width=16, heads=2, blocks=2, ffn_mult=2))
    cfg = PolicyConfig(
        name=f"tiny_{head}_{variant}", perception=perc,
        wrist=WristConfig(image_size=(16, 16), channels=(8, 16), tokens=4), head=head,  # type: ignore[arg-type]
        act=ACTConfig(d_model=32, nheads=2, enc_layers=1, dec_layers=2, cvae_layers=1, ffn_dim=64, latent_dim=8,
                      dropout=0.0, token_pool=2),
        # clip_sample off: an untrained DP's first x0 estimate is huge, and clipping would saturate every
        # action at +-1 and hide the differences these tests look for (the clip is tested on its own)
        dp=DPConfig(down_dims=(16, 32), kernel_size=5, n_groups=4, cond_dim=32, step_embed_dim=16, token_dim=16,
                    token_code=4, token_pool=2, inference_steps=4, clip_sample=False),
        state_dim=STATE, action_dim=ACTION, chunk=CHUNK, n_action_steps=3,
        temporal_ensemble=0.01 if head == "act" else None)
    return dataclasses.replace(cfg, **kw)


def tiny_stats() -> NormStats:
    rng = np.random.default_rng(7)
    return NormStats.from_arrays(rng.normal(0.5, 2.0, (64, STATE)), rng.uniform(-3.0, 1.0, (64, ACTION)))


def tiny_policy(head: str = "act", variant: str = "stereopatch", seed: int = 0, **kw):
    return build_policy(tiny_cfg(head, variant, **kw), tiny_stats(), seed=seed).eval()


def make_obs(rng: np.random.Generator) -> Observation:
    K = np.array([[20.0, 0, (W - 1) / 2], [0, 20.0, (H - 1) / 2], [0, 0, 1]])
    return Observation(rgb=rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
                       depth=(0.8 + 0.2 * rng.random((H, W))).astype(np.float32),
                       wrist=rng.integers(0, 256, (24, 24, 3), dtype=np.uint8),
                       state=rng.normal(0.5, 2.0, STATE).astype(np.float32),
                       camera=CameraModel(K=K, T_world_from_cam=np.eye(4), width=W, height=H))


def obs_list(n: int, seed: int = 0) -> list[Observation]:
    rng = np.random.default_rng(seed)
    return [make_obs(rng) for _ in range(n)]


def actions_for(policy, n: int, seed: int = 0) -> torch.Tensor:
    """Demonstration-like actions ``(n, horizon, A)`` in robot units (smooth random curves)."""
    rng = np.random.default_rng(seed + 100)
    t = np.linspace(0, 1, policy.horizon)[None, :, None]
    a = rng.uniform(-3.0, 1.0, (n, 1, ACTION)) + rng.normal(0, 0.8, (n, 1, ACTION)) * np.sin(3 * t + rng.uniform(0, 3, (n, 1, ACTION)))
    return torch.tensor(np.clip(a, -3.0, 1.0), dtype=torch.float32)


def tiny_act_head(d=32, heads=2, ffn=64, enc=2, dec=1, chunk=5, seed=0):
    """A small ACT head in eval mode with non-zero biases, as after training (the fast path's folds
    use b_v, b_o, b_q, b_k)."""
    from stereopatch.heads.act import ACTHead

    torch.manual_seed(seed)
    cfg = ACTConfig(d_model=d, nheads=heads, enc_layers=enc, dec_layers=dec, cvae_layers=1, ffn_dim=ffn,
                    latent_dim=8, dropout=0.1)
    h = ACTHead(cfg, state_dim=3, action_dim=4, chunk=chunk).eval()
    with torch.no_grad():
        for p in h.parameters():
            if p.ndim == 1:
                p.normal_(0.0, 0.2)
    return h


def plain_actions(h, O, pos):
    """The head's plain (unfused) forward: the reference every fast path is compared with."""
    with torch.no_grad():
        return h(O, pos, fast=False)[0]
