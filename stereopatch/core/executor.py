"""Closed-loop execution of predicted action chunks: a chunk queue or ACT temporal ensembling.

``ChunkExecutor(policy).step(obs) -> action`` is called once per control step:

- ``queue`` (receding horizon, Diffusion Policy's default): when the queue is empty, infer a chunk
  and queue its first ``n_action_steps`` actions; pop one per step.
- ``ensemble`` (ACT's temporal ensembling): infer a chunk at *every* step; the action for step t
  averages every stored prediction for t, ``a_t = sum_i w_i a_t^(i) / sum_i w_i`` with
  ``w_i = exp(-k i)`` and ``i = 0`` for the *oldest* prediction (as in Zhao et al.; larger k
  weights old predictions more strongly relative to new ones, k = 0 is a plain mean).

With ``n_obs_steps > 1`` the executor remembers the last observations and passes them to
``Policy.infer(history=...)``, so the policy sees consecutive steps even between re-plans.
Observations may be one ``Observation`` (actions ``(A,)``) or a batch (list / ObservationBatch,
actions ``(B, A)``) for several environments stepped in lockstep.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np
import torch

from stereopatch.core.types import Observation, PolicyOutput

MODES = ("queue", "ensemble")


def default_mode(cfg: Any) -> str:
    """A policy config's execution mode: ``ensemble`` for ACT with ``temporal_ensemble`` set, else
    ``queue``. Diffusion Policy executes with its receding-horizon queue whatever its config's
    ``temporal_ensemble`` says (a DP config built by hand keeps ACT's default k); ensembling DP
    chunks needs an explicit ``mode="ensemble"``."""
    head = getattr(cfg, "head", "act")  # duck-typed policies without a head kind: by temporal_ensemble
    return "ensemble" if head == "act" and cfg.temporal_ensemble is not None else "queue"


class ChunkExecutor:
    """Turns a policy's action chunks into one action per control step (see module docstring)."""

    def __init__(self, policy: Any, *, mode: str | None = None, n_action_steps: int | None = None,
                 k: float | None = None, steps: int | None = None, seed: int | None = None):
        """``mode``: ``queue`` or ``ensemble`` (default: :func:`default_mode`, ``ensemble`` for ACT with
        ``temporal_ensemble``, else ``queue``); ``n_action_steps`` / ``k`` default to the config;
        ``steps`` = DDIM steps for DP; ``seed`` makes DP's sampler noise reproducible."""
        cfg = policy.cfg
        if mode is None:
            mode = default_mode(cfg)
        if mode not in MODES:
            raise ValueError(f"unknown executor mode {mode!r}; known: {', '.join(MODES)}")
        self.policy, self.mode, self.steps, self.seed = policy, mode, steps, seed
        self.n_action_steps = int(n_action_steps or cfg.n_action_steps)
        if not 1 <= self.n_action_steps <= policy.chunk:
            raise ValueError(f"n_action_steps must be in 1..{policy.chunk}, got {self.n_action_steps}")
        k = cfg.temporal_ensemble if k is None else k
        self.k = 0.01 if k is None else float(k)
        if self.k < 0 or not math.isfinite(self.k):
            raise ValueError(f"temporal ensembling k must be finite and >= 0, got {self.k}")
        self.last_output: PolicyOutput | None = None
        self.replanned = False
        self.reset()

    def reset(self) -> None:
        """Start a new episode: empty the queue, the ensemble buffer and the observation history."""
        self.t = 0
        self._queue: deque[np.ndarray] = deque()
        self._chunks: deque[tuple[int, np.ndarray]] = deque()  # (start step, (B, chunk, A))
        self._history: deque = deque(maxlen=max(self.policy.n_obs_steps - 1, 1))
        self._gen = torch.Generator().manual_seed(self.seed) if self.seed is not None else None
        self.policy.reset()

    def _infer(self, obs: Any, batch: int) -> np.ndarray:
        noise = None
        if self._gen is not None:
            noise = self.policy.sample_noise(batch, generator=self._gen, steps=self.steps)
        history = list(self._history) if self.policy.n_obs_steps > 1 else None
        out = self.policy.infer(obs if not isinstance(obs, Observation) else [obs], noise=noise, steps=self.steps,
                                history=None if history is None else
                                [h if not isinstance(h, Observation) else [h] for h in history])
        self.last_output = out
        return np.asarray(out.actions)  # (B, chunk, A)

    def step(self, obs: Any) -> np.ndarray:
        """The action to apply now, robot units: ``(A,)`` for one Observation, ``(B, A)`` batched."""
        single = isinstance(obs, Observation)
        batch = 1 if single else len(obs)
        self.replanned = False
        if self.mode == "queue":
            if not self._queue:
                chunk = self._infer(obs, batch)
                self._queue.extend(chunk[:, i] for i in range(self.n_action_steps))
                self.replanned = True
            action = self._queue.popleft()
        else:
            chunk = self._infer(obs, batch)
            self.replanned = True
            self._chunks.append((self.t, chunk))
            H = chunk.shape[1]
            while self._chunks and self.t - self._chunks[0][0] >= H:
                self._chunks.popleft()
            action = ensemble([c[:, self.t - t0] for t0, c in self._chunks], self.k)
        if self.policy.n_obs_steps > 1:
            self._history.append(obs)
        self.t += 1
        return action[0] if single else action


def ensemble(predictions: list[np.ndarray], k: float) -> np.ndarray:
    """Weighted mean of the predictions for one step, oldest first: weights ``exp(-k i)``, i = 0 oldest."""
    w = np.exp(-k * np.arange(len(predictions), dtype=np.float64))
    w /= w.sum()
    stacked = np.stack(predictions).astype(np.float64)  # (n, B, A)
    return np.tensordot(w, stacked, axes=1).astype(np.float32)
