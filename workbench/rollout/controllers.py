"""What the runner asks for actions: a policy through the chunk executor, or a scripted expert.

A controller has ``reset(seed)`` (new episode), ``act(obs) -> action (A,)`` in robot units, and
reports what it did in ``last``: a :class:`Decision` with the newest predicted chunk (policies),
whether it re-planned at this step and how long inference took. ``chunk_shape`` is
``(H_chunk, A)`` for controllers that predict chunks, else None. ``act`` runs on the runner's
inference thread, never concurrently with itself.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from stereopatch.types import Observation


@dataclass
class Decision:
    """One step's controller output: ``action (A,)``; ``chunk (H_chunk, A)`` or None; ``replanned``;
    ``infer_ms`` (model time of this step's inference, 0 without one); ``act_ms`` (whole call)."""

    action: np.ndarray
    chunk: np.ndarray | None = None
    replanned: bool = False
    infer_ms: float = 0.0
    act_ms: float = 0.0


class PolicyController:
    """A Policy run through ``stereopatch.executor.ChunkExecutor`` (chunk queue or temporal
    ensembling, ``mode``). DP sampler noise is seeded per episode with the episode's seed."""

    def __init__(self, policy: Any, *, mode: str | None = None, n_action_steps: int | None = None,
                 k: float | None = None, steps: int | None = None, name: str = "policy"):
        from stereopatch.executor import ChunkExecutor

        self.policy = policy
        self.name = name
        self.executor = ChunkExecutor(policy, mode=mode, n_action_steps=n_action_steps, k=k, steps=steps)
        self.mode = self.executor.mode
        self.chunk_shape: tuple[int, int] | None = (int(policy.chunk), int(policy.action_dim))
        self.last: Decision | None = None
        self._chunk: np.ndarray | None = None

    def check(self, spec: Any) -> None:
        """Raise ValueError when the policy does not fit the environment's action/state sizes."""
        if self.policy.action_dim != spec.action_dim or self.policy.state_dim != spec.state_dim:
            raise ValueError(f"policy {self.name} has action_dim {self.policy.action_dim} / state_dim "
                             f"{self.policy.state_dim}, the environment has {spec.action_dim} {list(spec.action_names)}"
                             f" / {spec.state_dim} {list(spec.state_names)}")

    def reset(self, seed: int | None = None) -> None:
        self.executor.seed = seed
        self.executor.reset()
        self._chunk = None
        self.last = None

    def act(self, obs: Observation) -> np.ndarray:
        t = time.perf_counter()
        action = np.asarray(self.executor.step(obs), dtype=np.float32)
        replanned = bool(self.executor.replanned)
        infer_ms = 0.0
        if replanned and self.executor.last_output is not None:
            out = self.executor.last_output
            self._chunk = np.asarray(out.actions, dtype=np.float32).reshape(self.chunk_shape)
            infer_ms = float(out.timing.get("total", 0.0))
        self.last = Decision(action=action, chunk=self._chunk, replanned=replanned, infer_ms=infer_ms,
                             act_ms=(time.perf_counter() - t) * 1e3)
        return action


class AsyncPolicyController:
    """A Policy whose inference runs continuously on its own thread, decoupled from the control
    steps (for real-time control on a busy CPU or a slow model).

    Every ``act(obs)`` at step ``t`` posts ``obs`` as the newest input and returns at once with the
    action for ``t`` computed from the chunks that have *arrived* (each chunk is labelled with the
    step ``t0`` of the observation it was predicted from; entry ``t - t0`` is its action for ``t``):

    - ``ensemble``: ACT's temporal ensembling over every arrived chunk that covers ``t`` (weights
      ``exp(-k i)``, oldest first, as in ``stereopatch.executor.ensemble``); the inference thread
      re-plans on the newest observation as fast as it can;
    - ``queue``: the newest chunk from offset ``t - t0``; the next inference starts when the
      remaining actions of the first ``n_action_steps`` no longer cover the measured inference
      latency.

    ``act`` blocks only when no chunk covers ``t`` yet (the first step of an episode, or inference
    slower than a whole chunk); the runner's deadline then holds the robot. The result depends on
    timing, so unlike :class:`PolicyController` it is not reproducible step for step.
    """

    def __init__(self, policy: Any, *, mode: str | None = None, n_action_steps: int | None = None,
                 k: float | None = None, steps: int | None = None, rate_hz: float = 20.0, name: str = "policy"):
        import threading
        from collections import deque

        cfg = policy.cfg
        self.policy, self.name, self.steps = policy, name, steps
        self.mode = mode or ("ensemble" if cfg.temporal_ensemble is not None else "queue")
        if self.mode not in ("queue", "ensemble"):
            raise ValueError(f"unknown executor mode {self.mode!r}; known: queue, ensemble")
        self.n_action_steps = int(n_action_steps or cfg.n_action_steps)
        k = cfg.temporal_ensemble if k is None else k
        self.k = 0.01 if k is None else float(k)
        self.period = 1.0 / float(rate_hz)
        self.chunk_shape: tuple[int, int] | None = (int(policy.chunk), int(policy.action_dim))
        self.last: Decision | None = None
        self._cv = threading.Condition()
        self._chunks: deque = deque()  # (t0, chunk (H, A), infer_ms), oldest first
        self._history: deque = deque(maxlen=max(policy.n_obs_steps - 1, 1))
        self._job: tuple[int, int, Observation, list] | None = None
        self._epoch = 0
        self._t = 0
        self._seen_t0 = -1
        self._latency_s = 0.0
        self._gen: Any = None
        self._closed = False
        self._thread = threading.Thread(target=self._loop, name="rollout-async-inference", daemon=True)
        self._thread.start()

    def check(self, spec: Any) -> None:
        PolicyController.check(self, spec)  # type: ignore[arg-type]

    def reset(self, seed: int | None = None) -> None:
        import torch

        with self._cv:
            self._epoch += 1
            self._chunks.clear()
            self._history.clear()
            self._job, self._t, self._seen_t0 = None, 0, -1
            self._gen = torch.Generator().manual_seed(int(seed)) if seed is not None else None
            self.policy.reset()
            self.last = None

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()

    def _covering(self, t: int) -> list:
        H = self.chunk_shape[0]
        return [c for c in self._chunks if c[0] <= t < c[0] + H]

    def act(self, obs: Observation) -> np.ndarray:
        from stereopatch.executor import ensemble

        t0_call = time.perf_counter()
        with self._cv:
            t = self._t
            hist = list(self._history) if self.policy.n_obs_steps > 1 else []
            posted = False
            if not self._covering(t):
                self._job, posted = (self._epoch, t, obs, hist), True
                self._cv.notify_all()
                while not self._covering(t) and not self._closed:
                    self._cv.wait()  # nothing covers this step yet: the runner's deadline decides
                if self._closed:
                    raise RuntimeError("the controller was closed")
            cov = self._covering(t)
            H = self.chunk_shape[0]
            while self._chunks and self._chunks[0][0] + H <= t:
                self._chunks.popleft()
            newest = cov[-1]
            if self.mode == "ensemble":
                action = ensemble([c[1][t - c[0]][None] for c in cov], self.k)[0]
                want = True  # re-plan on the newest observation whenever the model is free
            else:
                action = newest[1][t - newest[0]]
                left = self.n_action_steps - (t - newest[0]) - 1  # actions of this chunk after this one
                want = left * self.period <= self._latency_s + self.period
            if want and not posted:
                self._job = (self._epoch, t, obs, hist)  # the newest observation wins the slot
                self._cv.notify_all()
            replanned = newest[0] != self._seen_t0
            self._seen_t0 = newest[0]
            if self.policy.n_obs_steps > 1:
                self._history.append(obs)
            self._t = t + 1
        self.last = Decision(action=np.asarray(action, np.float32), chunk=newest[1], replanned=replanned,
                             infer_ms=newest[2] if replanned else 0.0, act_ms=(time.perf_counter() - t0_call) * 1e3)
        return self.last.action

    def _loop(self) -> None:
        while True:
            with self._cv:
                while self._job is None and not self._closed:
                    self._cv.wait()
                if self._closed:
                    return
                (epoch, t0, obs, hist), self._job = self._job, None
                gen = self._gen
            noise = self.policy.sample_noise(1, generator=gen, steps=self.steps) if gen is not None else None
            try:
                out = self.policy.infer(obs, noise=noise, steps=self.steps,
                                        history=[[h] for h in hist] if self.policy.n_obs_steps > 1 else None)
            except Exception:  # the control side sees no new chunk: its deadline holds the robot
                continue
            ms = float(out.timing.get("total", 0.0))
            with self._cv:
                if epoch == self._epoch:
                    self._chunks.append((t0, np.asarray(out.actions, np.float32).reshape(self.chunk_shape), ms))
                    self._latency_s = 0.8 * self._latency_s + 0.2 * ms / 1e3 if self._latency_s else ms / 1e3
                    self._cv.notify_all()


class ExpertController:
    """The task's scripted expert (needs the simulator's privileged ``task_state``: the embedded
    simulator, or a bridge serving a ``sim:`` driver). Its noise is reseeded with the episode seed."""

    name = "expert"

    def __init__(self, env: Any, noise: float = 1.0):
        from stereopatch.envs.experts import EXPERTS

        task = env.spec.task
        if task not in EXPERTS:
            raise ValueError(f"no scripted expert for task {task!r}; known: {', '.join(sorted(EXPERTS))}")
        if not hasattr(env, "task_state"):
            raise ValueError("the scripted expert needs the simulator's state (task_state); this environment has none")
        self.expert = EXPERTS[task](env, seed=None, noise=noise)
        self.chunk_shape = None
        self.last: Decision | None = None

    def check(self, spec: Any) -> None:
        pass

    def reset(self, seed: int | None = None) -> None:
        self.expert.reset(seed)
        self.last = None

    def act(self, obs: Observation) -> np.ndarray:
        t = time.perf_counter()
        a = np.asarray(self.expert.act(obs), dtype=np.float32)
        self.last = Decision(action=a, act_ms=(time.perf_counter() - t) * 1e3)
        return a


def make_controller(policy: str, env: Any, *, mode: str | None = None, inference: str = "sync",
                    rate_hz: float | None = None) -> Any:
    """``expert`` (the scripted expert) or a policy checkpoint directory (``load_policy``), run
    through the chunk executor (``inference="sync"``) or :class:`AsyncPolicyController` (``async``)."""
    if policy == "expert":
        return ExpertController(env)
    from pathlib import Path

    from stereopatch.checkpoint import load_policy

    return policy_controller(load_policy(policy), env.spec, mode=mode, inference=inference, rate_hz=rate_hz,
                             name=Path(policy).name)


def policy_controller(policy: Any, spec: Any, *, mode: str | None = None, inference: str = "sync",
                      rate_hz: float | None = None, name: str = "policy") -> Any:
    """A loaded Policy as a controller for an environment with ``spec`` (sizes checked)."""
    if inference not in ("sync", "async"):
        raise ValueError(f"inference must be 'sync' or 'async', got {inference!r}")
    if inference == "async":
        ctrl: Any = AsyncPolicyController(policy, mode=mode, rate_hz=rate_hz or spec.control_hz, name=name)
    else:
        ctrl = PolicyController(policy, mode=mode, name=name)
    ctrl.check(spec)
    return ctrl
