"""What the runner asks for actions: the library's controllers (``stereopatch/evaluation/controllers.py``: a
policy through the chunk executor, the scripted expert) and, for live rollouts, an asynchronous
policy controller that keeps inferring on the newest observation while the robot moves.

All follow the one protocol of ``stereopatch.evaluation.controllers.Controller`` (``reset``, ``act``,
``check``, ``last``, ``chunk_shape``). ``act`` runs on the runner's inference thread, never
concurrently with itself.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from stereopatch.evaluation.controllers import Decision, ExpertController, PolicyController  # noqa: F401
from stereopatch.core.types import Observation


class AsyncPolicyController:
    """A Policy whose inference runs continuously on its own thread, decoupled from the control
    steps (for real-time control on a busy CPU or a slow model).

    Every ``act(obs)`` at step ``t`` posts ``obs`` as the newest input and returns at once with the
    action for ``t`` computed from the chunks that have *arrived* (each chunk is labelled with the
    step ``t0`` of the observation it was predicted from; entry ``t - t0`` is its action for ``t``):

    - ``ensemble``: ACT's temporal ensembling over every arrived chunk that covers ``t`` (weights
      ``exp(-k i)``, oldest first, as in ``stereopatch.core.executor.ensemble``); the inference thread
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

    def act(self, obs: Observation, info: Any = None) -> np.ndarray:
        from stereopatch.core.executor import ensemble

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


def make_controller(policy: str, env: Any, *, mode: str | None = None, inference: str = "sync", device: Any = None,
                    rate_hz: float | None = None, n_action_steps: int | None = None, head_backend: str = "aten") -> Any:
    """``expert`` (the scripted expert), a policy checkpoint directory (``load_policy``) or a policy
    server ``ws://HOST:PORT`` (``stereopatch.remote.open_policy``), run
    through the chunk executor (``inference="sync"``) or :class:`AsyncPolicyController` (``async``).
    ``n_action_steps``: reuse each chunk for that many steps (``stereopatch.evaluation.controllers.reuse_mode``;
    an :class:`~stereopatch.evaluation.controllers.ExecutionError` when it does not fit); ``head_backend``:
    ``Policy.set_linear_backend`` of a loaded checkpoint (refused for a policy server or a DP head)."""
    from stereopatch.evaluation.controllers import make_controller as library_controller, open_with_backend, reuse_mode

    if policy == "expert" or inference == "sync":
        return library_controller(policy, env, mode=mode, device=device, n_action_steps=n_action_steps,
                                  head_backend=head_backend)
    from stereopatch.remote import policy_label

    reuse_mode(mode, n_action_steps)  # refused before a policy loads
    pol = open_with_backend(policy, device, head_backend)
    try:
        return policy_controller(pol, env.spec, mode=mode, inference=inference, rate_hz=rate_hz,
                                 name=policy_label(policy), n_action_steps=n_action_steps)
    except BaseException:
        getattr(pol, "close", lambda: None)()
        raise


def policy_controller(policy: Any, spec: Any, *, mode: str | None = None, inference: str = "sync",
                      rate_hz: float | None = None, name: str = "policy", n_action_steps: int | None = None) -> Any:
    """A loaded Policy as a controller for an environment with ``spec`` (sizes checked); with
    ``n_action_steps`` each chunk is reused for that many steps (queue execution)."""
    from stereopatch.evaluation.controllers import reuse_mode

    if inference not in ("sync", "async"):
        raise ValueError(f"inference must be 'sync' or 'async', got {inference!r}")
    mode = reuse_mode(mode, n_action_steps, int(policy.chunk))
    if inference == "async":
        ctrl: Any = AsyncPolicyController(policy, mode=mode, n_action_steps=n_action_steps,
                                          rate_hz=rate_hz or spec.control_hz, name=name)
    else:
        ctrl = PolicyController(policy, mode=mode, n_action_steps=n_action_steps, name=name)
    ctrl.check(spec)
    return ctrl
