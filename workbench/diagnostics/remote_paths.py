"""The policy contract of a policy behind a policy server (docs/diagnostics.md, "The policy contract";
docs/policies.md, "Using a remote policy").

:class:`RemoteDiagnosable` gives a :class:`stereopatch.remote.client.RemotePolicy` the
:class:`~.contract.DiagnosablePolicy` protocol: the observation spec, capabilities and token layout
are what the server declared at hello; batched inference goes through ``infer`` requests (split by
the server's ``max_batch``); a frame's analysis is one ``capture`` request (attention per layer and
head, with its token layout) and, when saliency is asked for, one ``saliency`` request; the latency
profile is the server's per-stage ``profile``. A capability the server does not offer is a one-line
:class:`MissingCapability`; a server that goes away mid-call is one :class:`RemoteError`
(``connection_lost``) and the next call reconnects.

Captured attention becomes an :class:`AttentionBundle` where it has the bundle's shape (``cross``
layers whose queries and keys are both the scene camera's grid cells: a served StereoPatch fusion);
other layouts (an ACT decoder's action queries over its memory) are kept as they came in
:attr:`RemoteFrameAnalysis.layers` with :attr:`RemoteFrameAnalysis.layout`, and ``attention`` is None.
"""

from __future__ import annotations

import time
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from .attention import AttentionBundle
from .contract import (BatchedPredictor, CameraSpec, Capability, MissingCapability, ObservationSpec, TokenLayout,
                       TokenSlot)
from .saliency import Saliency
from .stereopatch_paths import FrameAnalysis
from .timing import LatencyBudget, budget

__all__ = ["RemoteDiagnosable", "RemoteFrameAnalysis", "is_remote_policy", "layout_from_wire"]

# server capability -> the diagnostics' capabilities it gives
_CAPS = {"attention": (Capability.ATTENTION,), "saliency": (Capability.SALIENCY,),
         "depth_input": (Capability.DEPTH_INPUT, Capability.SWAPS_DEPTH), "profile": (Capability.LATENCY,)}


def is_remote_policy(policy: Any) -> bool:
    from stereopatch.remote.client import RemotePolicy

    return isinstance(policy, RemotePolicy)


def layout_from_wire(d: Mapping[str, Any] | None) -> TokenLayout | None:
    """A protocol token layout map as a :class:`TokenLayout` (None for None)."""
    if d is None:
        return None
    slots = tuple(TokenSlot(s["kind"], s.get("camera"), None if s.get("cell") is None else tuple(s["cell"]),
                            s.get("stream"), int(s.get("step") or 0)) for s in d["slots"])
    grids = {(g["camera"], g.get("stream")): tuple(g["grid"]) for g in d.get("grids") or []}
    return TokenLayout(slots, grids)


def _memory_alpha(layers: list[dict[str, Any]], layout: TokenLayout, scene: str, n: int) -> np.ndarray | None:
    """A memory-wide self-attention (an ACT encoder: latent, state, every camera's grid) as the
    bundle's RGB-patch -> depth-cell maps: per ``self`` layer, the rows of the scene camera's image
    cells and the columns of its depth-stream cells (its image cells when no depth is in the
    memory), row-major, each row renormalised over those cells (the softmax's own ratios: where
    among them the patch looks; the share they get is in the raw layers). None when the layout has
    no such grid of ``n`` cells."""
    def grid_of(stream: str | None) -> list[int]:
        idx = [(s.cell, i) for i, s in enumerate(layout.slots)
               if s.kind == "camera_cell" and s.camera == scene and s.stream == stream]
        return [i for _, i in sorted(idx)]

    q = grid_of(None)
    k = grid_of("depth") or q
    selfs = [np.asarray(la["weights"], np.float32) for la in layers
             if la["kind"] == "self" and la["weights"].shape[1:] == (len(layout), len(layout))]
    if len(q) != n or len(k) != n or not selfs:
        return None
    alpha = np.stack([w[:, q][:, :, k] for w in selfs]).astype(np.float64)  # (L, heads, N_p, N_p)
    total = alpha.sum(-1, keepdims=True)
    return np.divide(alpha, total, out=np.zeros_like(alpha), where=total > 0).astype(np.float32)


@dataclass
class RemoteFrameAnalysis(FrameAnalysis):
    """A :class:`FrameAnalysis` with the captured layers as the server sent them: ``layers``
    ``[{"name", "kind", "weights" (heads, Q, K)}]`` over ``layout`` (None without a capture)."""

    layers: list[dict[str, Any]] = field(default_factory=list)
    layout: TokenLayout | None = None


