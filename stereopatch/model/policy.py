"""Policy: perception + wrist encoder + state embedding + ACT / DP head + normaliser.

``Policy.infer(obs)`` is the inference API (robot units in and out, see ``PolicyOutput``); the
other public methods expose the pieces that training and the diagnostics need, explicitly (no
hooks). Shapes, with ``T_o = n_obs_steps``:

    features(obs)                                   -> {"rgb"|"depth"|"raw": (B, N_p, C_f)}  frozen
    perception_tokens(feats)                        -> T_sp (B, N_out, C), Trace | None
    wrist_tokens(wrist (B, h, w, 3) uint8)          -> (B, N_w, D)
    actions_from_tokens(T_sp, wrist_tokens, state)  -> A_hat (B, chunk, A) normalised, differentiable
    forward_from_features(feats, wrist, state)      -> A_hat (B, chunk, A) normalised, Trace | None
    loss(feats_or_obs, wrist, state, actions)       -> {"loss": scalar, ...}

With ``n_obs_steps > 1`` (DP only) every per-step input carries a step axis after B: feats
``(B, T_o, N_p, C_f)``, wrist ``(B, T_o, h, w, 3)``, state ``(B, T_o, S)``, tokens
``(B, T_o, N, C)``; with one step that axis may be left out. ``state`` and ``actions`` arguments are
always robot units; the policy normalises them. Outputs named ``A_hat`` are normalised actions.

DP keeps an exponential moving average of all trainable weights (perception projections and fusion,
wrist encoder, O_t assembly, head); every inference-side method uses the EMA weights when they
exist (``use_ema=None``), ``loss`` always trains the live weights, and ``ema_update()`` is called
by the trainer after each optimiser step. The EMA copy shares the frozen encoders (no second copy
of them) and is not part of ``state_dict()`` (see ``ema_state_dict``).
"""

from __future__ import annotations

import contextlib
import math
import time
from collections import deque
from dataclasses import replace
from typing import Any, Iterator, Sequence

import numpy as np
import torch
from torch import nn

from stereopatch.core.config import PolicyConfig
from stereopatch.core.device import autocast, sync
from stereopatch.core.ema import EMA
from stereopatch.heads.act import ACTHead
from stereopatch.core.linear import check_backend
from stereopatch.heads.diffusion import DiffusionHead, horizon_multiple
from stereopatch.heads.observation import ObservationSequence
from stereopatch.core.normalize import NormStats, Normalizer, resolve_mode
from stereopatch.model.perception import Perception
from stereopatch.core.types import Observation, ObservationBatch, PolicyOutput, ShapeError, Trace
from stereopatch.model.wrist import WristEncoder

TIMING_KEYS = ("rgb_encoder", "depth_encoder", "fusion", "wrist", "head", "total")
HEAD_PRECISIONS = ("float32", "bfloat16")
ObsLike = Observation | ObservationBatch | Sequence[Observation]


def dp_horizon(cfg: PolicyConfig) -> int:
    """The DP horizon H: ``cfg.dp.horizon`` or ``n_obs_steps - 1 + chunk`` rounded up to the UNet's
    multiple; must hold the chunk after the ``n_obs_steps - 1`` past steps."""
    m = horizon_multiple(cfg.dp)
    need = cfg.n_obs_steps - 1 + cfg.chunk
    H = cfg.dp.horizon if cfg.dp.horizon is not None else m * math.ceil(need / m)
    if H < need:
        raise ValueError(f"DP horizon {H} cannot hold n_obs_steps - 1 = {cfg.n_obs_steps - 1} past steps plus the "
                         f"chunk of {cfg.chunk}; use a horizon >= {need}")
    if H % m:
        raise ValueError(f"DP horizon {H} must be a multiple of {m} for down_dims {tuple(cfg.dp.down_dims)}")
    return H


