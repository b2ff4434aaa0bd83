"""The Session's cached analyses: every diagnostic a panel, a route or an export asks of a loaded
policy, through the policy contract (``workbench.diagnostics.contract.DiagnosablePolicy``) only.

:class:`Analyses` is the half of :class:`~workbench.session.Session` that computes: frame analyses
(actions, attention and saliency; the forward pass alone for :meth:`Analyses.prediction`), the
saliency timeline, input swaps, the counterfactual probes, support and latency profiles, each
cached in the Session's byte-bounded caches with single-flight (two requests for the same uncached
value compute it once) and the compute lock held while a model runs. A policy that lacks a
capability a diagnostic needs answers one line, ``policy X lacks <capability>: <why>``
(``MissingCapability``, HTTP 422), before anything runs. The Session (``workbench/session.py``)
keeps what is loaded, the caches and the locks; every number comes from ``workbench.diagnostics``.
"""

from __future__ import annotations

import dataclasses
import time
from typing import TYPE_CHECKING, Any, Callable, Sequence

import numpy as np

from .episodes import NamedEpisode
from .errors import MissingCapability, SessionError

if TYPE_CHECKING:
    from workbench.diagnostics.contract import DiagnosablePolicy

ProgressFn = Callable[[str, float], None]  # (message, fraction in [0, 1])

__all__ = ["Analyses", "ProgressFn"]


