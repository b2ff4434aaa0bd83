"""The diagnostics' entry points, through the policy contract.

The public entry points (:func:`analyze_frame`, :func:`frame_attention`, :func:`frame_saliency`,
:func:`predict_fn`, :func:`noise_fn`, :func:`profile_policy`) take any
:class:`~.contract.DiagnosablePolicy` (a bundled ``stereopatch.model.policy.Policy`` is wrapped by
:func:`~.adapter.as_diagnosable`), check the capability they need with :func:`~.contract.require`
(a one-line ``policy X lacks ...`` error) and call the protocol only. How
:class:`~.adapter.StereoPatchDiagnosable` implements it on a :class:`stereopatch.model.policy.Policy` is
in :mod:`.stereopatch_paths` (one-pass frame analysis: forward with capture + saliency backward;
static observation history); its names are re-exported here for callers that import them from
the engine.

Module order (each imports only those before it): contract -> timing, attention, saliency, swaps
-> stereopatch_paths -> adapter -> engine.
"""

from __future__ import annotations

from contextlib import AbstractContextManager
from typing import TYPE_CHECKING, Any

import numpy as np

from stereopatch.core.types import Observation

from .adapter import StereoPatchDiagnosable, as_diagnosable
from .attention import AttentionBundle
from .contract import Capability, DiagnosablePolicy, MissingCapability, require
from .saliency import Saliency
from .stereopatch_paths import (FrameAnalysis, FrameTokens, PolicyPredictor, _noise_np, frame_tokens,
                                stereopatch_analyze, stereopatch_profile, stereopatch_saliency, token_action_fn)
from .swaps import NoiseFn, PredictFn
from .timing import LatencyBudget

if TYPE_CHECKING:
    from stereopatch.model.policy import Policy

__all__ = ["analyze_frame", "frame_attention", "frame_saliency", "noise_fn", "predict_fn", "profile_policy",
           # the StereoPatch paths, re-exported
           "FrameAnalysis", "FrameTokens", "PolicyPredictor", "StereoPatchDiagnosable", "as_diagnosable",
           "frame_tokens", "stereopatch_analyze", "stereopatch_profile", "stereopatch_saliency", "token_action_fn",
           "_noise_np"]


def noise_fn(policy: DiagnosablePolicy | "Policy", steps: int | None = None) -> NoiseFn:
    """``noise_fn(n, seed)`` for :func:`swaps.swap_deltas`: the policy's own sampler noise."""
    d = as_diagnosable(policy)
    return lambda n, seed: d.sample_noise(n, seed, steps)


def predict_fn(policy: DiagnosablePolicy | "Policy", steps: int | None = None,
               hold: AbstractContextManager | None = None) -> PredictFn:
    """The batched predictor :func:`swaps.swap_deltas` and the probes need for ``policy`` (for a
    StereoPatch Policy a :class:`PolicyPredictor`); a policy without batched inference is a one-line
    error."""
    d = as_diagnosable(policy)
    require(d, Capability.BATCHED)
    return d.predictor(steps, hold)


def frame_saliency(policy: DiagnosablePolicy | "Policy", obs: Observation, *, noise: Any = None, seed: int = 0,
                   steps: int | None = None, units: str = "normalized",
                   ft: FrameTokens | None = None) -> tuple[Saliency, np.ndarray]:
    """Action-response saliency of one frame and the actions it was taken on ``(chunk, A)`` (in
    ``units``). DP: the fixed ``noise`` (default: ``policy.sample_noise(1, seed)``). ``ft``: a
    StereoPatch Policy's :class:`FrameTokens` of the frame, already computed."""
    if ft is not None:
        return stereopatch_saliency(policy, obs, noise=noise, seed=seed, steps=steps, units=units, ft=ft)
    d = as_diagnosable(policy)
    require(d, Capability.SALIENCY)
    return d.saliency(obs, noise=noise, seed=seed, steps=steps, units=units)


def analyze_frame(policy: DiagnosablePolicy | "Policy", obs: Observation, *, noise: Any = None, seed: int = 0,
                  steps: int | None = None, units: str = "normalized", with_points: bool = True,
                  saliency: bool = True) -> FrameAnalysis:
    """One frame: actions, attention (None for a policy without attention capture) and
    action-response saliency (module docstring), through the policy contract.

    ``saliency=False``: the same forward pass without autograd and no backward pass (the actions and
    attention are those of the full analysis; ``saliency`` is None), for callers that show no saliency.
    With ``saliency`` a policy without input saliency is a one-line error."""
    d = as_diagnosable(policy)
    if saliency:
        require(d, Capability.SALIENCY)
    return d.analyze(obs, noise=noise, seed=seed, steps=steps, units=units, with_points=with_points,
                     saliency=saliency)


def frame_attention(policy: DiagnosablePolicy | "Policy", obs: Observation, *, seed: int = 0,
                    steps: int | None = None, with_points: bool = True) -> AttentionBundle:
    """The captured attention of one frame (forward pass only); a policy without attention capture
    is a one-line error (``policy X lacks attention capture: ...``)."""
    d = as_diagnosable(policy)
    require(d, Capability.ATTENTION)
    att = d.analyze(obs, seed=seed, steps=steps, with_points=with_points, saliency=False).attention
    if att is None:
        raise MissingCapability(f"policy {d.name!r} lacks {Capability.ATTENTION.value}: this frame's forward "
                                "pass captured no attention map")
    return att


def profile_policy(policy: Any, obs: Any, **kw: Any) -> list[LatencyBudget]:
    """Warm batch-1 latency of every stage of ``policy`` (a :class:`~.contract.DiagnosablePolicy`, or
    a StereoPatch Policy it wraps) on ``obs`` and the budgets: ``policy.profile(obs, **kw)``; a policy
    without a per-stage profile is a one-line error. The StereoPatch stages:
    :func:`~.stereopatch_paths.stereopatch_profile`."""
    d = as_diagnosable(policy)
    require(d, Capability.LATENCY)
    return d.profile(obs, **kw)
