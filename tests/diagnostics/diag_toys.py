"""Tiny stand-ins with the interfaces the diagnostics consume (used before/alongside the real Policy)."""

from __future__ import annotations

import numpy as np
import torch

from stereopatch.core.types import CameraModel, Observation


class TinyTokenModel(torch.nn.Module):
    """A small differentiable ``(T_sp (B, N, C), wrist (B, N_w, C_w)) -> A_hat (B, H, A)`` function."""

    def __init__(self, N=8, C=4, N_w=4, C_w=3, H=5, A=3, seed=0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.w1 = torch.nn.Parameter(torch.randn(C, 6, generator=g, dtype=torch.float64))
        self.w2 = torch.nn.Parameter(torch.randn(N * 6 + N_w * C_w, H * A, generator=g, dtype=torch.float64) * 0.3)
        self.H, self.A = H, A

    def forward(self, T, W):
        h = torch.tanh(T.to(torch.float64) @ self.w1).flatten(1)
        z = torch.cat([h, (W.to(torch.float64) ** 2).flatten(1)], 1)
        return (torch.sin(z @ self.w2) + 0.1 * z @ self.w2).view(-1, self.H, self.A)


def make_obs(rng: np.random.Generator, H=32, W=64, state_dim=4, height=0.0) -> Observation:
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    depth = (1.0 - height + 0.05 * rng.random((H, W))).astype(np.float32)
    wrist = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
    K = np.array([[40.0, 0, (W - 1) / 2], [0, 40.0, (H - 1) / 2], [0, 0, 1]])
    cam = CameraModel(K=K, T_world_from_cam=np.eye(4), width=W, height=H)
    return Observation(rgb=rgb, depth=depth, wrist=wrist, state=rng.standard_normal(state_dim).astype(np.float32),
                       camera=cam)


class ToyImagePolicy:
    """A deterministic-ish toy ``predict(obs_list, noise)`` whose actions depend on depth, RGB, wrist,
    state and noise; batched and batch-1 calls agree exactly (row-independent math)."""

    H_chunk, A = 12, 3

    def __init__(self, seed=0):
        g = np.random.default_rng(seed)
        self.wd = g.standard_normal((16, self.H_chunk * self.A))
        self.wr = g.standard_normal((16, self.H_chunk * self.A)) * 0.1

    def _feat(self, x):
        x = np.asarray(x, np.float64)
        if x.ndim == 3:
            x = x.mean(-1) / 255.0
        h, w = x.shape
        return x.reshape(4, h // 4, 4, w // 4).mean((1, 3)).ravel()  # (16,)

    def predict(self, obs, noise):
        out = []
        for i, o in enumerate(obs):
            a = self._feat(o.depth) @ self.wd + self._feat(o.rgb) @ self.wr + o.state.sum() * 0.01
            a = a.reshape(self.H_chunk, self.A)
            if noise is not None:
                a = a + 0.5 * noise[i]
            out.append(a)
        a = np.stack(out)
        return a, a * 2.0 + 1.0

    def noise(self, n, seed):
        return np.random.default_rng(seed).standard_normal((n, self.H_chunk, self.A))


def tiny_policy_config(head: str = "act", grid=(4, 8), variant: str = "stereopatch", n_obs_steps: int = 1):
    """A policy config small enough to build and run in milliseconds (images ``grid * 16`` pixels)."""
    import dataclasses

    from stereopatch.core.config import ACTConfig, DPConfig, FusionConfig, WristConfig, compact_perception, get_preset

    perc = dataclasses.replace(compact_perception(variant, grid), fusion=FusionConfig(width=32, heads=2, blocks=2))
    return dataclasses.replace(
        get_preset("compact"), head=head, perception=perc, n_obs_steps=n_obs_steps,
        wrist=WristConfig(image_size=(16, 16), channels=(8, 16), tokens=4),
        act=ACTConfig(d_model=32, nheads=2, enc_layers=1, dec_layers=1, cvae_layers=1, ffn_dim=64, latent_dim=8,
                      dropout=0.0, token_pool=1),
        dp=DPConfig(down_dims=(16, 32), token_pool=2, token_dim=16, cond_dim=32, step_embed_dim=16),
        chunk=10, n_action_steps=5)


def tiny_policy(head: str = "act", grid=(4, 8), variant: str = "stereopatch", n_obs_steps: int = 1, seed: int = 0):
    from stereopatch.model.policy import build_policy

    return build_policy(tiny_policy_config(head, grid, variant, n_obs_steps), seed=seed)


CLI_HW = (64, 128)  # image size of the CLI test episodes (the tiny policies' 4x8 grid at 16 px)


def run_cli(capsys, *args):
    """Run ``workbench ARGS`` in process: ``(exit status, stdout, stderr)``."""
    from workbench.cli import main

    rc = main(list(args))
    cap = capsys.readouterr()
    return rc, cap.out, cap.err
