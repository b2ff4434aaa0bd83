"""Serve a project checkpoint (a bundled StereoPatch policy) through the policy server package.

``python -m stereopatch_policy_server stereopatch.remote.serve_native:adapter --kwargs '{"checkpoint": DIR}'``
serves ``load_policy(DIR)`` over the protocol (docs/policies.md, "Using a remote policy"): what the
tests and the benchmark compare a remote policy with, and a way to run a policy on another machine
(its GPU) than the workbench.

:class:`NativeAdapter` offers ``batched`` inference (one ``Policy.infer`` call per batch),
``normalized_actions``, ``attention`` (the fusion's RGB-patch -> depth-cell cross-attention per block
and head: ``kind`` ``cross``, Q = the scene camera's patches row-major, K = its depth cells, the
capture's token layout), ``depth_input`` (for the variants that read depth), ``profile`` (per-stage
medians of ``infer``'s own timing), ``reset`` and ``seeded`` (DP: the sampler noise of every
observation comes from the request's seed, the same whatever the batch). The spec's extras carry
what a chunk executor reads (``head``, ``n_action_steps``, ``temporal_ensemble``) and
``observation_keys`` (camera -> Observation field).
"""

from __future__ import annotations

import time
from typing import Any, Sequence

import numpy as np

try:
    from stereopatch_policy_server import protocol as P
    from stereopatch_policy_server.adapter import AdapterError, PolicyAdapter
except ImportError as e:  # pragma: no cover - the message is the point
    from .client import INSTALL_HINT

    raise ImportError(INSTALL_HINT) from e

from stereopatch.core.types import Observation

SCENE, WRIST = "rgb", "wrist"


class NativeAdapter(PolicyAdapter):
    """A loaded ``stereopatch.model.policy.Policy`` as a :class:`PolicyAdapter` (see the module docstring)."""

    def __init__(self, policy: Any, name: str | None = None):
        from stereopatch.core.normalize import resolve_mode

        self.policy = policy
        cfg = policy.cfg
        self.name = name or str(getattr(cfg, "name", None) or "stereopatch")
        Pn = policy.perception
        self.reads_depth = Pn.depth_encoder is not None or getattr(Pn, "raw", None) is not None
        self.fused = Pn.fusion is not None
        caps = {"batched", "normalized_actions", "profile", "reset"}
        if self.fused:
            caps.add("attention")
        if self.reads_depth:
            caps.add("depth_input")
        if policy.head_kind == "dp":
            caps.add("seeded")
        self.capabilities = frozenset(caps)
        self.mode = resolve_mode(cfg.normalization, cfg.head)

    def spec(self) -> dict[str, Any]:
        pol, cfg = self.policy, self.policy.cfg
        H, W = (int(x) for x in cfg.perception.image_size)
        h, w = (int(x) for x in cfg.wrist.image_size)
        st = pol.normalizer.stats
        norm = {"mode": self.mode, **{k: {f: [float(x) for x in getattr(getattr(st, k), f)]
                                          for f in ("mean", "std", "min", "max")} for k in ("state", "action")}}
        return P.make_spec([P.camera_spec(SCENE, (H, W, 3), has_depth=self.reads_depth), P.camera_spec(WRIST, (h, w, 3))],
                           int(pol.state_dim), int(pol.action_dim), int(pol.chunk),
                           state_units="robot units of the training episodes",
                           action_units="robot units of the training episodes", grid=list(pol.perception.grid),
                           normalization=norm,
                           extras={"head": cfg.head, "n_action_steps": int(cfg.n_action_steps),
                                   "temporal_ensemble": cfg.temporal_ensemble,
                                   "observation_keys": {SCENE: "rgb", WRIST: "wrist"},
                                   "perception": cfg.perception.variant})

    def capture_layout(self) -> dict[str, Any]:
        grid = [int(g) for g in self.policy.perception.grid]
        return P.token_layout(P.camera_cells(SCENE, grid, "depth"), {(SCENE, "depth"): grid})

    def token_layout(self) -> dict[str, Any] | None:
        return self.capture_layout() if self.fused else None

    # -- observations --------------------------------------------------------------------------------
    def _obs(self, o: Any) -> Observation:
        img = o["images"]
        depth = (o.get("depth") or {}).get(SCENE)
        if depth is None:
            depth = np.zeros(img[SCENE].shape[:2], np.float32)
        return Observation(rgb=img[SCENE], depth=depth, wrist=img[WRIST], state=o["state"])

    def _noise(self, n: int, seed: int | None) -> Any:
        if self.policy.head_kind != "dp":
            return None
        one = self.policy.sample_noise(1, seed=0 if seed is None else int(seed))
        if one.ndim == 4:  # (1 + steps, 1, H, A): the observation axis is 1
            return one.expand(one.shape[0], n, *one.shape[2:]).contiguous()
        return one.expand(n, *one.shape[1:]).contiguous()

    def infer_batch(self, observations: Sequence[Any], seed: int | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        obs = [self._obs(o) for o in observations]
        out = self.policy.infer(obs, noise=self._noise(len(obs), seed))
        return np.asarray(out.actions), np.asarray(out.actions_normalized)

    def capture(self, observation: Any, seed: int | None = None) -> dict[str, Any]:
        if not self.fused:
            raise AdapterError(f"perception variant {self.policy.perception.variant!r} has no cross-attention")
        out = self.policy.infer([self._obs(observation)], capture=True, noise=self._noise(1, seed))
        tr = out.trace
        layers = [{"name": f"fusion.block{i}", "kind": "cross",
                   "weights": a[0].detach().float().cpu().numpy()} for i, a in enumerate(tr.alpha)]
        return {"token_layout": self.capture_layout(), "layers": layers, "actions": np.asarray(out.actions),
                "actions_normalized": np.asarray(out.actions_normalized)}

    def profile(self, observation: Any, repeats: int = 5) -> list[dict[str, Any]]:
        obs = [self._obs(observation)]
        noise = self._noise(1, 0)
        self.policy.infer(obs, noise=noise)  # warm-up
        runs = []
        for _ in range(int(repeats)):
            t = time.perf_counter()
            tm = dict(self.policy.infer(obs, noise=noise).timing)
            tm["total"] = (time.perf_counter() - t) * 1e3
            runs.append(tm)
        keys = [k for k in ("rgb_encoder", "depth_encoder", "fusion", "wrist", "head") if k in runs[0]]
        return [{"name": k, "ms": float(np.median([r[k] for r in runs]))} for k in keys]

    def reset(self) -> None:
        self.policy.reset()


def adapter(checkpoint: str, device: str = "cpu", threads: int | None = None, name: str | None = None) -> NativeAdapter:
    """The factory the server's command line calls: ``load_policy(checkpoint)`` on ``device``."""
    import os

    from stereopatch.checkpoint.store import load_policy

    if threads:
        import torch

        torch.set_num_threads(int(threads))
    return NativeAdapter(load_policy(checkpoint, device=None if device == "auto" else device),
                         name or os.path.basename(os.path.normpath(checkpoint)))