class Analyses:
    """The cached analyses of a Session (module docstring). What they use of the Session: ``lock``,
    ``compute_lock``, ``jobs``, ``features``, the caches ``_analysis`` and ``_misc``, ``_cached``,
    ``report``, ``policy``, ``episode``, ``episode_ids``, ``frames``, ``observation``,
    ``check_frame``, ``check_vectors``, ``check_compatible`` and ``check_finite``."""

    def diagnosable(self, name: str) -> "DiagnosablePolicy":
        """Policy ``name`` (loaded on first use) through the policy contract."""
        from workbench.diagnostics.adapter import as_diagnosable

        return as_diagnosable(self.policy(name))

    def require(self, name: str, *capabilities: Any) -> "DiagnosablePolicy":
        """Policy ``name`` through the contract, after checking it offers ``capabilities``
        (``contract.Capability`` values): else the one-line ``MissingCapability`` (HTTP 422) under the
        name the Session knows it by."""
        d = self.diagnosable(name)
        have = d.capabilities()
        for cap in capabilities:
            if cap not in have:
                raise MissingCapability(f"policy {name!r} lacks {cap.value}: {d.lacks(cap)}")
        return d

    # -- frame analyses ------------------------------------------------------------------------

    def analysis(self, name: str, eid: str, t: int) -> Any:
        """:func:`workbench.diagnostics.engine.analyze_frame` of frame ``t`` under policy ``name``:
        actions, AttentionBundle (None for controls) and saliency (cached per frame)."""
        t = self.check_frame(eid, t)

        def compute() -> Any:
            a = self._analyze(name, eid, t, saliency=True)
            with self.lock:  # the full analysis holds everything the prediction did
                self._analysis.pop(("prediction", name, eid, t))
            return a

        return self._cached(self._analysis, ("analysis", name, eid, t), compute)

    def prediction(self, name: str, eid: str, t: int) -> Any:
        """Frame ``t``'s actions and attention without saliency: the cached :meth:`analysis` when there
        is one, else ``analyze_frame(..., saliency=False)`` (the same forward pass, no backward; its
        ``saliency`` is None), cached per frame as well. For callers that show no saliency."""
        t = self.check_frame(eid, t)
        full = self.cached_analysis(name, eid, t)
        if full is not None:
            return full
        return self._cached(self._analysis, ("prediction", name, eid, t),
                            lambda: self._analyze(name, eid, t, saliency=False))

    def _analyze(self, name: str, eid: str, t: int, *, saliency: bool) -> Any:
        """One frame's analysis, uncached: stored features first (no encoder runs), then the model."""
        from workbench.diagnostics.engine import analyze_frame

        obs = self.observation(eid, t)
        self.check_compatible(name, obs)
        pol, d = self.policy(name), self.diagnosable(name)
        t0 = time.perf_counter()
        self.features.prime(pol, self.episode(eid), [t], [obs])
        read_ms = (time.perf_counter() - t0) * 1e3
        with self.compute_lock:
            a = analyze_frame(d, obs, saliency=saliency)
        # the cached analysis keeps what the panels and routes read; the raw capture (a second copy
        # of every attention map, the token tensors) is dropped: no reader of the cache uses it.
        # timing: the model's parts (ms) and ``features_read``, the stored features' read before it
        return dataclasses.replace(a, trace=None, timing={**(a.timing or {}), "features_read": read_ms})

    def read_ahead(self, name: str, eid: str, t: int) -> bool:
        """Read what a frame analysis of frame ``t`` reads before its model runs, computing nothing: the
        observation (into the Session's cache) and, when policy ``name`` is loaded, its stored features
        (into the encoders' memo). False, reading nothing, for a frame outside the episode, a policy
        not loaded yet or a frame already analysed (the viewer reads the next frame while idle)."""
        ent = self.policy_entry(name)
        if ent.policy is None or not 0 <= int(t) < self.frames(eid) or self.cached_prediction(name, eid, t) is not None:
            return False
        obs = self.observation(eid, int(t))
        self.features.prime(ent.policy, self.episode(eid), [int(t)], [obs])
        return True

    def cached_analysis(self, name: str, eid: str, t: int) -> Any:
        """The cached analysis or None (never computes)."""
        with self.lock:
            return self._analysis.get(("analysis", name, eid, int(t)))

    def cached_prediction(self, name: str, eid: str, t: int) -> Any:
        """The cached analysis, else the cached :meth:`prediction`, else None (never computes)."""
        with self.lock:
            return (self._analysis.get(("analysis", name, eid, int(t)))
                    or self._analysis.get(("prediction", name, eid, int(t))))

    def saliency_timeline(self, name: str, eid: str, progress: ProgressFn | None = None) -> dict[str, np.ndarray]:
        """Per-frame saliency summaries over the whole episode: ``perception_total (T,)``,
        ``wrist_total (T,)``, ``wrist_fraction (T,)``, ``peak_row/peak_col (T,)`` (from the cached
        frame analyses, computing missing frames)."""
        def compute() -> dict[str, np.ndarray]:
            n = self.frames(eid)
            P, Wt, pr, pc = (np.zeros(n) for _ in range(4))
            for t in range(n):
                a = self.analysis(name, eid, t)
                s = a.saliency
                P[t], Wt[t] = float(s.perception.sum()), float(s.wrist.sum())
                r, c = np.unravel_index(int(np.argmax(s.map)), s.grid)
                pr[t], pc[t] = r, c
                msg = f"saliency timeline {name} / {eid}: frame {t + 1}/{n}"
                self.report(msg, (t + 1) / n)
                if progress is not None:
                    progress(msg, (t + 1) / n)
            tot = P + Wt
            frac = np.divide(Wt, tot, out=np.zeros_like(tot), where=tot > 0)
            return {"perception_total": P, "wrist_total": Wt, "wrist_fraction": frac, "peak_row": pr, "peak_col": pc}

        return self._cached(self._misc, ("timeline", name, eid), compute)

    def swap(self, name: str, base: tuple[str, int], donor: tuple[str, int], *, k: int = 10,
             units: str = "normalized", seed: int = 0) -> dict[str, Any]:
        """One input swap: ``result`` (:class:`~workbench.diagnostics.swaps.SwapResult`) and the three
        predicted chunks ``chunks = {"base", "depth_swapped", "rgb_swapped"}`` (robot units,
        ``(chunk, A)``) and their normalised versions, with one shared sampler noise."""
        from workbench.diagnostics.contract import Capability
        from workbench.diagnostics.engine import noise_fn, predict_fn
        from workbench.diagnostics.swaps import SwapPair, swap_deltas, swapped

        b_obs, d_obs = self.observation(*base), self.observation(*donor)
        self.check_compatible(name, b_obs)
        if b_obs.rgb.shape != d_obs.rgb.shape:
            raise SessionError(f"base frame {base} and donor frame {donor} have different image sizes")
        self.require(name, Capability.BATCHED)
        key = ("swap", name, base, donor, int(k), units, int(seed))

        def compute() -> dict[str, Any]:
            pol, d = self.policy(name), self.diagnosable(name)
            pair = SwapPair(b_obs, d_obs, label=f"{base[0]}@{base[1]} <- {donor[0]}@{donor[1]}",
                            base_ref={"episode": base[0], "frame": base[1]},
                            donor_ref={"episode": donor[0], "frame": donor[1]})
            for (e, t), o in ((base, b_obs), (donor, d_obs)):
                self.features.prime(pol, self.episode(e), [t], [o])
            with self.compute_lock:
                pred, nfn = predict_fn(d), noise_fn(d)
                res = swap_deltas(pred, [pair], k=k, units=units, noise_fn=nfn, seed=seed)[0]
                nz = nfn(1, seed)
                three = list(swapped(pair))
                nz3 = None if nz is None else np.repeat(nz, 3, axis=0)
                a_n, a_raw = pred(three, nz3)
            names = ("base", "depth_swapped", "rgb_swapped")
            return {"result": res, "chunks": {n: a_raw[i] for i, n in enumerate(names)},
                    "chunks_normalized": {n: a_n[i] for i, n in enumerate(names)}}

        return self._cached(self._misc, key, compute)

    def auto_swaps(self, name: str, *, k: int = 10, seed: int = 0, max_pairs: int | None = 64,
                   phases: Sequence[float] = (0.0, 0.25, 0.5, 0.75), task: str | None = None) -> dict[str, Any]:
        """Automatic pairs over the loaded episodes, evaluated in one batched pass; returns
        ``{"summary": SwapSummary, "pairs": [PairRef dicts]}``. ``task``: the pairs of that task among
        its episodes (``pairing.plan_pairs``: the viewer passes the open episode's task); None: the
        stack_extract pairs over every loaded episode (``pairing.plan_stack_pairs``)."""
        from workbench.diagnostics.contract import Capability
        from workbench.diagnostics.engine import noise_fn, predict_fn
        from workbench.diagnostics.pairing import PAIRS_NEED, PLANNERS, load_pairs, plan_pairs, plan_stack_pairs
        from workbench.diagnostics.swaps import summarize, swap_deltas

        if task is not None and task not in PLANNERS:
            raise SessionError(f"no automatic swap pairs for task {task!r}; known: {', '.join(PLANNERS)}")
        self.require(name, Capability.BATCHED)  # before the pairs are planned
        key = ("auto_swaps", name, int(k), int(seed), max_pairs, tuple(phases), task)

        def compute() -> dict[str, Any]:
            eps = [NamedEpisode(self.episode(e), e) for e in self.episode_ids()]
            if task is None:
                refs = plan_stack_pairs(eps, phases=phases, max_pairs=max_pairs)
            else:
                refs = plan_pairs(task, eps, phases=phases, max_pairs=max_pairs)
            if not refs:
                raise SessionError(f"no automatic pairs: they need {PAIRS_NEED[task or 'stack_extract']}")
            pairs = load_pairs(refs, {e.name: e for e in eps})
            for r, p in zip(refs, pairs):
                self.check_finite(r.base_episode, r.base_frame, p.base)
                self.check_finite(r.donor_episode, r.donor_frame, p.donor)
            self.check_compatible(name, pairs[0].base)
            pol, d = self.policy(name), self.diagnosable(name)
            for r, p in zip(refs, pairs):
                for (e, t), o in (((r.base_episode, r.base_frame), p.base), ((r.donor_episode, r.donor_frame), p.donor)):
                    self.features.prime(pol, self.episode(e), [t], [o])
            self.report(f"automatic swaps: {len(pairs)} pairs ...", 0.0)
            with self.jobs.job(f"automatic swaps ({name})"):  # the compute lock per micro-batch
                res = swap_deltas(predict_fn(d, hold=self.compute_lock), pairs, k=k, noise_fn=noise_fn(d),
                                  seed=seed)
            self.report(f"automatic swaps: {len(pairs)} pairs done", 1.0)
            return {"summary": summarize(res, seed=seed), "pairs": [r.to_dict() for r in refs]}

        return self._cached(self._misc, key, compute)

    # -- counterfactual probes (workbench.diagnostics.probes) -------------------------------------

    MAX_PROBE_VARIANTS = 2048  # inputs one probe request may evaluate (docs/app.md, "Limits")

    def _probe_episodes(self, name: str, eids: Sequence[str]) -> list[NamedEpisode]:
        if not eids:
            raise SessionError("give at least one episode to probe")
        eps = [NamedEpisode(self.episode(e), e) for e in dict.fromkeys(eids)]
        for e in eps:  # the probes pick their frames themselves: every frame's vectors must be finite
            self.check_vectors(e.name)
        self.check_compatible(name, self.observation(eps[0].name, 0))
        return eps

    def depth_edit(self, name: str, eids: Sequence[str], *, frames: Sequence[int] | None = None,
                   region: str = "auto", h_mm: Sequence[float] = (-30, -20, -10, 0, 10, 20, 30),
                   readout: str = "auto", k: int = 10, seed: int = 0, n_boot: int = 2000,
                   per_episode: int = 4) -> Any:
        """:func:`workbench.diagnostics.probes.run_depth_edit` of policy ``name`` on episodes ``eids``
        (cached per arguments; the compute lock per micro-batch)."""
        from workbench.diagnostics.probes import run_depth_edit

        eps = self._probe_episodes(name, eids)
        if frames:
            for e in eps:
                for t in frames:
                    self.check_frame(e.name, t)
        n_frames = len(eps) * (len(set(frames)) if frames else 3 * per_episode)
        if n_frames * (2 * len(h_mm) + 1) > self.MAX_PROBE_VARIANTS:
            raise SessionError(f"the depth edit would evaluate {n_frames * (2 * len(h_mm) + 1)} inputs; at most "
                               f"{self.MAX_PROBE_VARIANTS} per request (fewer episodes, frames or h values)")
        key = ("depth_edit", name, tuple(eids), tuple(frames or ()), str(region), tuple(float(h) for h in h_mm),
               readout, int(k), int(seed), int(n_boot), int(per_episode))

        def compute() -> Any:
            d = self.diagnosable(name)
            self.report(f"depth edit ({name}) ...", 0.0)
            with self.jobs.job(f"a depth edit ({name})"):
                res = run_depth_edit(d, eps, frames=list(frames) if frames else None, region=region, h_mm=h_mm,
                                     readout=readout, k=k, seed=seed, n_boot=n_boot, per_episode=per_episode,
                                     hold=self.compute_lock)
            self.report(f"depth edit ({name}) done", 1.0)
            return res

        return self._cached(self._misc, key, compute)

    def deletion(self, name: str, eids: Sequence[str], *, frames: Sequence[int] | None = None,
                 query: tuple[int, int] | None = None, block: int = 0, k_max: int = 10, n_random: int = 3,
                 fill: str = "table", donor: tuple[str, int] | None = None, k: int = 10, units: str = "normalized",
                 seed: int = 0) -> Any:
        """:func:`workbench.diagnostics.probes.run_deletion` of policy ``name`` on episodes ``eids``
        (cached per arguments; the compute lock per frame analysis and per micro-batch)."""
        from workbench.diagnostics.probes import run_deletion

        eps = self._probe_episodes(name, eids)
        if frames:
            for e in eps:
                for t in frames:
                    self.check_frame(e.name, t)
        n_frames = len(eps) * (len(set(frames)) if frames else 1)
        n_var = n_frames * (1 + 2 * (2 + n_random) * k_max)
        if n_var > self.MAX_PROBE_VARIANTS:
            raise SessionError(f"the deletion curves would evaluate up to {n_var} inputs; at most "
                               f"{self.MAX_PROBE_VARIANTS} per request (fewer episodes, frames, k_max or n_random)")
        donor_obs = None
        if donor is not None:
            donor_obs = self.observation(*donor)
        key = ("deletion", name, tuple(eids), tuple(frames or ()), None if query is None else tuple(query),
               int(block), int(k_max), int(n_random), fill, donor, int(k), units, int(seed))

        def compute() -> Any:
            d = self.diagnosable(name)
            self.report(f"deletion curves ({name}) ...", 0.0)
            with self.jobs.job(f"deletion curves ({name})"):
                res = run_deletion(d, eps, frames=list(frames) if frames else None,
                                   query="auto" if query is None else tuple(query), block=block, k_max=k_max,
                                   n_random=n_random, fill=fill, donor=donor_obs, k_actions=k, units=units,
                                   seed=seed, hold=self.compute_lock)
            self.report(f"deletion curves ({name}) done", 1.0)
            return res

        return self._cached(self._misc, key, compute)

    def support(self, names: Sequence[str], eid: str, t: int, box: Sequence[float], *, k: float = 3.0,
                ring: int = 1) -> list[Any]:
        """:func:`workbench.diagnostics.support.grid_support` of ``box`` (pixels ``u0 v0 u1 v1``) on the
        saliency map of each policy in ``names`` (its own grid), from the cached frame analyses."""
        from workbench.diagnostics.contract import Capability
        from workbench.diagnostics.support import grid_support

        obs = self.observation(eid, t)
        H, W = obs.rgb.shape[:2]
        out = []
        for n in names:
            self.require(n, Capability.SALIENCY, Capability.SUPPORT)
            a = self.analysis(n, eid, t)
            try:
                out.append(grid_support(a.saliency.map, tuple(float(x) for x in box), (H, W), k=k, ring=ring,
                                        response_kind="saliency", label=n))
            except ValueError as e:
                raise SessionError(str(e)) from None
        return out

    def profile(self, name: str, eid: str | None = None, t: int = 0, *, reps: int = 20, warmup: int = 3,
                control_hz: float = 30.0) -> list[Any]:
        """:func:`workbench.diagnostics.engine.profile_policy` on a frame (cached per arguments)."""
        from workbench.diagnostics.contract import Capability
        from workbench.diagnostics.engine import profile_policy

        if eid is None:
            ids = self.episode_ids()
            if not ids:
                raise SessionError("no episodes loaded: the profile needs a frame")
            eid = ids[0]
        obs = self.observation(eid, t)
        self.check_compatible(name, obs)
        key = ("profile", name, eid, int(t), int(reps), int(warmup), float(control_hz))

        def compute() -> list[Any]:
            d = self.require(name, Capability.LATENCY)  # before the progress report and the job slot
            self.report(f"profiling {name} ({reps} reps per stage) ...", 0.0)
            with self.jobs.job(f"a profile of {name}"), self.features.suspended():  # real encoders, timed
                # a sampling head: its configured step count (None) and 4; a deterministic head ignores them
                out = profile_policy(d, obs, reps=reps, warmup=warmup, control_hz=control_hz, hold=self.compute_lock,
                                     dp_steps=[None, 4])
            self.report(f"profiled {name}", 1.0)
            return out

        return self._cached(self._misc, key, compute)

    def cached_swap_deltas(self, name: str, eid: str) -> dict[int, tuple[float, float, str]]:
        """``{base frame: (d_depth, d_rgb, units)}`` of the single swaps of policy ``name`` already
        computed with a base frame of episode ``eid`` (the latest one per frame; never computes)."""
        with self.lock:
            items = [(k, v) for k, (v, _) in self._misc.data.items()
                     if isinstance(k, tuple) and len(k) > 2 and k[0] == "swap" and k[1] == name and k[2][0] == eid]
        out: dict[int, tuple[float, float, str]] = {}
        for k, v in items:
            r = v["result"]
            out[int(k[2][1])] = (float(r.d_depth), float(r.d_rgb), str(r.units))
        return out

    def cached_timeline(self, name: str, eid: str) -> dict[str, np.ndarray] | None:
        """The saliency timeline if it was computed (never computes)."""
        with self.lock:
            return self._misc.get(("timeline", name, eid))
