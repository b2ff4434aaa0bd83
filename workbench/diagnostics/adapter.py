"""The policy contract of the bundled StereoPatch policies (docs/diagnostics.md, "The policy contract").

:class:`StereoPatchDiagnosable` gives a ``stereopatch.model.policy.Policy`` (ACT or DP head, any
perception variant) the :class:`~.contract.DiagnosablePolicy` protocol; its computations are the
StereoPatch paths in :mod:`.stereopatch_paths`. :func:`as_diagnosable` wraps a Policy once (the
wrapper is kept with the Policy object) and passes an object that already satisfies the protocol
through; anything else is a one-line :class:`MissingCapability`.
"""

from __future__ import annotations

import weakref
from contextlib import AbstractContextManager
from typing import Any

import numpy as np

from .contract import (Capability, CameraSpec, DiagnosablePolicy, MissingCapability, ObservationSpec, TokenLayout,
                       TokenSlot)

__all__ = ["StereoPatchDiagnosable", "as_diagnosable", "head_kind", "stored_features", "native_policy"]


_WRAPPED: "weakref.WeakKeyDictionary[Any, StereoPatchDiagnosable]" = weakref.WeakKeyDictionary()


def as_diagnosable(policy: Any) -> DiagnosablePolicy:
    """``policy`` as a :class:`DiagnosablePolicy`: an object satisfying the protocol as it is, a
    ``stereopatch.model.policy.Policy`` through its :class:`StereoPatchDiagnosable` (made once per Policy
    object), a ``stereopatch.remote.RemotePolicy`` through ``remote_paths.RemoteDiagnosable``; anything
    else is a one-line :class:`MissingCapability`."""
    if isinstance(policy, DiagnosablePolicy):
        return policy
    from stereopatch.model.policy import Policy

    if isinstance(policy, Policy):
        d = _WRAPPED.get(policy)
        if d is None:
            d = _WRAPPED[policy] = StereoPatchDiagnosable(policy)
        return d
    from .remote_paths import RemoteDiagnosable, is_remote_policy

    if is_remote_policy(policy):  # a policy server's policy (stereopatch.remote.RemotePolicy)
        d = _WRAPPED.get(policy)
        if d is None:
            d = _WRAPPED[policy] = RemoteDiagnosable(policy)
        return d
    raise MissingCapability(f"policy of type {type(policy).__name__} lacks the diagnostics contract: it is "
                            "neither a StereoPatch Policy nor a DiagnosablePolicy")


def native_policy(policy: Any) -> Any:
    """The ``stereopatch.model.policy.Policy`` behind ``policy`` (a Policy or its wrapper), else None."""
    from stereopatch.model.policy import Policy

    if isinstance(policy, StereoPatchDiagnosable):
        return policy.policy
    return policy if isinstance(policy, Policy) else None


def head_kind(policy: Any) -> str | None:
    """``"act"`` / ``"dp"`` for a bundled StereoPatch policy; None for a policy outside the bundle
    (the contract does not name heads)."""
    pol = native_policy(policy)
    return None if pol is None else str(pol.head_kind)


def stored_features(policy: Any, frames: list[tuple[Any, int, Any]], cache_dir: Any = None) -> Any:
    """Serve the frozen features of ``frames`` (``(episode, t, observation)``) that the on-disk feature
    cache holds to a StereoPatch policy's encoders (``stereopatch.training.features.CachedFeatures``:
    verified reads, nothing computed or written); returns the reader. A policy outside the bundle has
    no frozen encoders to serve: None, nothing done."""
    pol = native_policy(policy)
    if pol is None:
        return None
    from stereopatch.training.features import CachedFeatures

    reader = CachedFeatures(pol, cache_dir)
    for ep, t, obs in frames:
        reader.prime(ep, [t], [obs])
    return reader


