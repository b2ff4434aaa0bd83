"""Adapters and helpers for the policy server tests (a numpy-only adapter, and ones that misbehave
on purpose). The file is also loaded by ``stereopatch-policy-server FILE.py:FACTORY`` in a
subprocess, so it imports nothing of the tests."""

from __future__ import annotations

import time

import numpy as np

from stereopatch_policy_server import protocol as P
from stereopatch_policy_server.adapter import AdapterError, PolicyAdapter

H, W, S, A, T = 16, 24, 5, 3, 4


class LinearAdapter(PolicyAdapter):
    """Normalised actions = tanh(features @ M) over (mean image, depth mean, state), per chunk step;
    robot units = 2 * normalised + 1. ``batched`` optional, so that the server's loop is tested too."""

    name = "linear"

    def __init__(self, batched: bool = True, delay_s: float = 0.0, nan_at: int | None = None,
                 raise_on: str | None = None):
        rng = np.random.default_rng(7)
        self.M = rng.normal(size=(3 + 1 + S, T * A)).astype(np.float64)
        self.delay_s, self.nan_at, self.raise_on = float(delay_s), nan_at, raise_on
        self.capabilities = frozenset({"normalized_actions", "depth_input", "reset", *(["batched"] if batched else [])})
        self.calls: list[int] = []  # batch size of every infer_batch call
        self.resets = 0

    def spec(self):
        return P.make_spec([P.camera_spec("front", (H, W, 3), has_depth=True), P.camera_spec("side", (H, W, 3))],
                           S, A, T, action_names=["x", "y", "z"])

    def features(self, o) -> np.ndarray:
        return np.concatenate([o["images"]["front"].reshape(-1, 3).mean(0) / 255.0,
                               [float(o["depth"]["front"].mean()) if "front" in o["depth"] else 0.0],
                               o["state"].astype(np.float64)])

    def infer_batch(self, observations, seed=None):
        self.calls.append(len(observations))
        if self.raise_on == "infer":
            raise AdapterError("the policy is not loaded (told to fail)")
        if self.raise_on == "crash":
            raise RuntimeError("cuda out of memory (simulated)")
        if self.delay_s:
            time.sleep(self.delay_s)
        a_n = np.tanh(np.stack([self.features(o) for o in observations]) @ self.M).reshape(-1, T, A)
        a = 2.0 * a_n + 1.0
        if self.nan_at is not None:
            a[self.nan_at, 0, 0] = np.nan
        return a.astype(np.float32), a_n.astype(np.float32)

    def reset(self):
        self.resets += 1


def linear(**kw) -> LinearAdapter:
    return LinearAdapter(**kw)


def obs(rng: np.random.Generator, depth: bool = True) -> dict:
    return P.observation({"front": rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
                          "side": rng.integers(0, 256, (H, W, 3), dtype=np.uint8)},
                         rng.normal(size=S), depth={"front": rng.uniform(0.3, 2.0, (H, W))} if depth else None)