def validate_config(cfg: PolicyConfig) -> None:
    """Raise ValueError naming the offending field of an inconsistent policy config."""
    if cfg.head not in ("act", "dp"):
        raise ValueError(f"unknown head {cfg.head!r}; known: act, dp")
    if cfg.chunk < 1 or cfg.state_dim < 1 or cfg.action_dim < 1:
        raise ValueError("chunk, state_dim and action_dim must be positive")
    if not 1 <= cfg.n_action_steps <= cfg.chunk:
        raise ValueError(f"n_action_steps must be in 1..chunk={cfg.chunk}, got {cfg.n_action_steps}")
    if cfg.n_obs_steps < 1:
        raise ValueError(f"n_obs_steps must be >= 1, got {cfg.n_obs_steps}")
    if cfg.head == "act" and cfg.n_obs_steps != 1:
        raise ValueError("ACT conditions on the current observation only: n_obs_steps must be 1")
    if cfg.temporal_ensemble is not None and cfg.temporal_ensemble < 0:
        raise ValueError(f"temporal_ensemble k must be >= 0 or None, got {cfg.temporal_ensemble}")
    pool = cfg.act.token_pool if cfg.head == "act" else cfg.dp.token_pool
    if pool < 1:
        raise ValueError(f"token_pool must be >= 1, got {pool}")
    if cfg.head == "dp":
        dp_horizon(cfg)
        mode = resolve_mode(cfg.normalization, cfg.head)
        if cfg.dp.clip_sample and mode != "minmax":
            raise ValueError(f"dp.clip_sample clips the sampler's x0 estimate to [-1, 1], which is the action range "
                             f"only under minmax normalisation; with {mode} normalisation it would clip every action "
                             f"to +-1 standard deviation of the data. Set dp.clip_sample=False or "
                             f"normalization='minmax' (or 'auto', which is minmax for DP).")


class _Nets(nn.Module):
    """The modules on the path from frozen features to actions (used for the live and EMA weights)."""

    def __init__(self, perception: Perception, wrist: WristEncoder, obs: ObservationSequence, head: nn.Module):
        super().__init__()
        self.perception, self.wrist, self.obs, self.head = perception, wrist, obs, head

    def __setattr__(self, name: str, value: Any) -> None:
        self.__dict__.pop("_module_list", None)  # a changed attribute may change the module tree
        super().__setattr__(name, value)

    def module_list(self) -> tuple[nn.Module, ...]:
        """``tuple(self.modules())``, kept between calls (walking the tree costs about a millisecond,
        which batch-1 inference would pay on every call). The first entry is ``self``, which also
        keeps a deep copy's list (the EMA nets) pointing at the copy's own modules."""
        mods = self.__dict__.get("_module_list")
        if mods is None or mods[0] is not self:
            mods = self.__dict__["_module_list"] = tuple(self.modules())
        return mods


def head_backend_refusal(head_kind: str, backend: str) -> str | None:
    """Why a head of ``head_kind`` (``act`` / ``dp``) cannot run the linear backend ``backend``, or None
    (``Policy.set_head_backend``'s refusal, for callers that check before a policy loads)."""
    if head_kind == "act" or backend == "aten":
        return None
    return f"head backend {backend!r} is for ACT heads; this policy's head is {head_kind!r} (known: aten)"