class RemoteDiagnosable:
    """The contract of a :class:`~stereopatch.remote.client.RemotePolicy` (see the module docstring)."""

    def __init__(self, remote: Any, name: str | None = None):
        self.remote = remote
        self.name = name or remote.name

    # -- description ---------------------------------------------------------------------------
    @property
    def _spec(self) -> dict[str, Any]:
        return self.remote.spec

    def _scene(self) -> str | None:
        keys = self.remote.camera_keys()
        return next((c for c, k in keys.items() if k == "rgb"), None)

    def observation_spec(self) -> ObservationSpec:
        s = self._spec
        cams = tuple(CameraSpec(c["name"], tuple(c["image_shape"]), bool(c.get("has_depth")),
                                None if c.get("intrinsics") is None else np.asarray(c["intrinsics"], np.float64))
                     for c in s["cameras"])
        return ObservationSpec(cameras=cams, state_dim=int(s["state_dim"]), action_dim=int(s["action_dim"]),
                               state_units=str(s.get("state_units") or "robot units"),
                               action_units=str(s.get("action_units") or "robot units"),
                               grid=None if s.get("grid") is None else tuple(s["grid"]))

    def capabilities(self) -> frozenset[Capability]:
        caps = {Capability.BATCHED, Capability.SWAPS_RGB}  # lists of observations always travel; images swap
        for c in self.remote.capabilities:
            caps.update(_CAPS.get(c, ()))
        if self._spec.get("grid") is not None:
            caps.add(Capability.SUPPORT)
        return frozenset(caps)

    def lacks(self, capability: Capability) -> str:
        offered = ", ".join(sorted(self.remote.capabilities)) or "infer only"
        return f"its policy server ({self.remote.url}) does not offer it (it offers: {offered})"

    def token_layout(self) -> TokenLayout:
        lay = layout_from_wire(self.remote.token_layout)
        if lay is None:
            raise MissingCapability(f"policy {self.name!r} lacks a token layout: its policy server declares none")
        return lay

    def attention_layout(self) -> TokenLayout:
        return self.token_layout()

    # -- computation -----------------------------------------------------------------------------
    def _normalized(self, A: np.ndarray, An: np.ndarray | None) -> np.ndarray:
        """Normalised actions: the server's, else from its declared statistics, else robot units."""
        if An is not None:
            return np.asarray(An, np.float32)
        norm = self._spec.get("normalization") or {}
        st = norm.get("action") if isinstance(norm, dict) else None
        if isinstance(st, dict):
            if norm.get("mode") == "minmax" and "min" in st and "max" in st:
                lo, hi = np.asarray(st["min"], np.float64), np.asarray(st["max"], np.float64)
                return ((A - lo) / np.maximum(hi - lo, 1e-8) * 2 - 1).astype(np.float32)
            if "mean" in st and "std" in st:
                return ((A - np.asarray(st["mean"])) / np.maximum(np.asarray(st["std"]), 1e-8)).astype(np.float32)
        return np.asarray(A, np.float32)

    def _seed(self, noise: Any, seed: int | None) -> int | None:
        if "seeded" not in self.remote.capabilities:
            return None
        if noise is not None:
            a = np.asarray(noise).reshape(-1)
            if a.size and a.dtype.kind in "iu":
                return int(a[0])
        return None if seed is None else int(seed)

    def predictor(self, steps: int | None = None, hold: AbstractContextManager | None = None):
        def infer(obs: list, noise: Any) -> tuple[np.ndarray, np.ndarray]:
            A, An, _ = self.remote.infer_batch(obs, self._seed(noise, None))
            return self._normalized(A, An), A

        return BatchedPredictor(infer, hold)

    def sample_noise(self, n: int, seed: int, steps: int | None = None) -> np.ndarray | None:
        if "seeded" not in self.remote.capabilities:
            return None
        return np.full((int(n),), int(seed), np.int64)  # a seed per observation: the server draws the noise

    def _bundle(self, layers: list[dict[str, Any]], layout: TokenLayout, obs: Any, with_points: bool
                ) -> AttentionBundle | None:
        grid = self._spec.get("grid")
        scene = self._scene()
        if grid is None or scene is None:
            return None
        n = int(grid[0]) * int(grid[1])
        cells = [i for i, s in enumerate(layout.slots) if s.kind == "camera_cell" and s.camera == scene]
        cross = [la for la in layers if la["kind"] == "cross" and la["weights"].shape[1:] == (n, n)]
        if len(cells) != n or len(layout) != n or not cross:
            alpha = _memory_alpha(layers, layout, scene, n)
            if alpha is None:
                return None
        else:
            alpha = np.stack([np.asarray(la["weights"], np.float32) for la in cross])  # (L, heads, N_p, N_p)
        L = alpha.shape[0]
        ok = with_points and getattr(obs, "camera", None) is not None
        return AttentionBundle(alpha=alpha, b_row=np.zeros((L, 2 * int(grid[0]) - 1), np.float32),
                               b_col=np.zeros((L, 2 * int(grid[1]) - 1), np.float32), grid=(int(grid[0]), int(grid[1])),
                               depth=obs.depth if ok else None, camera=obs.camera if ok else None)

    def _saliency_of(self, reply: Mapping[str, Any], obs: Any, units: str) -> Saliency:
        """The server's input gradients as a :class:`Saliency`: per cell of the scene camera's grid the
        squared gradient (image and depth) summed over its pixels; the wrist camera's total as its one
        token; the per-pixel maps in ``extras``."""
        grid = tuple(self._spec.get("grid") or (1, 1))
        keys = self.remote.camera_keys()
        scene = self._scene()
        H, W = obs.rgb.shape[:2]
        energy = np.zeros((H, W), np.float64)
        if scene is not None and scene in reply["images"]:
            energy += (np.asarray(reply["images"][scene], np.float64) ** 2).sum(-1)
        if scene is not None and scene in reply["depth"]:
            energy += np.asarray(reply["depth"][scene], np.float64) ** 2
        hp, wp = H // grid[0], W // grid[1]
        cells = energy[:hp * grid[0], :wp * grid[1]].reshape(grid[0], hp, grid[1], wp).sum((1, 3))
        wrist = [float((np.asarray(g, np.float64) ** 2).sum()) for c, g in reply["images"].items() if keys.get(c) == "wrist"]
        return Saliency(perception=cells[None], wrist=np.asarray(wrist or [0.0]), grid=grid, image_hw=(H, W),
                        objective=float(reply.get("objective", 0.0)), units=units,
                        extras={"images": dict(reply["images"]), "depth": dict(reply["depth"]),
                                "state": reply.get("state"), "source": "policy server input gradients"})

    def analyze(self, obs, *, noise=None, seed=0, steps=None, units="normalized", with_points=True, saliency=True):
        t0 = time.perf_counter()
        s = self._seed(noise, seed)
        layers: list[dict[str, Any]] = []
        layout = att = None
        if "attention" in self.remote.capabilities:
            r = self.remote.capture(obs, s)
            layers, layout = list(r["layers"]), layout_from_wire(r["token_layout"])
            att = self._bundle(layers, layout, obs, with_points)
            A, An = r["actions"][0], r.get("actions_normalized")
            An = None if An is None else An[0]
        else:
            A_b, An_b, _ = self.remote.infer_batch([obs], s)
            A, An = A_b[0], None if An_b is None else An_b[0]
        t1 = time.perf_counter()
        sal = None
        if saliency:
            sal, _ = self.saliency(obs, noise=noise, seed=seed, steps=steps, units=units)
        t2 = time.perf_counter()
        A_n = self._normalized(A, An)
        timing = {"forward": (t1 - t0) * 1e3, "saliency": (t2 - t1) * 1e3, "total": (t2 - t0) * 1e3}
        return RemoteFrameAnalysis(actions_normalized=A_n, actions=np.asarray(A, np.float32), attention=att,
                                   saliency=sal, trace=None, timing=timing, layers=layers, layout=layout)

    def saliency(self, obs, *, noise=None, seed=0, steps=None, units="normalized"):
        if "saliency" not in self.remote.capabilities:
            raise MissingCapability(f"policy {self.name!r} lacks {Capability.SALIENCY.value}: "
                                    f"{self.lacks(Capability.SALIENCY)}")
        r = self.remote.saliency_maps(obs, self._seed(noise, seed), units)
        A, An = r["actions"][0], r.get("actions_normalized")
        A_units = A if units == "raw" else self._normalized(A, None if An is None else An[0])
        return self._saliency_of(r, obs, units), np.asarray(A_units, np.float32)

    def profile(self, obs, *, reps: int = 30, warmup: int = 5, control_hz: float = 30.0,
                hold: AbstractContextManager | None = None, **_: Any) -> list[LatencyBudget]:
        """The server's per-stage medians (``reps`` repeats, at most 100) plus the measured round trip
        of one ``infer`` request from here (``round_trip``), against ``control_hz``."""
        gate = hold if hold is not None else nullcontext()
        with gate:
            r = self.remote.profile_stages(obs, max(1, min(int(reps), 100)))
        rtt = []
        for i in range(max(1, min(int(reps), 30)) + max(0, int(warmup))):
            with gate:
                t = time.perf_counter()
                self.remote.infer_batch([obs], None)
                if i >= warmup:
                    rtt.append((time.perf_counter() - t) * 1e3)
        samples = {s["name"]: [float(s["ms"])] for s in r["stages"]}
        b = budget(f"remote:{self.name}", samples, control_hz, {k: "policy server" for k in samples})
        rt = budget("round_trip", {"round_trip": rtt}, control_hz, {"round_trip": f"infer request to {self.remote.url}"})
        b.extras["round_trip_p50_ms"] = round(rt.stages[0].p50_ms, 4)
        b.extras["round_trip_p95_ms"] = round(rt.stages[0].p95_ms, 4)
        b.extras["server_total_ms"] = round(float(r.get("total_ms", 0.0)), 4)
        b.extras["reps"] = int(r.get("repeats", reps))
        return [b]
