"""The StereoPatch paths behind the policy contract: how :class:`~.adapter.StereoPatchDiagnosable`
computes on a :class:`stereopatch.model.policy.Policy` (explicit API, no hooks).

The paths call the Policy's public pieces: ``infer`` (batched, with ``noise``), ``to_tensors``,
``features``, ``perception_tokens(capture=...)``, ``wrist_tokens``, ``actions_from_tokens`` (the
differentiable tokens -> normalised actions map), ``sample_noise``.

Frame analysis (:func:`stereopatch_analyze`) does one forward pass with capture and one backward
pass: frozen features -> perception tokens + Trace -> head from the tokens with autograd on -> the
saliency backward. Its actions equal ``infer``'s; the Trace feeds the :class:`AttentionBundle`.
``saliency=False`` leaves the backward out (and autograd off): the same actions and attention, no
saliency, for a caller that shows none (the viewer's frame change when no saliency is on screen).

Observation history: for policies that condition on ``n_obs_steps > 1`` steps the diagnostics use a
*static* history (the analysed frame repeated), so results depend on one frame only; saliency is
taken with respect to the current (last) step's tokens, earlier steps held fixed.

Only lower modules are imported (attention, saliency, timing's generic helpers); the entry points
that take any policy are in :mod:`.engine`.
"""

from __future__ import annotations

import time
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Sequence

import numpy as np
import torch

from stereopatch.core.types import Observation, Trace

from .attention import AttentionBundle
from .saliency import Saliency, token_saliency
from .timing import LatencyBudget, StageTiming, budget, stereo_depth_stage
from .timing import time_ms as _time_ms

if TYPE_CHECKING:
    from stereopatch.model.policy import Policy


def _noise_np(policy: "Policy", n: int, seed: int, steps: int | None = None) -> np.ndarray | None:
    """Per-observation sampler noise with the observation axis first (``(n, ...)``), or None (ACT)."""
    nz = policy.sample_noise(n, seed=seed, steps=steps)
    if nz is None:
        return None
    nz = nz.detach().cpu().numpy()
    if nz.ndim == 4:  # (1 + steps, B, H, A) with ddim_eta > 0: observation axis first for slicing
        nz = np.moveaxis(nz, 1, 0)
    return nz


def _noise_for_policy(noise: np.ndarray | None) -> torch.Tensor | None:
    if noise is None:
        return None
    nz = torch.as_tensor(np.asarray(noise), dtype=torch.float32)
    return nz.movedim(0, 1) if nz.ndim == 4 else nz


def _history(policy: "Policy") -> list | None:
    return [] if policy.n_obs_steps > 1 else None  # [] = static history (frame repeated)