class Policy(nn.Module):
    """A StereoPatch policy (see the module docstring for the method overview)."""

    head_precision: str = "float32"  # the trainable model's inference precision (set_head_precision)

    def __init__(self, cfg: PolicyConfig, stats: NormStats | None = None, *, rgb_encoder: nn.Module | None = None,
                 depth_encoder: nn.Module | None = None):
        super().__init__()
        validate_config(cfg)
        self.cfg = cfg
        self.head_kind = cfg.head
        self.perception = Perception(cfg.perception, rgb_encoder, depth_encoder)
        D = cfg.act.d_model if cfg.head == "act" else cfg.dp.token_dim
        self.wrist = WristEncoder(cfg.wrist, D)
        pool = cfg.act.token_pool if cfg.head == "act" else cfg.dp.token_pool
        self.obs = ObservationSequence(self.perception.out_dim, self.perception.grid, self.perception.token_groups,
                                       pool, self.wrist.n_tokens, cfg.state_dim, D, cfg.n_obs_steps)
        if cfg.head == "act":
            self.horizon = cfg.chunk
            self.action_offset = 0
            self.head: nn.Module = ACTHead(cfg.act, cfg.state_dim, cfg.action_dim, cfg.chunk)
        else:
            self.horizon = dp_horizon(cfg)
            self.action_offset = cfg.n_obs_steps - 1
            self.head = DiffusionHead(cfg.dp, self.obs.n_tokens, cfg.action_dim, self.horizon, self.obs.layout)
        self.normalizer = Normalizer(stats or NormStats.identity(cfg.state_dim, cfg.action_dim),
                                     resolve_mode(cfg.normalization, cfg.head))
        shared = [m for m in (self.perception.rgb_encoder, self.perception.depth_encoder) if m is not None]
        # a plain attribute (EMA is no nn.Module): the shadow stays out of state_dict and parameters()
        self._ema: EMA | None = (EMA(self._live(), max_decay=cfg.dp.ema_decay, share=shared)
                                 if cfg.head == "dp" and cfg.dp.use_ema else None)
        self._history: deque = deque(maxlen=max(cfg.n_obs_steps - 1, 1))

    # -- basic facts -----------------------------------------------------------------------------
    @property
    def chunk(self) -> int:
        """H_chunk: actions returned per inference, starting at the current step."""
        return self.cfg.chunk

    @property
    def action_dim(self) -> int:
        return self.cfg.action_dim

    @property
    def state_dim(self) -> int:
        return self.cfg.state_dim

    @property
    def n_obs_steps(self) -> int:
        return self.cfg.n_obs_steps

    @property
    def stats(self) -> NormStats:
        return self.normalizer.stats

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    @property
    def head_tokens(self) -> int:
        """Perception tokens per observation step that reach the head (after ``token_pool``): 800 for
        the paper's 20x40 grid unpooled."""
        return int(self.obs.n_perception)

    @property
    def has_ema(self) -> bool:
        return self._ema is not None

    def trainable_parameters(self) -> list[nn.Parameter]:
        """The parameters the optimiser trains (frozen encoders and EMA copies excluded)."""
        return [p for p in self.parameters() if p.requires_grad]

    def set_stats(self, stats: NormStats) -> None:
        """Install dataset statistics (robot units) for state/action normalisation."""
        if stats.state.dim != self.state_dim or stats.action.dim != self.action_dim:
            raise ShapeError(f"stats are for state {stats.state.dim} / action {stats.action.dim} dims but the policy "
                             f"has state_dim {self.state_dim} / action_dim {self.action_dim}")
        self.normalizer.set_stats(stats)

    def _live(self) -> _Nets:
        """The live nets, one object kept between calls (so its module list is too); rebuilt when a
        part of the policy was replaced."""
        n = self.__dict__.get("_live_nets")
        if n is None or n.perception is not self.perception or n.wrist is not self.wrist or n.obs is not self.obs \
                or n.head is not self.head:
            n = _Nets(self.perception, self.wrist, self.obs, self.head)
            object.__setattr__(self, "_live_nets", n)  # not a registered submodule: kept out of state_dict
        return n

    # -- EMA (stereopatch/core/ema.py owns the shadow weights) ----------------------------------------
    @property
    def ema_step(self) -> int:
        """EMA updates so far (0 without EMA)."""
        return 0 if self._ema is None else self._ema.step

    @torch.no_grad()
    def ema_update(self, decay: float | None = None) -> float:
        """Move the EMA weights towards the live ones; returns the decay used. Default decay warms up
        as ``min(ema_decay, 1 - (1 + step)^-0.75)`` (0 at the first call: a plain copy)."""
        return 0.0 if self._ema is None else self._ema.update(self._live(), decay)

    def ema_state_dict(self) -> dict[str, torch.Tensor]:
        """EMA copies of the trainable parameters, under the live parameters' names (empty without EMA)."""
        return {} if self._ema is None else self._ema.state_dict(self._live())

    def load_ema_state_dict(self, sd: dict[str, torch.Tensor] | None, *, step: int | None = None) -> None:
        """Load EMA weights (names as in ``ema_state_dict``) and optionally the step count; ``None``
        resets the EMA to the live weights."""
        if self._ema is not None:
            self._ema.load_state_dict(self._live(), sd, step=step)

    def _nets(self, use_ema: bool | None) -> _Nets:
        if use_ema is None:
            use_ema = self._ema is not None
        if use_ema and self._ema is None:
            raise ValueError("this policy keeps no EMA weights (ACT, or DP with use_ema=False)")
        return self._ema.shadow(self._live()) if use_ema else self._live()

    @contextlib.contextmanager
    def _eval(self, nets: _Nets) -> Iterator[None]:
        """Inference runs in eval mode (no dropout) and restores the previous mode afterwards.

        Only the modules in training mode are switched (by attribute, as ``Module.train`` does; frozen
        encoders are in eval mode always), so a policy already in eval mode pays almost nothing."""
        on = [m for m in nets.module_list() if m.training]
        for m in on:
            m.__dict__["training"] = False
        try:
            yield
        finally:
            for m in on:
                m.__dict__["training"] = True

    # -- input conversion ------------------------------------------------------------------------
    def to_tensors(self, obs: ObsLike) -> tuple[dict[str, torch.Tensor], bool]:
        """Observation(s) -> ``({"rgb" (B,H,W,3) uint8, "depth" (B,H,W) f32, "wrist" (B,h,w,3) uint8,
        "state" (B,S) f32}, single)`` on the policy's device; ``single`` when one Observation came in."""
        single = isinstance(obs, Observation)
        if single:
            batch = ObservationBatch.stack([obs])
        elif isinstance(obs, ObservationBatch):
            batch = obs
        else:
            batch = ObservationBatch.stack(list(obs))
        if batch.state.shape[-1] != self.state_dim:
            raise ShapeError(f"observation state has {batch.state.shape[-1]} dims, the policy expects {self.state_dim}")
        dev = self.device
        t = {"rgb": torch.from_numpy(np.ascontiguousarray(batch.rgb, dtype=np.uint8)),
             "depth": torch.from_numpy(np.ascontiguousarray(batch.depth, dtype=np.float32)),
             "wrist": torch.from_numpy(np.ascontiguousarray(batch.wrist, dtype=np.uint8)),
             "state": torch.from_numpy(np.ascontiguousarray(batch.state, dtype=np.float32))}
        return {k: v.to(dev) for k, v in t.items()}, single

    def _steps(self, x: torch.Tensor | np.ndarray, base_ndim: int, what: str) -> torch.Tensor:
        """Add the observation-step axis (``(B, ...) -> (B, 1, ...)``) and check its length."""
        x = torch.as_tensor(x, device=self.device)
        if x.ndim == base_ndim:
            x = x[:, None]
        if x.ndim != base_ndim + 1:
            raise ShapeError(f"{what}: expected {base_ndim} dims (or {base_ndim + 1} with an observation-step axis), "
                             f"got shape {tuple(x.shape)}")
        if x.shape[1] != self.n_obs_steps:
            raise ShapeError(f"{what}: the policy conditions on n_obs_steps={self.n_obs_steps} steps, got "
                             f"{x.shape[1]} (shape {tuple(x.shape)})")
        return x

    def _feat_steps(self, feats: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return {k: self._steps(v, 3, f"features[{k!r}]").float() for k, v in feats.items()}

    # -- pieces ----------------------------------------------------------------------------------
    @torch.no_grad()
    def features(self, obs: ObsLike | torch.Tensor, depth: torch.Tensor | None = None,
                 timing: dict | None = None) -> dict[str, torch.Tensor]:
        """Frozen encoder features ``{name: (B, N_p, C_f)}`` of one observation step (cacheable: a
        deterministic function of the images). Pass observations, or tensors ``rgb (B, H, W, 3)``
        uint8 and ``depth (B, H, W)`` metres. Stack steps on axis 1 for ``n_obs_steps > 1``."""
        if isinstance(obs, torch.Tensor):
            if depth is None:
                raise ValueError("features(rgb, depth): depth is missing")
            rgb = obs.to(self.device)
            depth = depth.to(self.device)
        else:
            t, _ = self.to_tensors(obs)
            rgb, depth = t["rgb"], t["depth"]
        return self.perception.features(rgb, depth, timing)

    def _tokens(self, nets: _Nets, feats: dict[str, torch.Tensor], capture: bool,
                timing: dict | None) -> tuple[torch.Tensor, Trace | None]:
        """``feats (B, T_o, N_p, C_f)`` -> ``T (B, T_o, N_out, C)`` and the current step's trace."""
        B = next(iter(feats.values())).shape[0]
        flat = {k: v.flatten(0, 1) for k, v in feats.items()}
        T, trace = nets.perception.tokens(flat, capture=capture, timing=timing)
        T = T.view(B, self.n_obs_steps, *T.shape[1:])
        if trace is not None and self.n_obs_steps > 1:
            def last(x):
                return None if x is None else x.view(B, self.n_obs_steps, *x.shape[1:])[:, -1]
            trace = replace(trace, alpha=[last(a) for a in trace.alpha], R0=last(trace.R0), D0=last(trace.D0),
                            T_sp=last(trace.T_sp))
        return T, trace

    def _wrist(self, nets: _Nets, wrist: torch.Tensor) -> torch.Tensor:
        """``wrist (B, T_o, h, w, 3)`` -> ``(B, T_o, N_w, D)``."""
        B, T_o = wrist.shape[:2]
        W = nets.wrist(wrist.flatten(0, 1))
        return W.view(B, T_o, *W.shape[1:])

    def _head(self, nets: _Nets, T: torch.Tensor, W: torch.Tensor, state_n: torch.Tensor,
              noise: torch.Tensor | None, steps: int | None) -> torch.Tensor:
        """Tokens + normalised state ``(B, T_o, S)`` -> ``A_hat (B, chunk, A)``."""
        O = nets.obs(T, W, state_n)  # (B, N_o, D)
        if self.head_kind == "act":
            return nets.head.predict(O, nets.obs.pos)
        if noise is not None:
            noise = torch.as_tensor(noise, dtype=O.dtype, device=O.device)
        A = nets.head.sample(O, nets.obs.pos, steps=steps, noise=noise)  # (B, H, A)
        return A[:, self.action_offset:self.action_offset + self.chunk]

    def perception_tokens(self, feats: dict[str, torch.Tensor], *, capture: bool = False,
                          use_ema: bool | None = None) -> tuple[torch.Tensor, Trace | None]:
        """Trainable perception on frozen features -> ``T_sp (B, N_out, C)`` (``(B, T_o, N_out, C)``
        with several steps) and a Trace when ``capture``. Runs under the caller's grad mode."""
        nets = self._nets(use_ema)
        squeeze = next(iter(feats.values())).ndim == 3
        with self._eval(nets):
            T, trace = self._tokens(nets, self._feat_steps(feats), capture, None)
        return (T[:, 0] if squeeze else T), trace

    def perception_tokens_indexed(self, feats: dict[str, torch.Tensor], rgb_index: torch.Tensor | np.ndarray,
                                  depth_index: torch.Tensor | np.ndarray, *,
                                  use_ema: bool | None = None) -> torch.Tensor:
        """Fast-path perception tokens ``(B, N_out, C)`` of rows that combine distinct frozen fields of
        one observation step: row b takes ``feats["rgb"][rgb_index[b]]`` and
        ``feats["depth"][depth_index[b]]`` (``(U, N_p, C_f)`` each). Equals :meth:`perception_tokens`
        on the gathered features; single-modality work runs once per distinct field (input swaps).
        Raises ValueError for the raw RGB-D control (see ``Perception.splits_modalities``)."""
        nets = self._nets(use_ema)
        for k, v in feats.items():
            if v.ndim != 3:
                raise ShapeError(f"features[{k!r}]: expected (U, N_p, C) of one observation step, got {tuple(v.shape)}")
        with self._eval(nets):
            return nets.perception.tokens_indexed({k: v.float() for k, v in feats.items()}, rgb_index, depth_index)

    def wrist_tokens(self, wrist: torch.Tensor | np.ndarray, *, use_ema: bool | None = None) -> torch.Tensor:
        """Wrist images ``(B, h, w, 3)`` uint8 -> tokens ``(B, N_w, D)`` (``(B, T_o, ...)`` with a step axis)."""
        nets = self._nets(use_ema)
        w = torch.as_tensor(wrist, device=self.device)
        squeeze = w.ndim == 4
        with self._eval(nets):
            W = self._wrist(nets, self._steps(w, 4, "wrist"))
        return W[:, 0] if squeeze else W

    def actions_from_tokens(self, T_sp: torch.Tensor, wrist_tokens: torch.Tensor, state: torch.Tensor | np.ndarray,
                            *, noise: torch.Tensor | np.ndarray | None = None, steps: int | None = None,
                            use_ema: bool | None = None) -> torch.Tensor:
        """``A_hat (B, chunk, A)`` (normalised units) as a differentiable function of the perception
        tokens ``T_sp (B, N_out, C)`` and wrist tokens ``(B, N_w, D)``; ``state (B, S)`` robot units.

        For action-response saliency: ``u.requires_grad_()``, ``0.5 * (A_hat ** 2).sum()`` backward.
        For DP the whole DDIM chain from ``noise`` (see ``sample_noise``) is differentiated.
        """
        nets = self._nets(use_ema)
        T = T_sp if T_sp.ndim == 4 else T_sp[:, None]
        W = wrist_tokens if wrist_tokens.ndim == 4 else wrist_tokens[:, None]
        s = self._steps(state, 2, "state").float()
        with self._eval(nets):
            return self._head(nets, self._steps(T, 3, "T_sp"), self._steps(W, 3, "wrist_tokens"),
                              self.normalizer.normalize_state(s), noise, steps)

    def set_head_precision(self, precision: str) -> "Policy":
        """``float32`` (the default) or ``bfloat16``: an option that runs fusion, wrist encoder and head
        under ``torch.autocast`` in bfloat16 for inference without autograd and without capture
        (training, saliency and attention capture stay float32); actions are returned as float32.
        Fast on CPUs with AVX-512 BF16 and on GPUs; the actions' error is bounded in
        tests/policy/test_act_fast.py and measured in docs/fidelity.md (Performance)."""
        if precision not in HEAD_PRECISIONS:
            raise ValueError(f"unknown head precision {precision!r}; known: {', '.join(HEAD_PRECISIONS)}")
        self.head_precision = precision
        return self

    def set_head_backend(self, backend: str) -> "Policy":
        """``aten`` (the default) or ``onednn``: the ACT head's inference fast path on oneDNN linear
        kernels (``ACTHead.set_linear_backend``; float32 on the CPU, equal to the plain forward within
        1e-5); measured in docs/fidelity.md. Diffusion Policy heads have only ``aten``."""
        if self.head_kind == "act":
            self.head.set_linear_backend(backend)  # refuses an unknown name
        else:
            check_backend(backend, "head")
            refused = head_backend_refusal(self.head_kind, backend)
            if refused:
                raise ValueError(refused)
        return self

    def set_linear_backend(self, backend: str, *, strict: bool = True) -> "Policy":
        """The head's and the fusion's linear backend together (:meth:`set_head_backend`, then
        :meth:`set_fusion_backend`): what ``--head-backend`` of ``workbench serve`` / ``rollout`` and
        ``stereopatch eval`` sets. A Diffusion Policy head refuses ``onednn`` (nothing changed then);
        with ``strict=False`` it keeps ``aten`` and only the fusion takes ``backend``."""
        check_backend(backend, "head")
        if strict or head_backend_refusal(self.head_kind, backend) is None:
            self.set_head_backend(backend)
        return self.set_fusion_backend(backend)

    @property
    def head_backend(self) -> str:
        """The head's linear backend (:meth:`set_head_backend`): ``aten`` or ``onednn``."""
        return getattr(self.head, "linear_backend", "aten")

    def set_fusion_backend(self, backend: str) -> "Policy":
        """``aten`` (the default) or ``onednn``: the perception's projections and StereoPatch fusion blocks
        on oneDNN linear kernels at inference (``Perception.set_linear_backend``; weights reordered once
        per weight version; eval mode without autograd, float32 on the CPU; equal to ``aten`` within 1e-5,
        tests/policy/test_fusion_onednn.py). Any head kind; training and saliency keep ``F.linear``."""
        self.perception.set_linear_backend(backend)
        return self

    @property
    def fusion_backend(self) -> str:
        """The perception's linear backend (:meth:`set_fusion_backend`): ``aten`` or ``onednn``."""
        return self.perception.linear_backend

    def forward_from_features(self, feats: dict[str, torch.Tensor], wrist: torch.Tensor, state: torch.Tensor,
                              *, capture: bool = False, noise: torch.Tensor | np.ndarray | None = None,
                              steps: int | None = None, grad: bool = False, timing: dict | None = None,
                              use_ema: bool | None = None) -> tuple[torch.Tensor, Trace | None]:
        """Frozen features + wrist images ``(B, h, w, 3)`` uint8 + state ``(B, S)`` robot units ->
        ``(A_hat (B, chunk, A) normalised, Trace | None)``. ``grad=True`` keeps the autograd graph;
        ``noise`` fixes the DP sampler (ignored by ACT); ``steps`` overrides the DDIM step count;
        ``timing`` receives ``fusion`` / ``wrist`` / ``head`` milliseconds."""
        nets = self._nets(use_ema)
        f = self._feat_steps(feats)
        w = self._steps(wrist, 4, "wrist")
        s = self._steps(state, 2, "state").float()
        reduced = self.head_precision != "float32" and not grad and not capture
        dtype = getattr(torch, self.head_precision) if reduced else None
        with torch.set_grad_enabled(grad), self._eval(nets), autocast(s.device, dtype):
            T, trace = self._tokens(nets, f, capture, timing)
            t0 = time.perf_counter()
            W = self._wrist(nets, w)
            if timing is not None:
                sync(W.device)  # GPU work is asynchronous: each stage ends when it has run
            t1 = time.perf_counter()
            A = self._head(nets, T, W, self.normalizer.normalize_state(s), noise, steps).float()
            if timing is not None:
                sync(A.device)
            t2 = time.perf_counter()
        if timing is not None:
            timing["wrist"] = (t1 - t0) * 1e3
            timing["head"] = (t2 - t1) * 1e3
        if trace is not None:
            trace.wrist = W[:, -1].detach()
        return A, trace

    def loss_noise(self, batch_size: int, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """The head's per-sample training randomness for ``batch_size`` samples, drawn on the CPU from
        ``generator`` in the order ``loss`` would draw it (ACT: ``{"eps"}``; DP: ``{"t", "eps"}``).
        Drawn once for a whole batch and sliced, it gives data-parallel shards the same numbers a
        single process uses; pass a slice to ``loss(noise=...)``."""
        return self.head.draw_noise(int(batch_size), generator)

    def loss(self, feats_or_obs: dict[str, torch.Tensor] | ObsLike, wrist: torch.Tensor | None = None,
             state: torch.Tensor | None = None, actions: torch.Tensor | np.ndarray | None = None, *,
             action_mask: torch.Tensor | None = None, generator: torch.Generator | None = None,
             noise: dict[str, torch.Tensor] | None = None, valid_steps: float | None = None) -> dict[str, torch.Tensor]:
        """The head's native training loss on the live weights, in the current train/eval mode.

        ``feats_or_obs``: frozen features (cached) or observations (then ``wrist`` / ``state`` default
        to theirs). ``actions (B, horizon, A)`` robot units: ACT horizon = chunk starting at the
        current step; DP horizon = ``self.horizon`` starting ``n_obs_steps - 1`` steps in the past.
        ``action_mask (B, horizon)`` bool marks real (not padded) steps. ``noise``: a slice of
        ``loss_noise`` (else drawn from ``generator``); ``valid_steps``: the number of real (sample,
        step) pairs the masked loss is averaged over (default: this batch's; data-parallel training
        passes the whole batch's count divided by the number of workers). Returns ``{"loss", ...}``
        (ACT: ``l1``, ``kl``; DP: ``mse``).
        """
        if actions is None:
            raise ValueError("loss needs the demonstrated actions")
        if isinstance(feats_or_obs, dict):
            feats = feats_or_obs
        else:
            t, _ = self.to_tensors(feats_or_obs)
            feats = self.features(t["rgb"], t["depth"])
            wrist = t["wrist"] if wrist is None else wrist
            state = t["state"] if state is None else state
        if wrist is None or state is None:
            raise ValueError("loss on features needs the wrist images and the state")
        a = torch.as_tensor(actions, device=self.device).float()
        if tuple(a.shape[1:]) != (self.horizon, self.action_dim):
            raise ShapeError(f"loss: actions must be (B, {self.horizon}, {self.action_dim}) (the head's horizon), "
                             f"got {tuple(a.shape)}")
        nets = self._live()
        s_n = self.normalizer.normalize_state(self._steps(state, 2, "state").float())
        T, _ = self._tokens(nets, self._feat_steps(feats), False, None)
        W = self._wrist(nets, self._steps(wrist, 4, "wrist"))
        O = nets.obs(T, W, s_n)
        a_n = self.normalizer.normalize_action(a)
        mask = None if action_mask is None else torch.as_tensor(action_mask, device=self.device).bool()
        if self.head_kind == "act":
            return nets.head.loss(O, nets.obs.pos, s_n[:, -1], a_n, mask, generator, noise=noise, valid_steps=valid_steps)
        return nets.head.loss(O, nets.obs.pos, a_n, mask, generator, noise=noise, valid_steps=valid_steps)

    # -- sampler noise ---------------------------------------------------------------------------
    def noise_shape(self, batch_size: int) -> tuple[int, ...] | None:
        """Shape of the DP sampler's initial noise ``(B, horizon, A)``; None for ACT (deterministic).
        With ``ddim_eta > 0`` the sampler also needs per-step noise: ``(1 + steps, B, horizon, A)``."""
        if self.head_kind == "act":
            return None
        return (batch_size, self.horizon, self.action_dim)

    def sample_noise(self, batch_size: int, seed: int | None = None, generator: torch.Generator | None = None,
                     steps: int | None = None) -> torch.Tensor | None:
        """Standard-normal sampler noise for ``batch_size`` observations (None for ACT): reuse it across
        calls for common random numbers."""
        shape = self.noise_shape(batch_size)
        if shape is None:
            return None
        if self.cfg.dp.ddim_eta > 0:
            shape = (1 + int(steps or self.cfg.dp.inference_steps), *shape)
        g = generator or torch.Generator().manual_seed(0 if seed is None else int(seed))
        return torch.randn(shape, generator=g).to(self.device)

    def unnormalize_actions(self, A_hat: torch.Tensor) -> torch.Tensor:
        """Normalised actions -> robot units."""
        return self.normalizer.unnormalize_action(A_hat)

    # -- inference -------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the observation history (only used with ``n_obs_steps > 1``)."""
        self._history.clear()

    def _with_history(self, feats, wrist, state, history: Sequence[ObsLike] | None):
        """Stack the current step with up to ``n_obs_steps - 1`` earlier ones (oldest repeated as padding)."""
        cur = (feats, wrist, state)
        if history is not None:
            past = []
            for h in list(history)[-(self.n_obs_steps - 1):]:
                t, _ = self.to_tensors(h)
                past.append((self.features(t["rgb"], t["depth"]), t["wrist"], t["state"]))
        else:
            past = list(self._history)
            self._history.append(cur)
        for p in past:
            if p[2].shape[0] != state.shape[0]:
                raise ShapeError(f"observation history has batch {p[2].shape[0]}, this call has {state.shape[0]}: "
                                 "call reset() between episodes or batch sizes")
        seq = past + [cur]
        seq = [seq[0]] * (self.n_obs_steps - len(seq)) + seq
        f = {k: torch.stack([s[0][k] for s in seq], 1) for k in feats}
        return f, torch.stack([s[1] for s in seq], 1), torch.stack([s[2] for s in seq], 1)

    @torch.no_grad()
    def infer(self, obs: ObsLike, *, capture: bool = False, noise: torch.Tensor | np.ndarray | None = None,
              steps: int | None = None, history: Sequence[ObsLike] | None = None) -> PolicyOutput:
        """Predict the action chunk for one observation (``actions (chunk, A)``) or a batch
        (``ObservationBatch`` / list: ``(B, chunk, A)``), in robot units, plus ``actions_normalized``,
        a Trace when ``capture`` (wrist tokens filled) and per-stage ``timing`` in ms
        (rgb_encoder, depth_encoder, fusion, wrist, head, total; DP adds head_per_step).

        ``noise`` fixes the DP sampler ((horizon, A) for one observation, (B, horizon, A) batched;
        ignored by ACT, which uses z = 0); ``steps`` overrides the DDIM step count. With
        ``n_obs_steps > 1``, ``history`` lists earlier observations (oldest first); without it the
        policy remembers what earlier ``infer`` calls saw since ``reset()``.
        """
        t_start = time.perf_counter()
        t, single = self.to_tensors(obs)
        timing: dict[str, float] = {}
        feats = self.perception.features(t["rgb"], t["depth"], timing)
        wrist, state = t["wrist"], t["state"]
        if self.n_obs_steps > 1:
            feats, wrist, state = self._with_history(feats, wrist, state, history)
        if noise is not None:
            noise = torch.as_tensor(noise, dtype=torch.float32, device=self.device)
            if single and noise.ndim == 2:
                noise = noise[None]
        A_n, trace = self.forward_from_features(feats, wrist, state, capture=capture, noise=noise, steps=steps,
                                                timing=timing)
        A = self.unnormalize_actions(A_n)
        a_np, an_np = A.float().cpu().numpy(), A_n.float().cpu().numpy()
        if single:
            a_np, an_np = a_np[0], an_np[0]
        for k in TIMING_KEYS:
            timing.setdefault(k, 0.0)
        if self.head_kind == "dp":
            timing["head_per_step"] = timing["head"] / int(steps or self.cfg.dp.inference_steps)
        timing["total"] = (time.perf_counter() - t_start) * 1e3
        return PolicyOutput(actions=a_np, trace=trace, timing=timing, actions_normalized=an_np)

    # -- summary ---------------------------------------------------------------------------------
    def parameter_counts(self) -> dict[str, int]:
        """``{"trainable", "frozen", "ema"}`` parameter counts (EMA copies counted apart)."""
        tr = sum(p.numel() for p in self.parameters() if p.requires_grad)
        fr = sum(p.numel() for p in self.parameters() if not p.requires_grad)
        ema = sum(t.numel() for t in self.ema_state_dict().values())
        return {"trainable": tr, "frozen": fr, "ema": ema}


def build_policy(cfg: PolicyConfig, stats: NormStats | None = None, seed: int | None = 0, **kw: Any) -> Policy:
    """A freshly initialised Policy; ``seed`` seeds torch's RNG for the trainable weights (None = leave it)."""
    if seed is not None:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(seed))
            return Policy(cfg, stats, **kw)
    return Policy(cfg, stats, **kw)
