"""The adapter interface: what a policy framework implements to be served (docs/policies.md,
"Writing an adapter").

Subclass :class:`PolicyAdapter`, fill in :meth:`spec` and :meth:`infer_batch`, and offer more by
overriding the other methods and naming them in ``capabilities``. Observations arrive validated
(see ``protocol.check_observation``: images uint8 (H, W, 3) of the spec's shapes, depth float32
(H, W) metres, state float32 (S,)); what a method returns is validated by the server before it is
sent (shapes, finite actions: ``nan_output`` otherwise). A method that raises sends the client a
``policy_error`` with the exception's one line (:class:`AdapterError` for messages meant for the
user); the server keeps serving.

The server calls the adapter from one worker thread, one request at a time (whatever the number of
connections), so an adapter needs no locking.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np


class AdapterError(Exception):
    """Raised by an adapter for a problem the client should read (sent as ``policy_error``)."""


Observation = Mapping[str, Any]  # {"images": {cam: uint8 HxWx3}, "depth": {cam: float32 HxW}, "state": float32 (S,)}


class PolicyAdapter:
    """Base class of a served policy.

    Attributes:
        name: a short name for messages and the server's hello.
        capabilities: names from ``protocol.CAPABILITIES`` this adapter offers: ``batched`` (infer_batch
            runs B observations in one pass), ``normalized_actions``, ``attention`` (:meth:`capture`),
            ``saliency``, ``depth_input`` (reads depth), ``profile``, ``reset``, ``seeded``, ``history``
            (conditions on earlier steps: :meth:`infer_batch`, :meth:`capture` and :meth:`saliency`
            are called with ``history=`` when a request carries one).
    """

    name: str = "policy"
    capabilities: frozenset[str] = frozenset()

    def spec(self) -> dict[str, Any]:
        """The observation spec (``protocol.make_spec``): cameras, state/action dims and units, chunk."""
        raise NotImplementedError

    def token_layout(self) -> dict[str, Any] | None:
        """The memory's token layout (``protocol.token_layout``), or None without attention capture."""
        return None

    def infer_batch(self, observations: Sequence[Observation], seed: int | None = None
                    ) -> tuple[np.ndarray, np.ndarray | None]:
        """``(actions (B, chunk, A) in robot units, normalised actions (B, chunk, A) or None)``.
        Must not depend on how the observations are batched (observation i with seed s gives the
        same chunk alone or in a batch). A ``history`` adapter also takes ``history=``: per
        observation, a list of the earlier observations of its rollout (oldest first, maybe empty;
        the server never stores them)."""
        raise NotImplementedError

    def capture(self, observation: Observation, seed: int | None = None) -> dict[str, Any]:
        """One explicit inference with attention capture: ``{"token_layout", "layers": [{"name",
        "kind": "cross"|"self", "weights": (heads, Q, K)}], "actions" (1, chunk, A),
        "actions_normalized"}``. Must leave any action queue / ensembling state untouched. A
        ``history`` adapter also takes ``history=`` (the earlier observations, oldest first)."""
        raise NotImplementedError

    def saliency(self, observation: Observation, seed: int | None = None, units: str = "normalized"
                 ) -> dict[str, Any]:
        """Gradients of ``0.5 * ||A||_F^2``: ``{"images": {cam: (H, W, 3)}, "depth": {cam: (H, W)},
        "state": (S,) or None, "objective", "actions", "actions_normalized"}`` (images in [0, 1] units)."""
        raise NotImplementedError

    def profile(self, observation: Observation, repeats: int = 5) -> list[dict[str, Any]]:
        """Per-stage latency: ``[{"name", "ms"}]`` (median over ``repeats``)."""
        raise NotImplementedError

    def reset(self) -> None:
        """Forget any per-episode state (action queue, observation history)."""

    def close(self) -> None:
        """Release what the adapter holds (called once when the server stops)."""
