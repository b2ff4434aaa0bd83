"""Diffusion Policy head (Chi et al. 2023): a 1-D temporal conv UNet denoising action sequences.

- Noise-prediction network: ``eps(x_t, t, c)`` where ``x_t (B, H, A)`` is a noisy normalised action
  sequence over the horizon H, ``t`` the diffusion step and ``c`` the global condition. The UNet
  convolves over time (kernel 5, GroupNorm, Mish), halves the horizon at every level but the last
  (``down_dims`` widths), and every residual block is FiLM-modulated (per-channel scale and bias)
  by ``[step embedding ; observation feature]``.
- Observation feature (``obs_encoder``), from the layer-normalised ``O_t`` tokens (+ their learned
  positions):
  - ``token_code``: every token compressed to ``token_code`` channels, the codes flattened over all
    tokens (spatial layout kept) and mapped to ``cond_dim``;
  - ``spatial_softmax`` (Chi et al.'s image readout, the ``paper`` preset): per observation step,
    each perception token grid goes through a spatial softmax (``keypoints`` learned 1x1
    projections, a softmax over the grid per keypoint, the expected (x, y) cell centre in [-1, 1])
    and a linear map to ``obs_feature_dim``; the wrist tokens are flattened and mapped to
    ``obs_feature_dim``; the state token is kept as is. The per-step vectors are concatenated over
    the observation steps: that is the global condition, as in Chi et al. (``obs_as_global_cond``).
- Training: epsilon prediction, DDPM forward process with ``train_steps`` (100) steps on the
  squared-cosine schedule (beta capped at 0.999); loss = MSE(eps_hat, eps).
- Sampling: DDIM with any number of steps (4 fast, 100 slow), "trailing" timestep spacing (the
  first step is at t = T - 1, so it starts from the pure-noise level it was trained for), x0
  clipped to [-1, 1] (min/max-normalised actions), eta = 0 by default (deterministic given the
  initial noise). ``noise`` may be passed explicitly (common random numbers) and the whole chain
  is differentiable when gradients are enabled.

EMA weights are kept by the Policy (they cover perception and wrist encoder too, as in Chi et al.).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from stereopatch.core.config import DPConfig


def squared_cosine_alphas_cumprod(T: int, max_beta: float = 0.999) -> torch.Tensor:
    """``alpha_bar_t`` for t = 0..T-1 of the squared-cosine schedule (Nichol & Dhariwal 2021)."""

    def ab(u: float) -> float:
        return math.cos((u + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = torch.tensor([min(1 - ab((i + 1) / T) / ab(i / T), max_beta) for i in range(T)], dtype=torch.float64)
    return torch.cumprod(1 - betas, 0).float()


def ddim_timesteps(train_steps: int, steps: int) -> list[int]:
    """Trailing DDIM spacing: ``round(T - i T / S) - 1`` for i = 0..S-1 (e.g. 100/4 -> 99, 74, 49, 24)."""
    if not 1 <= steps <= train_steps:
        raise ValueError(f"DDIM steps must be in 1..{train_steps}, got {steps}")
    return [int(round(train_steps - i * train_steps / steps)) - 1 for i in range(steps)]


class SpatialSoftmax(nn.Module):
    """Keypoints of a token grid: ``(B, h*w, C)`` row-major -> ``(B, 2K)`` expected (x, y) per keypoint.

    ``K`` learned linear projections score every cell; a softmax over the cells per keypoint gives an
    attention map whose expected cell centre (x and y in [-1, 1], cell centres of the grid) is the
    keypoint. This is the pooling Chi et al. put on their ResNet feature maps in place of global
    average pooling, here applied to the perception token grid."""

    def __init__(self, in_dim: int, grid: tuple[int, int], keypoints: int):
        super().__init__()
        h, w = grid
        self.grid, self.keypoints = (int(h), int(w)), int(keypoints)
        self.score = nn.Linear(in_dim, keypoints)
        ys = torch.linspace(-1.0, 1.0, h) if h > 1 else torch.zeros(1)
        xs = torch.linspace(-1.0, 1.0, w) if w > 1 else torch.zeros(1)
        yy, xx = torch.meshgrid(ys, xs, indexing="ij")
        self.register_buffer("coords", torch.stack([xx.flatten(), yy.flatten()], dim=-1), persistent=False)  # (N, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a = self.score(x).softmax(dim=1)  # (B, N, K): one distribution over the cells per keypoint
        kp = torch.einsum("bnk,nd->bkd", a, self.coords.to(a.dtype))  # (B, K, 2)
        return kp.flatten(1)


class SpatialSoftmaxCondition(nn.Module):
    """``spatial_softmax`` observation readout (module docstring): ``O (B, N_o, D)`` laid out as
    ``layout`` -> ``(B, n_steps * (groups * F + F + D))`` with ``F = obs_feature_dim``."""

    def __init__(self, cfg: DPConfig, layout):
        super().__init__()
        D, F = cfg.token_dim, cfg.obs_feature_dim
        self.layout = layout
        n_grid = layout.grid[0] * layout.grid[1]
        self.n_grid = n_grid
        self.keypoints = nn.ModuleList(SpatialSoftmax(D, layout.grid, cfg.keypoints) for _ in range(layout.groups))
        self.kp_out = nn.ModuleList(nn.Linear(2 * cfg.keypoints, F) for _ in range(layout.groups))
        self.wrist_out = nn.Linear(layout.n_wrist * D, F) if layout.n_wrist else None
        self.out_dim = layout.n_steps * (layout.groups * F + (F if layout.n_wrist else 0) + D)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        L = self.layout
        B = x.shape[0]
        steps = x.view(B, L.n_steps, L.n_step, x.shape[-1])
        parts = []
        for s in range(L.n_steps):
            o = steps[:, s]  # (B, n_step, D)
            for g in range(L.groups):
                grid_tokens = o[:, g * self.n_grid:(g + 1) * self.n_grid]
                parts.append(torch.relu(self.kp_out[g](self.keypoints[g](grid_tokens))))
            if self.wrist_out is not None:
                w = o[:, L.n_perception:L.n_perception + L.n_wrist].flatten(1)
                parts.append(torch.relu(self.wrist_out(w)))
            parts.append(o[:, -1])  # the state embedding e_s(s_t)
        return torch.cat(parts, dim=-1)


def horizon_multiple(cfg: DPConfig) -> int:
    """The UNet halves the horizon ``len(down_dims) - 1`` times: H must be a multiple of this."""
    return 2 ** (len(cfg.down_dims) - 1)


class StepEmbedding(nn.Module):
    """Sinusoidal embedding of the diffusion step followed by an MLP: ``t (B,) -> (B, dim)``."""

    def __init__(self, dim: int):
        super().__init__()
        if dim % 2 or dim < 4:
            raise ValueError(f"step_embed_dim must be even and >= 4, got {dim}")
        self.dim = dim
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.Mish(), nn.Linear(4 * dim, dim))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / (half - 1))
        ang = t.float()[:, None] * freqs[None]
        return self.mlp(torch.cat([ang.sin(), ang.cos()], dim=-1))


class ConvBlock(nn.Sequential):
    """Conv1d (same padding) -> GroupNorm -> Mish over ``(B, C, H)``."""

    def __init__(self, c_in: int, c_out: int, k: int, groups: int):
        super().__init__(nn.Conv1d(c_in, c_out, k, padding=k // 2), nn.GroupNorm(groups, c_out), nn.Mish())


class FiLMResBlock(nn.Module):
    """Two ConvBlocks; the first one's output is modulated ``scale * h + bias`` from the condition."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, k: int, groups: int):
        super().__init__()
        self.block1 = ConvBlock(c_in, c_out, k, groups)
        self.block2 = ConvBlock(c_out, c_out, k, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:  # (B, C_in, H), (B, cond) -> (B, C_out, H)
        h = self.block1(x)
        scale, bias = self.film(c)[..., None].chunk(2, dim=1)  # (B, C_out, 1) each
        return self.block2(scale * h + bias) + self.skip(x)


class TemporalUNet(nn.Module):
    """1-D UNet over the horizon: ``(x (B, H, A), t (B,), cond (B, G)) -> eps (B, H, A)``.

    Level i has two FiLM blocks at width ``down_dims[i]``; all levels but the last halve H (strided
    conv); the way up mirrors it, concatenating each level's skip (every skip is used) and doubling
    H with a transposed conv.
    """

    def __init__(self, action_dim: int, global_dim: int, cfg: DPConfig):
        super().__init__()
        dims = list(cfg.down_dims)
        k, g = cfg.kernel_size, cfg.n_groups
        for d in dims:
            if d % g:
                raise ValueError(f"DP down_dims {tuple(dims)} must all be divisible by n_groups={g}")
        self.step = StepEmbedding(cfg.step_embed_dim)
        cond = cfg.step_embed_dim + global_dim
        L = len(dims)
        self.down = nn.ModuleList()
        c_prev = action_dim
        for i, d in enumerate(dims):
            self.down.append(nn.ModuleList([
                FiLMResBlock(c_prev, d, cond, k, g), FiLMResBlock(d, d, cond, k, g),
                nn.Conv1d(d, d, 3, stride=2, padding=1) if i < L - 1 else nn.Identity()]))
            c_prev = d
        self.mid = nn.ModuleList([FiLMResBlock(dims[-1], dims[-1], cond, k, g) for _ in range(2)])
        self.up = nn.ModuleList()
        for i in reversed(range(L)):
            c_out = dims[max(i - 1, 0)]
            self.up.append(nn.ModuleList([
                FiLMResBlock(2 * dims[i], c_out, cond, k, g), FiLMResBlock(c_out, c_out, cond, k, g),
                nn.ConvTranspose1d(c_out, c_out, 4, stride=2, padding=1) if i > 0 else nn.Identity()]))
        self.final = nn.Sequential(ConvBlock(dims[0], dims[0], k, g), nn.Conv1d(dims[0], action_dim, 1))

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        c = torch.cat([self.step(t), cond], dim=-1)
        h = x.transpose(1, 2)  # (B, A, H)
        skips = []
        for r1, r2, down in self.down:
            h = r2(r1(h, c), c)
            skips.append(h)
            h = down(h)
        for r in self.mid:
            h = r(h, c)
        for r1, r2, up in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = up(r2(r1(h, c), c))
        return self.final(h).transpose(1, 2)


class DiffusionHead(nn.Module):
    """DP over ``O_t (B, N_o, token_dim)`` with positions ``pos (N_o, token_dim)``; actions over the
    horizon ``(B, H, A)`` in normalised units."""

    def __init__(self, cfg: DPConfig, n_obs_tokens: int, action_dim: int, horizon: int, layout=None):
        """``layout`` (an ``ObsLayout``) tells the ``spatial_softmax`` readout where the perception
        grids, wrist tokens and state sit in ``O_t``; ``token_code`` needs only ``n_obs_tokens``."""
        super().__init__()
        if horizon % horizon_multiple(cfg):
            raise ValueError(f"DP horizon {horizon} must be a multiple of {horizon_multiple(cfg)} "
                             f"for down_dims {tuple(cfg.down_dims)}")
        self.cfg, self.action_dim, self.horizon = cfg, action_dim, horizon
        self.obs_norm = nn.LayerNorm(cfg.token_dim)
        if cfg.obs_encoder == "spatial_softmax":
            if layout is None:
                raise ValueError("the spatial_softmax observation readout needs the O_t layout (ObsLayout)")
            self.readout = SpatialSoftmaxCondition(cfg, layout)
            global_dim = self.readout.out_dim
        elif cfg.obs_encoder == "token_code":
            self.obs_code = nn.Linear(cfg.token_dim, cfg.token_code)
            self.obs_feature = nn.Sequential(nn.Linear(n_obs_tokens * cfg.token_code, cfg.cond_dim), nn.Mish())
            global_dim = cfg.cond_dim
        else:
            raise ValueError(f"unknown DP obs_encoder {cfg.obs_encoder!r}; known: token_code, spatial_softmax")
        self.global_dim = global_dim
        self.unet = TemporalUNet(action_dim, global_dim, cfg)
        self.register_buffer("alphas_cumprod", squared_cosine_alphas_cumprod(cfg.train_steps), persistent=False)

    def condition(self, O: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """Global condition ``(B, global_dim)`` from the observation sequence."""
        x = self.obs_norm(O + pos)  # (B, N_o, D)
        if self.cfg.obs_encoder == "spatial_softmax":
            return self.readout(x)
        return self.obs_feature(self.obs_code(x).flatten(1))  # codes (B, N_o, code) flattened

    def draw_noise(self, batch_size: int, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """The training randomness of ``batch_size`` samples on the CPU, drawn exactly as ``loss``
        draws it without ``noise``: diffusion steps ``{"t": (B,)}`` then ``{"eps": (B, H, A)}``."""
        t = torch.randint(0, self.cfg.train_steps, (batch_size,), generator=generator)
        eps = torch.randn((batch_size, self.horizon, self.action_dim), generator=generator)
        return {"t": t, "eps": eps}

    def loss(self, O: torch.Tensor, pos: torch.Tensor, actions: torch.Tensor,
             action_mask: torch.Tensor | None = None, generator: torch.Generator | None = None,
             noise: dict[str, torch.Tensor] | None = None, valid_steps: float | None = None) -> dict[str, torch.Tensor]:
        """``{"loss", "mse"}``: epsilon-prediction MSE at uniformly drawn steps for ``actions (B, H, A)``.

        ``noise``: ``draw_noise``'s draw (else drawn from ``generator``); ``valid_steps``: the number of
        real (sample, step) pairs the masked MSE is averaged over (default: this batch's)."""
        B = actions.shape[0]
        if tuple(actions.shape[1:]) != (self.horizon, self.action_dim):
            raise ValueError(f"DP loss expects actions (B, {self.horizon}, {self.action_dim}), got {tuple(actions.shape)}")
        cond = self.condition(O, pos)
        if noise is None:
            t = torch.randint(0, self.cfg.train_steps, (B,), generator=generator, device=actions.device)
            eps = torch.randn(actions.shape, generator=generator, device=actions.device, dtype=actions.dtype)
        else:
            t = noise["t"].to(actions.device)
            eps = noise["eps"].to(device=actions.device, dtype=actions.dtype)
            if tuple(t.shape) != (B,) or tuple(eps.shape) != tuple(actions.shape):
                raise ValueError(f"DP noise must be t {(B,)} and eps {tuple(actions.shape)}, got "
                                 f"{tuple(t.shape)} and {tuple(eps.shape)}")
        ab = self.alphas_cumprod[t][:, None, None]
        x_t = ab.sqrt() * actions + (1 - ab).sqrt() * eps
        err = (self.unet(x_t, t, cond) - eps).pow(2)
        if action_mask is not None:
            m = action_mask.to(err.dtype)[..., None]
            n = m.sum() if valid_steps is None else torch.as_tensor(valid_steps, dtype=err.dtype, device=err.device)
            mse = (err * m).sum() / (n * err.shape[-1]).clamp_min(1.0)
        else:
            mse = err.mean()
        return {"loss": mse, "mse": mse}

    def sample(self, O: torch.Tensor, pos: torch.Tensor, steps: int | None = None, noise: torch.Tensor | None = None,
               generator: torch.Generator | None = None) -> torch.Tensor:
        """DDIM sampling -> ``(B, H, A)`` normalised actions.

        ``noise``: ``(B, H, A)`` initial noise, or ``(1 + steps, B, H, A)`` = initial noise then one
        noise per step (needed only when ``ddim_eta > 0``). Drawn from ``generator`` when None.
        Differentiable in ``O`` when gradients are enabled.
        """
        steps = int(steps or self.cfg.inference_steps)
        ts = ddim_timesteps(self.cfg.train_steps, steps)
        B = O.shape[0]
        shape = (B, self.horizon, self.action_dim)
        eta = float(self.cfg.ddim_eta)
        step_noise = None
        if noise is None:
            x = torch.randn(shape, generator=generator, device=O.device, dtype=O.dtype)
        else:
            noise = noise.to(device=O.device, dtype=O.dtype)
            if tuple(noise.shape) == shape:
                x = noise
            elif tuple(noise.shape) == (1 + steps, *shape):
                x, step_noise = noise[0], noise[1:]
            else:
                raise ValueError(f"DP noise must be {shape} (initial) or {(1 + steps, *shape)} (initial + per "
                                 f"step), got {tuple(noise.shape)}")
            if eta > 0 and step_noise is None:
                raise ValueError(f"ddim_eta = {eta} > 0 draws noise at every step: pass noise of shape "
                                 f"{(1 + steps, *shape)}")
        cond = self.condition(O, pos)
        ac = self.alphas_cumprod
        for i, t in enumerate(ts):
            t_prev = ts[i + 1] if i + 1 < len(ts) else -1
            ab_t = ac[t]
            ab_prev = ac[t_prev] if t_prev >= 0 else torch.ones((), device=ac.device)
            eps = self.unet(x, torch.full((B,), t, device=O.device, dtype=torch.long), cond)
            x0 = (x - (1 - ab_t).sqrt() * eps) / ab_t.sqrt()
            if self.cfg.clip_sample:
                x0 = x0.clamp(-1.0, 1.0)
                eps = (x - ab_t.sqrt() * x0) / (1 - ab_t).sqrt()
            sigma = eta * ((1 - ab_prev) / (1 - ab_t) * (1 - ab_t / ab_prev)).clamp_min(0).sqrt()
            x = ab_prev.sqrt() * x0 + (1 - ab_prev - sigma ** 2).clamp_min(0).sqrt() * eps
            if eta > 0 and t_prev >= 0:
                z = step_noise[i] if step_noise is not None else torch.randn(shape, generator=generator,
                                                                             device=O.device, dtype=O.dtype)
                x = x + sigma * z
        return x


__all__ = ["DiffusionHead", "SpatialSoftmax", "TemporalUNet", "ddim_timesteps", "squared_cosine_alphas_cumprod", "horizon_multiple"]