class StereoPatchDiagnosable:
    """The contract of a bundled ``stereopatch.model.policy.Policy`` (ACT or DP head, any perception variant).

    Memory order (``token_layout``): ACT's encoder memory is ``[latent, O_t]``, DP conditions on
    ``O_t``; ``O_t`` holds per observation step the perception tokens pooled ``token_pool`` x
    ``token_pool`` (row-major on the pooled grid, one group per token group: fused ``rgbd``, or
    ``rgb`` then ``depth`` for late concat), the wrist tokens, then one state token. The captured
    attention (``attention_layout``) is the fusion's RGB-patch -> depth-patch cross-attention: its
    keys are the scene camera's depth cells on the perception grid, row-major."""

    scene_camera = "rgb"
    wrist_camera = "wrist"

    def __init__(self, policy: Any, name: str | None = None):
        self.policy = policy
        cfg = policy.cfg
        self.name = name or str(getattr(cfg, "name", None) or type(policy).__name__)

    # -- description ---------------------------------------------------------------------------

    def _is_fused(self) -> bool:
        return self.policy.perception.fusion is not None

    def observation_spec(self) -> ObservationSpec:
        cfg, P = self.policy.cfg, self.policy.perception
        uses_depth = P.depth_encoder is not None or P.raw is not None
        H, W = (int(x) for x in cfg.perception.image_size)
        h, w = (int(x) for x in cfg.wrist.image_size)
        return ObservationSpec(cameras=(CameraSpec(self.scene_camera, (H, W, 3), has_depth=uses_depth),
                                        CameraSpec(self.wrist_camera, (h, w, 3))),
                               state_dim=int(self.policy.state_dim), action_dim=int(self.policy.action_dim),
                               state_units="robot units of the training episodes",
                               action_units="robot units of the training episodes", grid=tuple(P.grid))

    def capabilities(self) -> frozenset[Capability]:
        P = self.policy.perception
        caps = {Capability.BATCHED, Capability.SALIENCY, Capability.SUPPORT, Capability.LATENCY,
                Capability.SWAPS_RGB}
        if self._is_fused():
            caps.add(Capability.ATTENTION)
        if P.depth_encoder is not None or P.raw is not None:
            caps |= {Capability.DEPTH_INPUT, Capability.SWAPS_DEPTH}
        return frozenset(caps)

    def lacks(self, capability: Capability) -> str:
        variant = self.policy.perception.variant
        if capability is Capability.ATTENTION:
            return f"its perception variant {variant!r} has no cross-attention (only StereoPatch fusion has)"
        if capability in (Capability.DEPTH_INPUT, Capability.SWAPS_DEPTH):
            return f"its perception variant {variant!r} reads no depth map"
        return "not offered by this policy"

    def _streams(self) -> list[str]:
        P = self.policy.perception
        if P.token_groups == 2:
            return ["rgb", "depth"]
        if P.fusion is not None or P.raw is not None or (P.rgb_encoder is not None and P.depth_encoder is not None):
            return ["rgbd"]
        return ["rgb" if P.rgb_encoder is not None else "depth"]

    def token_layout(self) -> TokenLayout:
        from stereopatch.heads.observation import pooled_grid

        pol = self.policy
        ob = pol.obs  # the O_t assembly: pooling, wrist tokens, steps
        pg = tuple(pooled_grid(tuple(pol.perception.grid), ob.pool))
        streams = self._streams()
        slots: list[TokenSlot] = []
        if pol.head_kind == "act":
            slots.append(TokenSlot("latent"))
        for step in range(int(ob.n_obs_steps)):
            for s in streams:
                slots += TokenLayout.grid_cells(self.scene_camera, pg, s, step)
            slots += [TokenSlot("wrist", self.wrist_camera, step=step) for _ in range(int(ob.n_wrist))]
            slots.append(TokenSlot("state", step=step))
        return TokenLayout(tuple(slots), {(self.scene_camera, s): pg for s in streams})

    def attention_layout(self) -> TokenLayout:
        grid = tuple(self.policy.perception.grid)
        return TokenLayout(tuple(TokenLayout.grid_cells(self.scene_camera, grid, "depth")),
                           {(self.scene_camera, "depth"): grid})

    # -- computation (stereopatch_paths.py holds the StereoPatch paths) ---------------------------

    def predictor(self, steps: int | None = None, hold: AbstractContextManager | None = None):
        from .stereopatch_paths import PolicyPredictor

        return PolicyPredictor(self.policy, steps, hold)

    def sample_noise(self, n: int, seed: int, steps: int | None = None) -> np.ndarray | None:
        from .stereopatch_paths import _noise_np

        return _noise_np(self.policy, n, seed, steps)

    def analyze(self, obs, *, noise=None, seed=0, steps=None, units="normalized", with_points=True, saliency=True):
        from .stereopatch_paths import stereopatch_analyze

        return stereopatch_analyze(self.policy, obs, noise=noise, seed=seed, steps=steps, units=units,
                                   with_points=with_points, saliency=saliency)

    def saliency(self, obs, *, noise=None, seed=0, steps=None, units="normalized"):
        from .stereopatch_paths import stereopatch_saliency

        return stereopatch_saliency(self.policy, obs, noise=noise, seed=seed, steps=steps, units=units)

    def profile(self, obs, **kw):
        from .stereopatch_paths import stereopatch_profile

        return stereopatch_profile(self.policy, obs, **kw)