class PolicyPredictor:
    """``predict(observations, noise) -> (normalised (B, chunk, A), raw (B, chunk, A))`` with one
    batched ``policy.infer`` call, plus :meth:`swaps`, which :func:`swaps.swap_deltas` uses when present.

    ``swaps`` evaluates the three inputs of many pairs without redundant work: each distinct RGB
    image, depth map and wrist image goes through its frozen encoder (or the wrist encoder) once;
    the trainable perception runs once per distinct (RGB, depth) combination, with the fusion's
    single-modality work (the depth stream, the first block's RGB self-attention) once per distinct
    field (``perception_tokens_indexed``); the head then runs once on all rows
    (``actions_from_tokens``, the function ``infer`` runs). Policies whose frozen features mix RGB and depth (the raw
    RGB-D control) fall back to batched ``infer``.

    ``hold`` (a re-usable context manager, e.g. a shared compute lock) is entered around each
    policy call on its own (one ``infer`` batch, one micro-batch of a stage), never for a whole pass.
    """

    # rows per pass of the trainable perception in :meth:`swaps`: the fusion's attention and per-token
    # layers run fastest per row on working sets of a few dozen rows (measured on a 2-core CPU at one
    # thread: about 20% less time per row at 32 than at 96, whose activations fall out of the caches)
    fusion_batch = 32

    def __init__(self, policy: "Policy", steps: int | None = None, hold: AbstractContextManager | None = None):
        self.policy, self.steps = policy, steps
        self.hold = hold if hold is not None else nullcontext()

    def __call__(self, obs: list[Observation], noise: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        with self.hold:
            out = self.policy.infer(list(obs), noise=_noise_for_policy(noise), steps=self.steps,
                                    history=_history(self.policy))
        return np.asarray(out.actions_normalized), np.asarray(out.actions)

    @property
    def can_split_features(self) -> bool:
        return bool(self.policy.perception.splits_modalities)

    def swaps(self, rows: list[tuple[Observation, Observation, Observation]], noise: np.ndarray | None, *,
              max_batch: int = 96, parents: dict[int, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Predictions for rows ``(rgb_source, depth_source, base)``: the RGB image of the first, the
        depth of the second, wrist/state of the third; ``noise (len(rows), ...)`` per row. No policy
        call sees more than ``max_batch`` images, combinations or rows at once (memory stays bounded
        however many rows come in).

        ``parents`` maps ``id(image)`` of an edited RGB image or depth map to the array it was edited
        from (the counterfactual probes); when that parent is among the rows' images too, the edited
        image goes through ``encoder.encode_edited`` from the parent's features (patch-local encoders
        re-encode only the cells the edit reaches; the same features up to float rounding)."""
        pol = self.policy
        if max_batch < 1:
            raise ValueError(f"max_batch must be at least 1, got {max_batch}")
        if not self.can_split_features:
            obs = [b.replace(rgb=r.rgb, rgb_right=r.rgb_right, depth=d.depth) for r, d, b in rows]
            parts = [self(obs[s:s + max_batch], None if noise is None else noise[s:s + max_batch])
                     for s in range(0, len(obs), max_batch)]
            return np.concatenate([n for n, _ in parts]), np.concatenate([r for _, r in parts])
        P = pol.perception
        dev = pol.device
        T_o = pol.n_obs_steps

        def held(fn, *args):
            with self.hold:
                return fn(*args)

        def batched(items: list, fn, n: int = max_batch) -> torch.Tensor:  # fn(chunk) -> tensor, concatenated
            return torch.cat([held(fn, items[s:s + n]) for s in range(0, len(items), n)])

        canon: dict[int, np.ndarray] = {}

        def canonical(a: np.ndarray) -> np.ndarray:
            """An edited image identical to the image it was edited from (the edit wrote the values the
            pixels already held, e.g. the table depth into table cells) is that image."""
            key = id(a)
            if key not in canon:
                canon[key] = a  # (a guard against a cycle of parents)
                p = parents.get(key) if parents else None
                if p is not None and p is not a and _same_bits(a, p):
                    canon[key] = canonical(p)
            return canon[key]

        rgb_u, rgb_i = _unique_arrays([canonical(r.rgb) for r, _, _ in rows])
        dep_u, dep_i = _unique_arrays([canonical(d.depth) for _, d, _ in rows])
        wr_u, wr_i = _unique_arrays([b.wrist for _, _, b in rows])
        # distinct (RGB, depth) combinations: perception tokens depend on nothing else
        combo: dict[tuple[int, int], int] = {}
        row_combo = np.asarray([combo.setdefault((int(i), int(j)), len(combo)) for i, j in zip(rgb_i, dep_i)])
        c_rgb = np.asarray([i for i, _ in combo], dtype=np.int64)
        c_dep = np.asarray([j for _, j in combo], dtype=np.int64)
        P.check_images(torch.from_numpy(rgb_u[0][None]), torch.from_numpy(np.asarray(dep_u[0], np.float32)[None]))
        for what, arrs in (("RGB", rgb_u), ("depth", dep_u), ("wrist", wr_u)):
            if any(a.shape != arrs[0].shape for a in arrs):
                raise ValueError(f"swap rows hold {what} images of different sizes: "
                                 f"{sorted({tuple(a.shape) for a in arrs})}")
        state = torch.from_numpy(np.stack([np.asarray(b.state, np.float32) for _, _, b in rows])).to(dev)  # (B, S)
        with torch.inference_mode():
            feats: dict[str, torch.Tensor] = {}  # frozen features of each distinct image, (U, N_p, C_f)
            if P.rgb_encoder is not None:
                feats["rgb"] = self._encode(P.rgb_encoder, rgb_u, parents, max_batch,
                                            lambda c: torch.from_numpy(np.stack(c)).to(dev))
            if P.depth_encoder is not None:
                feats["depth"] = self._encode(P.depth_encoder, dep_u, parents, max_batch, lambda c: torch.from_numpy(
                    np.stack([np.asarray(d, np.float32) for d in c])).to(dev))

            def wrist_chunk(c: list[np.ndarray]) -> torch.Tensor:
                w = torch.from_numpy(np.stack(c)).to(dev)  # (n, h, w, 3) uint8
                if T_o > 1:  # static history: the frame repeated on the step axis
                    w = w[:, None].expand(w.shape[0], T_o, *w.shape[1:])
                return pol.wrist_tokens(w)

            W = batched(wr_u, wrist_chunk)[torch.as_tensor(wr_i, device=dev)]  # (B, [T_o,] N_w, D)

            def combo_chunk(cs: list[int]) -> torch.Tensor:
                # the chunk's own distinct fields: single-modality fusion work runs once per field
                ur, ir = np.unique(c_rgb[cs], return_inverse=True)
                ud, id_ = np.unique(c_dep[cs], return_inverse=True)
                f = {}
                if "rgb" in feats:
                    f["rgb"] = feats["rgb"][torch.as_tensor(ur, device=dev)]
                if "depth" in feats:
                    f["depth"] = feats["depth"][torch.as_tensor(ud, device=dev)]
                return pol.perception_tokens_indexed(f, ir, id_)

            # rows with the same tokens, wrist view, state and noise have the same actions: the head
            # runs once for each distinct one
            head_of: dict[tuple, int] = {}
            head_i = np.asarray([head_of.setdefault(
                (int(row_combo[r]), int(wr_i[r]), np.asarray(rows[r][2].state, np.float32).tobytes(),
                 None if noise is None else np.asarray(noise[r]).tobytes()), len(head_of)) for r in range(len(rows))])
            rep = np.zeros(len(head_of), np.int64)
            rep[head_i[::-1]] = np.arange(len(rows))[::-1]  # the first row of each
            rep_t = torch.as_tensor(rep, device=dev)
            T = batched(list(range(len(combo))), combo_chunk, max(1, min(max_batch, self.fusion_batch)))[
                torch.as_tensor(row_combo[rep], device=dev)]  # (R, N, C)
            W, state = W[rep_t], state[rep_t]
            noise_u = None if noise is None else np.asarray(noise)[rep]
            if T_o > 1:  # static history: the step's tokens repeated (perception runs per step)
                T = T[:, None].expand(T.shape[0], T_o, *T.shape[1:])
                state = state[:, None].expand(state.shape[0], T_o, state.shape[-1])
            parts = []
            for s in range(0, len(rep), max_batch):
                nz_s = _noise_for_policy(None if noise_u is None else noise_u[s:s + max_batch])  # rows first
                A_n = held(lambda: pol.actions_from_tokens(T[s:s + max_batch], W[s:s + max_batch],
                                                           state[s:s + max_batch], noise=nz_s, steps=self.steps))
                parts.append((A_n, pol.unnormalize_actions(A_n)))
            back = torch.as_tensor(head_i, device=dev)
            A_n = torch.cat([p[0] for p in parts])[back]
            A = torch.cat([p[1] for p in parts])[back]
        return A_n.float().cpu().numpy(), A.float().cpu().numpy()

    def _encode(self, enc: Any, images: list[np.ndarray], parents: dict[int, np.ndarray] | None, max_batch: int,
                stack) -> torch.Tensor:
        """Frozen features ``(U, N_p, C)`` of the distinct ``images``: those without a parent among
        them through ``enc`` (its memo included), then, generation by generation, each edited image from
        its parent's features (``enc.encode_edited``)."""
        n = len(images)
        pos = {id(a): i for i, a in enumerate(images)}
        par = np.full(n, -1, np.int64)
        for i, a in enumerate(images):
            p = None if not parents else parents.get(id(a))
            if p is not None and id(p) in pos and pos[id(p)] != i:
                par[i] = pos[id(p)]
        done = np.zeros(n, bool)
        out: list[torch.Tensor | None] = [None] * n

        def put(ix: np.ndarray, t: torch.Tensor) -> None:
            for k, i in enumerate(ix):
                out[i] = t[k]
            done[ix] = True

        while not done.all():
            roots = np.flatnonzero(~done & (par < 0))
            if roots.size:
                for s in range(0, roots.size, max_batch):
                    ix = roots[s:s + max_batch]
                    with self.hold:
                        put(ix, enc(stack([images[i] for i in ix])))
                continue
            ready = np.flatnonzero(~done & (par >= 0) & done[np.maximum(par, 0)])
            if not ready.size:  # a cycle of parents: encode one of them whole
                par[np.flatnonzero(~done)[0]] = -1
                continue
            for s in range(0, ready.size, max_batch):
                ix = ready[s:s + max_batch]
                up, inv = np.unique(par[ix], return_inverse=True)
                with self.hold:
                    put(ix, enc.encode_edited(stack([images[i] for i in ix]), stack([images[j] for j in up]),
                                              torch.stack([out[j] for j in up]), inv))
        return torch.stack(out)


def _unique_arrays(arrays: list[np.ndarray]) -> tuple[list[np.ndarray], np.ndarray]:
    """The distinct arrays (by identity, in first-seen order) and each input's index among them."""
    index: dict[int, int] = {}
    uniq: list[np.ndarray] = []
    idx = []
    for a in arrays:
        j = index.get(id(a))
        if j is None:
            j = index[id(a)] = len(uniq)
            uniq.append(a)
        idx.append(j)
    return uniq, np.asarray(idx, dtype=np.int64)


def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two images hold the same values bit for bit (a NaN equals a copy of itself)."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    if a.dtype.kind == "f":
        a, b = a.view(np.dtype(f"i{a.dtype.itemsize}")), b.view(np.dtype(f"i{b.dtype.itemsize}"))
    return bool(np.array_equal(a, b))


@dataclass
class FrameTokens:
    """One frame's tensors on the policy's device (batch 1 unless stated).

    feats   frozen features ``{name: (B, [T_o,] N_p, C_f)}``; T_sp ``(B, N_out, C)`` and wrist
    ``(B, N_w, D)`` of the current step; T_past / W_past the earlier steps' tokens or None; state
    ``(B, [T_o,] S)`` robot units.
    """

    feats: dict[str, torch.Tensor]
    T_sp: torch.Tensor
    wrist: torch.Tensor
    state: torch.Tensor
    trace: Trace | None
    T_past: torch.Tensor | None = None
    W_past: torch.Tensor | None = None
    timing: dict[str, float] = field(default_factory=dict)
    queries: dict[str, Any] | None = None  # with ``rows``: what attention_rows.RowAttention is built from


def frame_tokens(policy: "Policy", obs: Observation | Sequence[Observation], capture: bool = True, *,
                 rows: bool = False) -> FrameTokens:
    """Frozen features, perception tokens (+ Trace when ``capture``) and wrist tokens of a frame.

    ``rows`` (with ``capture``): the fused attention of plain inference, keeping each block's queries
    and keys in ``queries`` instead of a Trace of weights (:mod:`.attention_rows`; the capture path
    for a perception it does not cover)."""
    from .attention_rows import tokens_with_queries

    timing: dict[str, float] = {}
    t0 = time.perf_counter()
    t, _ = policy.to_tensors(obs)
    feats = policy.features(t["rgb"], t["depth"], timing=timing)
    one_step = feats
    T_o = policy.n_obs_steps
    wrist_img, state = t["wrist"], t["state"]
    if T_o > 1:  # static history: the frame repeated on the step axis
        feats = {k: v[:, None].expand(v.shape[0], T_o, *v.shape[1:]).contiguous() for k, v in feats.items()}
        wrist_img = wrist_img[:, None].expand(wrist_img.shape[0], T_o, *wrist_img.shape[1:]).contiguous()
        state = state[:, None].expand(state.shape[0], T_o, state.shape[-1]).contiguous()
    t1 = time.perf_counter()
    queries = None
    with torch.no_grad():
        got = tokens_with_queries(policy, one_step) if capture and rows else None
        if got is not None:  # one step's tokens: the static history's steps are the same frame
            T, queries = got
            trace = None
            if T_o > 1:
                T = T[:, None].expand(T.shape[0], T_o, *T.shape[1:])
        else:
            T, trace = policy.perception_tokens(feats, capture=capture)
        W = policy.wrist_tokens(wrist_img)
    t2 = time.perf_counter()
    timing["tokens"] = (t2 - t1) * 1e3
    timing["features"] = (t1 - t0) * 1e3
    if T_o > 1:
        return FrameTokens(feats=feats, T_sp=T[:, -1], wrist=W[:, -1], state=state, trace=trace,
                           T_past=T[:, :-1], W_past=W[:, :-1], timing=timing, queries=queries)
    return FrameTokens(feats=feats, T_sp=T, wrist=W, state=state, trace=trace, timing=timing, queries=queries)


def token_action_fn(policy: "Policy", ft: FrameTokens, noise: torch.Tensor | None = None, steps: int | None = None,
                    units: str = "normalized"):
    """``fn(T_sp, wrist) -> A_hat (B, chunk, A)``: the policy head as a differentiable function of the
    current step's tokens (normalised units, or robot units with ``units="raw"``)."""
    if units not in ("normalized", "raw"):
        raise ValueError(f"units must be 'normalized' or 'raw', got {units!r}")

    def fn(u: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        if ft.T_past is not None:
            u = torch.cat([ft.T_past.to(u.dtype), u[:, None]], 1)
            w = torch.cat([ft.W_past.to(w.dtype), w[:, None]], 1)
        A = policy.actions_from_tokens(u, w, ft.state, noise=noise, steps=steps)
        return policy.unnormalize_actions(A) if units == "raw" else A

    return fn


def _image_hw(obs: Observation | Sequence[Observation]) -> tuple[int, int]:
    o = obs if isinstance(obs, Observation) else obs[0]
    return int(o.rgb.shape[0]), int(o.rgb.shape[1])


def stereopatch_saliency(policy: "Policy", obs: Observation, *, noise: Any = None, seed: int = 0,
                         steps: int | None = None, units: str = "normalized",
                         ft: FrameTokens | None = None) -> tuple[Saliency, np.ndarray]:
    """:func:`frame_saliency` of a StereoPatch Policy (the saliency of the perception and wrist tokens)."""
    ft = ft or frame_tokens(policy, obs, capture=False)
    nz = _resolve_noise(policy, noise, seed, steps)
    fn = token_action_fn(policy, ft, nz, steps, units)
    s_T, s_w, obj, A = token_saliency(fn, ft.T_sp, ft.wrist)
    grid = tuple(policy.perception.grid)
    G = s_T.shape[1] // (grid[0] * grid[1])
    sal = Saliency(perception=s_T[0].reshape(G, *grid), wrist=s_w[0], grid=grid, image_hw=_image_hw(obs),
                   objective=float(obj[0]), units=units)
    return sal, A[0]


def _resolve_noise(policy: "Policy", noise: Any, seed: int, steps: int | None) -> torch.Tensor | None:
    if policy.head_kind == "act":
        return None
    if noise is None:
        return policy.sample_noise(1, seed=seed, steps=steps)
    nz = noise.float() if isinstance(noise, torch.Tensor) else torch.as_tensor(np.asarray(noise), dtype=torch.float32)
    if nz.ndim == 2:  # (H, A) for one observation
        nz = nz[None]
    return nz.to(policy.device)


@dataclass
class FrameAnalysis:
    """Everything one frame's panel needs, from one forward (with capture) and one backward pass.

    actions_normalized (chunk, A), actions (chunk, A) robot units; attention None for policies
    without cross-attention (control variants); saliency of T_sp and wrist tokens, None when the
    analysis was asked for without it (``analyze_frame(..., saliency=False)``: no backward pass).
    """

    actions_normalized: np.ndarray
    actions: np.ndarray
    attention: AttentionBundle | None
    saliency: Saliency | None
    trace: Trace | None
    timing: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"actions": self.actions.tolist(), "actions_normalized": self.actions_normalized.tolist(),
                "attention": None if self.attention is None else self.attention.to_dict(),
                "saliency": None if self.saliency is None else self.saliency.to_dict(include_maps=False),
                "timing_ms": {k: round(v, 3) for k, v in self.timing.items()}}


def stereopatch_analyze(policy: "Policy", obs: Observation, *, noise: Any = None, seed: int = 0,
                        steps: int | None = None, units: str = "normalized", with_points: bool = True,
                        saliency: bool = True, rows: bool = True) -> FrameAnalysis:
    """:func:`analyze_frame` of a StereoPatch Policy: one forward with capture, one backward.

    ``rows`` (the default): the attention is a :class:`~.attention_rows.RowAttention` (the fused
    forward keeps the queries and keys; weights computed when read; ``trace`` is None); False: the
    capture path's Trace and the weights it kept (equal up to float rounding). Without ``saliency``
    the head runs in the policy's ``head_precision`` (``Policy.set_head_precision``: bfloat16 is an
    option; the fusion and its attention stay float32); the saliency's backward is float32 always."""
    from stereopatch.core.device import autocast

    from .attention_rows import RowAttention

    t0 = time.perf_counter()
    ft = frame_tokens(policy, obs, capture=True, rows=rows)
    if saliency:
        sal, A_units = stereopatch_saliency(policy, obs, noise=noise, seed=seed, steps=steps, units=units, ft=ft)
    else:
        sal = None
        prec = getattr(policy, "head_precision", "float32")
        dtype = None if prec == "float32" else getattr(torch, prec)
        with torch.no_grad(), autocast(policy.device, dtype):
            fn = token_action_fn(policy, ft, _resolve_noise(policy, noise, seed, steps), steps, units)
            lift = (lambda x: x if x.dtype == torch.float64 else x.float())  # as token_saliency does
            A_units = fn(lift(ft.T_sp), lift(ft.wrist))[0].detach().float().cpu().numpy()
    t1 = time.perf_counter()
    with torch.no_grad():
        A = torch.as_tensor(A_units)[None].to(policy.device)
        if units == "raw":
            A_raw = A
            A_n = policy.normalizer.normalize_action(A)
        else:
            A_n, A_raw = A, policy.unnormalize_actions(A)
    trace = ft.trace
    if trace is not None:
        trace.wrist = ft.wrist.detach()
    att = None
    where = {"depth": obs.depth if with_points else None, "camera": obs.camera if with_points else None}
    if ft.queries is not None:
        att = RowAttention(**ft.queries, **where)
    elif trace is not None and trace.alpha:
        att = AttentionBundle.from_trace(trace, **where)
    t2 = time.perf_counter()
    timing = {**ft.timing, ("forward_backward" if saliency else "forward"): (t1 - t0) * 1e3,
              "bundle": (t2 - t1) * 1e3, "total": (t2 - t0) * 1e3}
    return FrameAnalysis(actions_normalized=A_n[0].float().cpu().numpy(), actions=A_raw[0].float().cpu().numpy(),
                         attention=att, saliency=sal, trace=trace, timing=timing)


def stereopatch_profile(policy: Any, obs: Any, *, reps: int = 30, warmup: int = 5, control_hz: float = 30.0,
                        dp_steps: Sequence[int] | None = None, stereo: bool = True,
                        stereo_baseline: float | None = None, end_to_end: bool = True,
                        hold: AbstractContextManager | None = None) -> list[LatencyBudget]:
    """Warm batch-1 latency of every stage of a StereoPatch ``policy`` on observation ``obs`` and the budgets.

    Stages are timed in isolation under ``torch.inference_mode`` through the Policy's public pieces:
    ``stereo_depth`` (when ``stereo`` and the frame has a right image), ``rgb_encoder`` /
    ``depth_encoder`` (or ``raw_patches`` for the raw RGB-D control), ``fusion``
    (``perception_tokens``), ``wrist`` (``wrist_tokens``) and ``head`` (``actions_from_tokens``).
    ACT gives one budget; DP one per DDIM step count in ``dp_steps`` (None in it: the configured
    count; default: the configured count and 4, 8, 16), each with ``head_per_step_ms`` in its extras. With ``end_to_end`` each budget's
    extras also hold the measured ``policy.infer`` p50/p95 (the serial sum is an estimate of it).
    ``hold`` (e.g. a shared compute lock) is taken around each single call, never for the whole
    profile (see :func:`.timing.time_ms`).
    For ``n_obs_steps > 1`` the fusion, wrist and head stages run on all steps (as ``infer`` does;
    earlier steps' frozen features are cached, so the encoders run on one frame).
    """
    t, _ = policy.to_tensors(obs)
    rgb, depth = t["rgb"], t["depth"]
    P = policy.perception
    sync = torch.cuda.synchronize if policy.device.type == "cuda" else None
    gate = hold if hold is not None else nullcontext()

    def time_ms(fn: Callable[[], Any], reps: int, warmup: int) -> list[float]:  # GPU work is asynchronous
        return _time_ms(fn, reps, warmup, sync, hold)

    samples: dict[str, list[float]] = {}
    sources: dict[str, str] = {}
    if stereo:
        st = stereo_depth_stage(obs, stereo_baseline)
        if st is not None:
            fn, sources["stereo_depth"] = st
            samples["stereo_depth"] = _time_ms(fn, reps, warmup, hold=hold)
    with gate:
        ft = frame_tokens(policy, obs, capture=False)
    T_o = policy.n_obs_steps
    wrist_img = t["wrist"]
    if T_o > 1:
        wrist_img = wrist_img[:, None].expand(1, T_o, *wrist_img.shape[1:]).contiguous()
    T_full = ft.T_sp if ft.T_past is None else torch.cat([ft.T_past, ft.T_sp[:, None]], 1)
    W_full = ft.wrist if ft.W_past is None else torch.cat([ft.W_past, ft.wrist[:, None]], 1)
    with torch.inference_mode():
        if P.rgb_encoder is not None:
            samples["rgb_encoder"] = time_ms(lambda: P.rgb_encoder(rgb), reps, warmup)
            sources["rgb_encoder"] = type(P.rgb_encoder).__name__
        if P.depth_encoder is not None:
            samples["depth_encoder"] = time_ms(lambda: P.depth_encoder(depth), reps, warmup)
            sources["depth_encoder"] = type(P.depth_encoder).__name__
        if getattr(P, "raw", None) is not None:
            samples["raw_patches"] = time_ms(lambda: P.raw(rgb, depth), reps, warmup)
        samples["fusion"] = time_ms(lambda: policy.perception_tokens(ft.feats), reps, warmup)
        sources["fusion"] = f"perception variant {P.variant}"
        samples["wrist"] = time_ms(lambda: policy.wrist_tokens(wrist_img), reps, warmup)
        sources["wrist"] = type(policy.wrist).__name__
        if policy.head_kind == "act":
            configs: list[int | None] = [None]
        else:
            default = int(policy.cfg.dp.inference_steps)
            configs = list(dict.fromkeys(default if n is None else int(n) for n in (dp_steps or [default, 4, 8, 16])))
        out = []
        for steps in configs:
            noise = policy.sample_noise(1, seed=0, steps=steps)
            head = time_ms(lambda: policy.actions_from_tokens(T_full, W_full, ft.state, noise=noise, steps=steps),
                           reps, warmup)
            label = "act" if steps is None else f"dp-ddim{steps}"
            b = budget(label, {**samples, "head": head}, control_hz,
                       {**sources, "head": label.upper() if steps is None else f"DP, {steps} DDIM steps"})
            if steps is not None:
                b.extras["ddim_steps"] = int(steps)
                b.extras["head_per_step_ms"] = round(b.stages[-1].p50_ms / steps, 4)
            if end_to_end:
                nz = None if noise is None else noise[0]
                hist = [] if T_o > 1 else None
                e2e = StageTiming.from_samples(
                    "infer", time_ms(lambda: policy.infer(obs, noise=nz, steps=steps, history=hist), reps, warmup))
                b.extras["infer_p50_ms"] = round(e2e.p50_ms, 4)
                b.extras["infer_p95_ms"] = round(e2e.p95_ms, 4)
            b.extras["reps"] = int(reps)
            b.extras["threads"] = int(torch.get_num_threads())
            out.append(b)
    return out
