"""Controllers: what a closed loop asks for actions (evaluation campaigns and live rollouts alike).

The one protocol, :class:`Controller`: ``reset(seed)`` starts an episode (expert noise and DP
sampling are seeded with it), ``act(obs, info=None) -> action (A,)`` in robot units (``info`` is the
previous step's :class:`~stereopatch.envs.base.StepInfo` where the loop has one: the scripted
experts may read it), ``check(spec)`` refuses an environment of other sizes, and ``last`` holds a
:class:`Decision` for the step just taken (the newest predicted chunk, whether it re-planned, the
inference time). ``chunk_shape`` is ``(H_chunk, A)`` for controllers that predict chunks, else None.
``act`` is never called concurrently with itself.

:class:`PolicyController` runs a Policy through the chunk executor; :class:`ExpertController` runs
the task's scripted expert. The workbench adds an asynchronous policy controller for live rollouts
(``workbench/rollout/controllers.py``) with the same protocol.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, Sequence

import numpy as np

from stereopatch.core.types import Observation
from stereopatch.encoders.base import ENCODER_PRECISIONS


class Controller(Protocol):
    chunk_shape: tuple[int, int] | None
    last: "Decision | None"

    def check(self, spec: Any) -> None: ...

    def reset(self, seed: int | None = None) -> None: ...

    def act(self, obs: Observation, info: Any = None) -> np.ndarray: ...


@dataclass
class Decision:
    """One step's controller output: ``action (A,)``; ``chunk (H_chunk, A)`` or None; ``replanned``;
    ``infer_ms`` (model time of this step's inference, 0 without one); ``act_ms`` (whole call)."""

    action: np.ndarray
    chunk: np.ndarray | None = None
    replanned: bool = False
    infer_ms: float = 0.0
    act_ms: float = 0.0


class ExecutionError(ValueError):
    """An execution option that does not fit the policy (``--n-action-steps`` against its chunk
    length, or with ``--mode ensemble``): one line naming the flag."""


def reuse_mode(mode: str | None, n_action_steps: int | None, chunk: int | None = None) -> str | None:
    """The executor mode for chunk reuse (``--n-action-steps N``, LeRobot's ``n_action_steps``): infer
    once, execute the chunk's first N actions, then infer again, i.e. the ``queue`` mode with N
    actions per chunk. Without N, ``mode`` is returned unchanged (the policy's default: temporal
    ensembling for ACT with ``temporal_ensemble``, one inference every step). N with
    ``mode="ensemble"`` is refused (ensembling infers every step and reuses no chunk), as is N
    outside ``1..chunk`` when the policy's ``chunk`` length is given (:class:`ExecutionError`)."""
    if n_action_steps is None:
        return mode
    if mode == "ensemble":
        raise ExecutionError(f"--n-action-steps {n_action_steps} reuses the chunk between inferences (queue "
                             "execution); --mode ensemble infers every step: give one of them")
    if isinstance(n_action_steps, bool) or not isinstance(n_action_steps, int) or n_action_steps < 1 or (
            chunk is not None and n_action_steps > chunk):
        upto = f"1..{chunk} (the policy's chunk length is {chunk})" if chunk is not None else ">= 1"
        raise ExecutionError(f"--n-action-steps must be in {upto}, got {n_action_steps!r}")
    return "queue"


class PolicyController:
    """A Policy run through ``stereopatch.core.executor.ChunkExecutor`` (chunk queue or temporal
    ensembling, ``mode``). DP sampler noise is seeded per episode with the episode's seed."""

    def __init__(self, policy: Any, *, mode: str | None = None, n_action_steps: int | None = None,
                 k: float | None = None, steps: int | None = None, name: str = "policy"):
        from stereopatch.core.executor import ChunkExecutor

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

    def act(self, obs: Observation, info: Any = None) -> np.ndarray:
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

    def act(self, obs: Observation, info: Any = None) -> np.ndarray:
        t = time.perf_counter()
        a = np.asarray(self.expert.act(obs) if info is None else self.expert.act(obs, info), dtype=np.float32)
        self.last = Decision(action=a, act_ms=(time.perf_counter() - t) * 1e3)
        return a


def make_controller(policy: str, env: Any, *, mode: str | None = None, device: Any = None,
                    n_action_steps: int | None = None, head_backend: str = "aten",
                    encoder_precision: str | None = None) -> Controller:
    """``expert`` (the task's scripted expert), a policy checkpoint directory (``load_policy`` on
    ``device``, default CPU) or a policy server ``ws://HOST:PORT`` (``stereopatch.remote.open_policy``)
    run through the chunk executor; sizes checked against ``env.spec``. ``n_action_steps``: reuse
    each chunk for that many steps (:func:`reuse_mode`; not for the expert). ``head_backend``:
    ``Policy.set_linear_backend`` of a loaded checkpoint (:func:`open_with_backend`); ``encoder_precision``:
    its ViT encoders' precision (:func:`set_vit_precision`; None keeps the checkpoint's)."""
    if policy == "expert":
        if n_action_steps is not None:
            raise ExecutionError("--n-action-steps is for a policy: the scripted expert predicts no chunks")
        if head_backend != "aten":
            raise ExecutionError("--head-backend is for a policy: the scripted expert runs no network")
        if encoder_precision is not None:
            raise ExecutionError("--encoder-precision is for a policy: the scripted expert runs no encoder")
        return ExpertController(env)
    from stereopatch.remote import policy_label

    reuse_mode(mode, n_action_steps)  # refused before a policy loads
    pol = open_with_backend(policy, device, head_backend, encoder_precision)
    try:
        mode = reuse_mode(mode, n_action_steps, int(pol.chunk))
        ctrl = PolicyController(pol, mode=mode, n_action_steps=n_action_steps, name=policy_label(policy))
        ctrl.check(env.spec)
    except BaseException:
        getattr(pol, "close", lambda: None)()  # a policy server's connection
        raise
    return ctrl


def open_with_backend(policy: str, device: Any = None, head_backend: str = "aten",
                      encoder_precision: str | None = None) -> Any:
    """``stereopatch.remote.open_policy``, then ``Policy.set_linear_backend(head_backend)`` (the fusion's
    and the ACT head's linear layers): an :class:`ExecutionError` naming ``--head-backend`` for an
    unknown name, a policy server (it runs its own backend) or a Diffusion Policy head with ``onednn``.
    ``encoder_precision`` (not None): :func:`set_vit_precision` on the loaded policy."""
    from stereopatch.remote import is_remote, open_policy

    if head_backend != "aten" and is_remote(policy):
        raise ExecutionError(f"--head-backend {head_backend} is for a policy checkpoint: a policy server "
                             f"({policy}) runs its own backend")
    if encoder_precision is not None:
        why = encoder_precision_refusal(encoder_precision)
        if why or is_remote(policy):
            raise ExecutionError(why or f"--encoder-precision {encoder_precision} is for a policy checkpoint: "
                                        f"a policy server ({policy}) runs its own encoders")
    pol = open_policy(policy, device=device)
    try:
        if head_backend != "aten":
            try:
                pol.set_linear_backend(head_backend)
            except ValueError as e:
                raise ExecutionError(f"--head-backend {head_backend}: {e}") from None
        if encoder_precision is not None:
            set_vit_precision(pol, encoder_precision)
    except BaseException:
        getattr(pol, "close", lambda: None)()
        raise
    return pol


# the frozen ViT encoder kinds (FrozenEncoder.int8_ok): the ones the reduced-precision options are for
VIT_ENCODER_KINDS = ("dinov3", "defm", "dinov2s", "dinov2s_depth")
# what --encoder-precision takes: every encoder precision but "auto" (the checkpoint's default)
FLAG_PRECISIONS = tuple(p for p in ENCODER_PRECISIONS if p != "auto")


def encoder_precision_refusal(precision: str, kinds: Sequence[str] | None = None) -> str | None:
    """Why ``--encoder-precision precision`` does not fit a policy whose encoder kinds are ``kinds``
    (None: not checked), or None: an unknown name, or no ViT encoder among ``kinds``."""
    if precision not in FLAG_PRECISIONS:
        return f"--encoder-precision must be one of {', '.join(FLAG_PRECISIONS)} (got {precision!r})"
    if kinds is not None and not any(k in VIT_ENCODER_KINDS for k in kinds):
        return (f"--encoder-precision {precision} is for the frozen ViT encoders ({', '.join(VIT_ENCODER_KINDS)}); "
                f"this policy's encoders are {', '.join(kinds) or 'none'}")
    return None


def set_vit_precision(policy: Any, precision: str) -> list[str]:
    """``FrozenEncoder.set_precision(precision)`` on each ViT encoder of ``policy``'s perception
    (``int8_ok``); the others (compact stand-ins) keep theirs. Returns the encoders' class names it was
    set on; an :class:`ExecutionError` naming ``--encoder-precision`` when there is none or one refuses."""
    why = encoder_precision_refusal(precision)
    if why:
        raise ExecutionError(why)
    perception = getattr(policy, "perception", None)
    encs = [e for e in (getattr(perception, "rgb_encoder", None), getattr(perception, "depth_encoder", None))
            if e is not None]
    vits = [e for e in encs if getattr(e, "int8_ok", False)]
    if not vits:
        kinds = [getattr(getattr(e, "cfg", None), "kind", None) or type(e).__name__ for e in encs]
        raise ExecutionError(encoder_precision_refusal(precision, kinds) or
                             f"--encoder-precision {precision}: the policy has no frozen ViT encoder")
    for e in vits:
        try:
            e.set_precision(precision)
        except ValueError as err:
            raise ExecutionError(f"--encoder-precision {precision}: {err}") from None
    return [type(e).__name__ for e in vits]
