"""Closed-loop probes: one campaign run twice on the same start states, as a control arm and as
an intervention arm whose observations are edited online, at every step (docs/evaluation.md,
"Closed-loop probes").

The intervention sits between the environment and the controller (:class:`ProbeEnv`): the
controller acts on the edited observation, the simulator runs the true one. Interventions
(:class:`Intervention`):

- ``depth-swap``: the depth map comes from a *donor scene*: a second simulator reset with seed
  ``seed + donor_offset`` (same reset options) and stepped with the same actions as the live one,
  so the robot's own depth matches while the objects' depth is another scene's. With ``cells``
  only those cells are swapped;
- ``occlude``: the cells of a patch-cell box ``R0,C0,R1,C1`` (inclusive, the policy's patch grid)
  are filled with a neutral value at every step: depth with the frame's table plane (its median
  valid depth), RGB with the frame's mean colour (``modality`` ``depth``, ``rgb`` or ``both``);
- ``depth-edit``: ``h_mm`` millimetres are added to the valid depth of the target region: the cells
  covered by the projected top face of the target (the stack's top block on ``stack_extract``, the
  object on ``pick_place``, from the simulator's state at that step), or a fixed box ``cells``.

Cell ``(r, c)`` of an ``H_p x W_p`` grid covers pixel rows ``[r H / H_p, (r + 1) H / H_p)`` (edges
rounded) and likewise columns, as in the one-frame probes (docs/diagnostics.md).

A paired campaign is two campaigns of the same policy, task, seed and episode count (episode i of
both arms is reset with seed ``seed + i``), each with its own results file (``<out>.control.results.jsonl``,
``<out>.intervention.results.jsonl``), so either arm resumes like any campaign and the pairs are
read back from the files by episode index. Statistics (:func:`paired_stats`), per split (``all``,
then ``seen`` / ``heldout`` where the task has them): with ``n`` pairs, ``b`` = control success and
intervention failure, ``c`` = control failure and intervention success,

- difference ``delta = p_intervention - p_control = (c - b) / n``;
- McNemar's exact test: two-sided binomial p-value of ``min(b, c)`` among the ``b + c`` discordant
  pairs at 1/2, ``p = min(1, 2 * sum_{k <= min(b, c)} C(b + c, k) / 2^(b + c))`` (1 when ``b + c = 0``);
- Newcombe's hybrid score interval for a paired difference (method 10 of Newcombe 1998, no
  continuity correction): Wilson intervals ``(l1, u1)`` of ``p1 = p_intervention`` and ``(l2, u2)``
  of ``p2 = p_control``, the phi coefficient of the 2x2 table (0 when a margin is empty),
  ``L = delta - sqrt((p1 - l1)^2 - 2 phi (p1 - l1)(u2 - p2) + (u2 - p2)^2)``,
  ``U = delta + sqrt((u1 - p1)^2 - 2 phi (u1 - p1)(p2 - l2) + (p2 - l2)^2)``.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from stereopatch.core.jsonsafe import jsonable
from stereopatch.core.types import Observation
from stereopatch.evaluation.evaluate import Campaign, EpisodeRunner, PoolExecutor, SerialExecutor, run_campaign
from stereopatch.evaluation.paired_stats import mcnemar_exact_p, newcombe_paired_interval, paired_stats
from stereopatch.evaluation.results import EpisodeResult, ResultsFileError, read_results

INTERVENTIONS = ("depth-swap", "occlude", "depth-edit")
MODALITIES = ("depth", "rgb", "both")
DEFAULT_GRID = (10, 20)  # the scripted expert has no patch grid: cells refer to this one
DEFAULT_DONOR_OFFSET = 500_000
ARMS = ("control", "intervention")
FORMAT = "stereopatch-closed-loop-probe"
PROBES_FOLDER = ".closed-loop"  # where the workbench keeps its probes, under its recordings root


class ProbeError(ValueError):
    """A closed-loop probe that cannot run as asked (the message names the problem)."""


# ----------------------------------------------------------------------------------------------
# interventions


@dataclass(frozen=True)
class Intervention:
    """What the intervention arm changes in every observation (see the module docstring).
    ``cells``: ``(r0, c0, r1, c1)`` inclusive on ``grid``; ``grid``: the policy's patch grid."""

    kind: str
    grid: tuple[int, int] = DEFAULT_GRID
    cells: tuple[int, int, int, int] | None = None
    modality: str = "depth"  # occlude
    h_mm: float = 30.0  # depth-edit
    donor_offset: int = DEFAULT_DONOR_OFFSET  # depth-swap: donor reset seed = seed + donor_offset

    def __post_init__(self) -> None:
        if self.kind not in INTERVENTIONS:
            raise ProbeError(f"unknown intervention {self.kind!r}; known: {', '.join(INTERVENTIONS)}")
        H_p, W_p = (int(x) for x in self.grid)
        if H_p < 1 or W_p < 1:
            raise ProbeError(f"patch grid must be positive, got {self.grid}")
        if self.cells is not None:
            r0, c0, r1, c1 = self.cells
            if not (r0 <= r1 and c0 <= c1):
                raise ProbeError(f"patch set {r0},{c0},{r1},{c1} is empty: need R0 <= R1 and C0 <= C1")
            if not (0 <= r0 and r1 < H_p and 0 <= c0 and c1 < W_p):
                raise ProbeError(f"patch set {r0},{c0},{r1},{c1} is outside the {H_p}x{W_p} patch grid "
                                 f"(rows 0..{H_p - 1}, cols 0..{W_p - 1})")
        if self.kind == "occlude" and self.cells is None:
            raise ProbeError("occlude needs a patch set: --cells R0,C0,R1,C1 (patch cells, inclusive)")
        if self.modality not in MODALITIES:
            raise ProbeError(f"modality must be one of {', '.join(MODALITIES)}, got {self.modality!r}")
        if not math.isfinite(float(self.h_mm)):
            raise ProbeError(f"h_mm must be finite, got {self.h_mm}")
        if self.kind == "depth-edit" and float(self.h_mm) == 0.0:
            raise ProbeError("depth-edit with h_mm 0 changes nothing: give a non-zero --h-mm")
        if int(self.donor_offset) == 0:
            raise ProbeError("donor_offset 0 makes the donor scene the live one: give a non-zero offset")

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"kind": self.kind, "grid": [int(x) for x in self.grid],
                             "cells": None if self.cells is None else [int(x) for x in self.cells]}
        if self.kind == "occlude":
            d["modality"] = self.modality
        if self.kind == "depth-edit":
            d["h_mm"] = float(self.h_mm)
        if self.kind == "depth-swap":
            d["donor_offset"] = int(self.donor_offset)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Intervention":
        cells = d.get("cells")
        return cls(kind=str(d["kind"]), grid=tuple(int(x) for x in d.get("grid") or DEFAULT_GRID),
                   cells=None if cells is None else tuple(int(x) for x in cells),
                   modality=str(d.get("modality", "depth")), h_mm=float(d.get("h_mm", 30.0)),
                   donor_offset=int(d.get("donor_offset", DEFAULT_DONOR_OFFSET)))

    def text(self) -> str:
        parts = [self.kind] + ([] if self.cells is None else ["cells " + ",".join(str(int(x)) for x in self.cells)])
        parts += [self.modality] if self.kind == "occlude" else [f"{float(self.h_mm):+g} mm"] \
            if self.kind == "depth-edit" else []
        return " ".join(parts)


def parse_cells(text: str | Sequence[int] | None) -> tuple[int, int, int, int] | None:
    """``"R0,C0,R1,C1"`` (or four integers) -> a cell box; None / ``""`` / ``auto`` -> None."""
    if text is None:
        return None
    if not isinstance(text, str):
        vals = list(text)
        if len(vals) != 4:
            raise ProbeError(f"patch set {vals!r} must be four integers R0,C0,R1,C1 (patch cells, inclusive)")
        return tuple(int(v) for v in vals)  # type: ignore[return-value]
    if text.strip().lower() in ("", "auto"):
        return None
    parts = [p for p in re.split(r"[,\s]+", text.strip()) if p]
    if len(parts) != 4 or not all(re.fullmatch(r"-?\d+", p) for p in parts):
        raise ProbeError(f"patch set {text!r} must be four integers R0,C0,R1,C1 (patch cells, inclusive)")
    return tuple(int(p) for p in parts)  # type: ignore[return-value]


def policy_grid(policy: str) -> tuple[int, int]:
    """The patch grid of a policy checkpoint (its ``config.json``), without loading weights;
    ``DEFAULT_GRID`` for ``expert``."""
    if policy == "expert":
        return DEFAULT_GRID
    cfg = Path(policy) / "config.json"
    try:
        d = json.loads(cfg.read_text())
        g = d["policy"]["perception"]["grid"]
        return int(g[0]), int(g[1])
    except FileNotFoundError:
        raise ProbeError(f"policy {policy}: no config.json (not a policy checkpoint directory)") from None
    except (KeyError, TypeError, ValueError, IndexError, json.JSONDecodeError) as e:
        raise ProbeError(f"policy {policy}: config.json names no patch grid ({type(e).__name__}: {e})") from None


def build_paired(policy: str, task: str, intervention: str, episodes: int, seed: int, *, cells: Any = None,
                 modality: str = "depth", h_mm: float = 30.0, donor_offset: int = DEFAULT_DONOR_OFFSET,
                 device: str = "cpu", n_action_steps: int | None = None) -> "PairedCampaign":
    """A checked :class:`PairedCampaign` from plain settings (the command line's and the API's);
    ProbeError naming the problem otherwise (an unknown intervention, task or policy folder, a bad
    patch set, an ``n_action_steps`` outside ``1..`` the policy's chunk length, as ``stereopatch eval``
    refuses it). ``cells``: ``"R0,C0,R1,C1"`` or four integers (on the policy's patch grid)."""
    from stereopatch.evaluation.evaluate import _reuse_refused, milestone_order

    if intervention not in INTERVENTIONS:
        raise ProbeError(f"unknown intervention {intervention!r}; known: {', '.join(INTERVENTIONS)}")
    if policy != "expert" and not os.path.isdir(policy):
        raise ProbeError(f"policy {policy!r} is neither 'expert' nor a checkpoint directory")
    if int(episodes) <= 0:
        raise ProbeError(f"episodes must be positive, got {episodes}")
    try:
        milestone_order(task)
    except KeyError as e:
        raise ProbeError(str(e.args[0])) from None
    refused = _reuse_refused(policy, n_action_steps)
    if refused:
        raise ProbeError(refused)
    iv = Intervention(intervention, grid=policy_grid(policy), cells=parse_cells(cells), modality=modality,
                      h_mm=float(h_mm), donor_offset=int(donor_offset))
    return PairedCampaign(policy, task, int(episodes), iv, seed=int(seed), device=device,
                          n_action_steps=None if n_action_steps is None else int(n_action_steps))


def _edges(n: int, parts: int) -> np.ndarray:
    return np.round(np.linspace(0, n, parts + 1)).astype(int)


def box_mask(cells: tuple[int, int, int, int], grid: tuple[int, int], hw: tuple[int, int]) -> np.ndarray:
    """Boolean ``(H, W)`` mask of the pixels of the inclusive cell box ``cells`` on ``grid``."""
    r0, c0, r1, c1 = cells
    er, ec = _edges(hw[0], grid[0]), _edges(hw[1], grid[1])
    m = np.zeros(hw, bool)
    m[er[r0]:er[r1 + 1], ec[c0]:ec[c1 + 1]] = True
    return m


def valid(depth: np.ndarray) -> np.ndarray:
    d = np.asarray(depth)
    return np.isfinite(d) & (d > 0)


def target_corners(task_state: dict[str, Any]) -> np.ndarray | None:
    """World corners ``(4, 3)`` of the target's top face from the simulator's state (the stack's top
    block, or the object); None when the state names neither."""
    if "top_pos" in task_state and "block_half" in task_state:
        c = np.asarray(task_state["top_pos"], np.float64)
        half = np.asarray(task_state["block_half"], np.float64).reshape(-1)
        half = np.broadcast_to(half, (3,)) if half.size == 1 else half
    elif "object_pos" in task_state and "object_half" in task_state:
        c = np.asarray(task_state["object_pos"], np.float64)
        half = np.full(3, float(np.asarray(task_state["object_half"]).reshape(-1)[0]))
    else:
        return None
    sx, sy = np.meshgrid([-1.0, 1.0], [-1.0, 1.0])
    return np.stack([c[0] + sx.ravel() * half[0], c[1] + sy.ravel() * half[1], np.full(4, c[2] + half[2])], -1)


def target_cells(obs: Observation, task_state: dict[str, Any], grid: tuple[int, int]
                 ) -> tuple[int, int, int, int] | None:
    """The smallest cell box holding the projected top face of the target, or None when it is not
    in view (or the camera is unknown)."""
    from stereopatch.core.geometry import project

    pts = target_corners(task_state)
    if pts is None or obs.camera is None:
        return None
    uv, z = project(pts, obs.camera)
    if not (np.all(z > 0) and np.all(np.isfinite(uv))):
        return None
    H, W = np.shape(obs.depth)
    ctr = uv.mean(0)
    if not (-0.5 <= ctr[0] <= W - 0.5 and -0.5 <= ctr[1] <= H - 0.5):
        return None
    u = np.clip(uv[:, 0], -0.5, W - 0.5 - 1e-6)
    v = np.clip(uv[:, 1], -0.5, H - 0.5 - 1e-6)
    cols = np.clip(np.floor((u + 0.5) * grid[1] / W).astype(int), 0, grid[1] - 1)
    rows = np.clip(np.floor((v + 0.5) * grid[0] / H).astype(int), 0, grid[0] - 1)
    return int(rows.min()), int(cols.min()), int(rows.max()), int(cols.max())


class ProbeEnv:
    """An environment whose observations pass through an intervention before the controller sees
    them (reset and step); everything else is the wrapped env's. ``stats()``: what the
    intervention did in the current episode (steps, fraction of pixels changed, steps where the
    target was out of view)."""

    def __init__(self, env: Any, intervention: Intervention, donor: Any = None) -> None:
        if intervention.kind == "depth-swap" and donor is None:
            raise ProbeError("depth-swap needs a donor environment")
        self.env, self.iv, self.donor = env, intervention, donor
        self._donor_obs: Observation | None = None
        self._donor_done = False
        self._reset_stats()

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self.env, name)

    def _reset_stats(self) -> None:
        self._n = 0
        self._changed = 0.0
        self._missing = 0

    def stats(self) -> dict[str, Any]:
        return {"steps": self._n, "changed_fraction_mean": self._changed / self._n if self._n else 0.0,
                "target_missing_steps": self._missing}

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> Observation:
        obs = self.env.reset(seed=seed, options=options)
        self._reset_stats()
        if self.donor is not None:
            dseed = None if seed is None else int(seed) + int(self.iv.donor_offset)
            self._donor_obs = self.donor.reset(seed=dseed, options=options)
            self._donor_done = False
        return self.apply(obs)

    def step(self, action: np.ndarray) -> tuple[Observation, Any]:
        obs, info = self.env.step(action)
        if self.donor is not None and not self._donor_done:
            self._donor_obs, dinfo = self.donor.step(action)
            self._donor_done = bool(getattr(dinfo, "done", False))  # a finished donor keeps its last frame
        return self.apply(obs), info

    def close(self) -> None:
        try:
            self.env.close()
        finally:
            if self.donor is not None:
                self.donor.close()

    def apply(self, obs: Observation) -> Observation:
        """The intervention's version of ``obs`` (a new Observation; ``obs`` is not modified)."""
        iv, grid = self.iv, tuple(int(x) for x in self.iv.grid)
        hw = tuple(np.shape(obs.depth))
        self._n += 1
        if iv.kind == "depth-swap":
            assert self._donor_obs is not None
            donor = np.asarray(self._donor_obs.depth, np.float32)
            if donor.shape != hw:
                raise ProbeError(f"the donor scene's depth {donor.shape} differs in size from the frame's {hw}")
            d = np.array(obs.depth, np.float32, copy=True)
            mask = np.ones(hw, bool) if iv.cells is None else box_mask(iv.cells, grid, hw)
            d[mask] = donor[mask]
            self._changed += float(np.mean(d != obs.depth))
            return obs.replace(depth=d)
        if iv.kind == "occlude":
            mask = box_mask(iv.cells, grid, hw)  # type: ignore[arg-type]
            rgb, depth = obs.rgb, obs.depth
            if iv.modality in ("depth", "both"):
                ok = valid(obs.depth)
                table = float(np.median(np.asarray(obs.depth)[ok])) if ok.any() else 0.0
                depth = np.array(obs.depth, np.float32, copy=True)
                depth[mask] = np.float32(table)
            if iv.modality in ("rgb", "both"):
                mean = np.round(np.asarray(obs.rgb, np.float64).reshape(-1, 3).mean(0)).astype(np.uint8)
                rgb = np.array(obs.rgb, np.uint8, copy=True)
                rgb[mask] = mean
            self._changed += float(mask.mean())
            return obs.replace(rgb=rgb, depth=depth)
        # depth-edit
        cells = iv.cells
        if cells is None:
            ts = self.env.task_state() if hasattr(self.env, "task_state") else {}
            cells = target_cells(obs, ts, grid)
            if cells is None:
                self._missing += 1
                return obs
        mask = box_mask(cells, grid, hw) & valid(obs.depth)
        d = np.array(obs.depth, np.float32, copy=True)
        d[mask] += np.float32(float(iv.h_mm) * 1e-3)
        self._changed += float(mask.mean())
        return obs.replace(depth=d)


# ----------------------------------------------------------------------------------------------
# the two arms as campaigns


@dataclass(frozen=True)
class ArmCampaign(Campaign):
    """One arm of a paired campaign: a :class:`~stereopatch.evaluation.evaluate.Campaign` plus the
    arm's name and, for the intervention arm, its intervention (as a dict: plain data travels to
    worker processes and Ray tasks)."""

    arm: str = "control"
    intervention: dict[str, Any] = field(default_factory=dict)

    def identity(self) -> dict[str, Any]:
        return {**super().identity(), "probe": {"arm": self.arm, "intervention": dict(self.intervention)}}


class ProbeRunner(EpisodeRunner):
    """The per-process runner of an arm: the campaign's env and controller, with the intervention
    between them on the intervention arm (and a donor env for a depth swap)."""

    def __init__(self, campaign: ArmCampaign, overwrite_record: bool = False) -> None:
        super().__init__(campaign, overwrite_record)
        self.probe: ProbeEnv | None = None
        if campaign.arm == "intervention":
            iv = Intervention.from_dict(campaign.intervention)
            donor = None
            try:
                if iv.kind == "depth-swap":
                    from stereopatch.envs import make_env

                    donor = make_env(campaign.task, **campaign.env_kw)
                self.probe = ProbeEnv(self.env, iv, donor)
            except BaseException:
                self.env.close()
                raise
            self.env = self.probe

    def run(self, i: int) -> EpisodeResult:
        r = super().run(i)
        r.extras = {**r.extras, "arm": self.campaign.arm}
        if self.probe is not None:
            r.extras["intervention"] = jsonable(self.probe.stats(), what="probe stats")
        return r


@dataclass(frozen=True)
class PairedCampaign:
    """Both arms: ``policy`` on ``task``, ``episodes`` start states from ``seed`` (shared);
    ``n_action_steps``: both arms reuse each chunk that many steps (``--n-action-steps``, as
    ``stereopatch eval``; recorded in both arms' results files), None: the policy's own execution."""

    policy: str
    task: str
    episodes: int
    intervention: Intervention
    seed: int = 1000
    env_kw: dict[str, Any] = field(default_factory=dict)
    device: str = "cpu"
    n_action_steps: int | None = None

    def arm(self, name: str) -> ArmCampaign:
        if name not in ARMS:
            raise ProbeError(f"arm must be one of {ARMS}, got {name!r}")
        return ArmCampaign(self.policy, self.task, int(self.episodes), int(self.seed), dict(self.env_kw), None,
                           device=self.device, n_action_steps=self.n_action_steps, arm=name,
                           intervention=self.intervention.to_dict() if name == "intervention" else {})


def arm_paths(out: str | os.PathLike) -> dict[str, Path]:
    """The arms' results files beside ``out`` (``probe.json`` -> ``probe.control.results.jsonl``, ...)."""
    base = Path(out)
    stem = base.with_suffix("") if base.suffix in (".json", ".jsonl") else base
    return {a: stem.with_name(f"{stem.name}.{a}.results.jsonl") for a in ARMS}


def _check_arm_file(path: Path, campaign: ArmCampaign) -> None:
    """A resumed arm file must be this arm of this probe (the evaluation's own identity check
    covers policy, task, seed, episodes and env)."""
    if not (path.exists() and path.stat().st_size > 0):
        return
    stored = read_results(path).campaign.get("probe")
    wanted = campaign.identity()["probe"]
    if json.dumps(stored, sort_keys=True) != json.dumps(wanted, sort_keys=True):
        raise ResultsFileError(f"results file {path} belongs to another probe arm ({stored!r}, this one is "
                               f"{wanted!r}); use the same intervention, or another output path")


def executor_for(workers: int = 1, ray_address: str | None = None) -> contextlib.AbstractContextManager:
    """A context giving the executor of both arms: serial, ``workers`` processes, or Ray tasks."""
    if ray_address:
        return _on_ray(ray_address)
    return contextlib.nullcontext(SerialExecutor(ProbeRunner) if int(workers) <= 1 else
                                  PoolExecutor(int(workers), ProbeRunner))


@contextlib.contextmanager
def _on_ray(address: str) -> Any:
    """Ray tasks at ``address`` (``local``: an embedded cluster on 127.0.0.1); ProbeError when unreachable."""
    from stereopatch.core.raynet import RayConnectError, init_ray, shutdown_ray
    from stereopatch.evaluation.on_ray import RayExecutor

    try:
        info = init_ray(None if address == "local" else address)
    except RayConnectError as e:
        raise ProbeError(str(e)) from None
    try:
        yield RayExecutor(ProbeRunner)
    finally:
        shutdown_ray(info)


def run_paired(paired: PairedCampaign, out: str | os.PathLike, *, resume: bool = False, workers: int = 1,
               ray_address: str | None = None, executor: Any = None, progress: bool = False,
               fsync: bool = True) -> dict[str, Any]:
    """Run both arms (control first), each into its results file beside ``out`` (``arm_paths``),
    resuming the episodes a file already has when ``resume``; returns :func:`paired_summary` of the
    files plus ``wall_s`` and per-arm run figures."""
    paths = arm_paths(out)
    arms = {a: paired.arm(a) for a in ARMS}
    if resume:
        for a in ARMS:
            _check_arm_file(paths[a], arms[a])
    t0 = time.perf_counter()
    runs: dict[str, Any] = {}
    ctx = contextlib.nullcontext(executor) if executor is not None else executor_for(workers, ray_address)
    with ctx as ex:
        for a in ARMS:
            s = run_campaign(arms[a], paths[a], executor=ex, resume=resume,
                             progress=progress, fsync=fsync)
            runs[a] = {k: s[k] for k in ("wall_s", "episodes_run", "episodes_resumed")}
    summary = paired_summary(paths["control"], paths["intervention"])
    summary["wall_s"] = time.perf_counter() - t0
    summary["runs"] = runs
    return summary


class ProbeJob:
    """One paired campaign run on a background thread (:func:`start_probe`, :func:`resume_probe`), into
    ``folder/probe.json`` and its arms' results files. ``state``: ``running``, ``finished``,
    ``error`` (``error``: the message); :meth:`progress` reads the files, so it is right at any
    moment, and after a restart from the files alone (:func:`read_probe`)."""

    def __init__(self, paired: PairedCampaign, folder: str | os.PathLike, *, resume: bool = False) -> None:
        self.paired, self.folder = paired, Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.out = self.folder / "probe.json"
        settings = {"policy": paired.policy, "task": paired.task, "episodes": int(paired.episodes),
                    "seed": int(paired.seed), "intervention": paired.intervention.to_dict(),
                    "n_action_steps": paired.n_action_steps}
        (self.folder / "settings.json").write_text(json.dumps(settings, indent=1))
        self.state, self.error, self.summary = "running", None, None
        self.started, self._resume = time.time(), resume
        self.thread = threading.Thread(target=self._run, name="closed-loop-probe", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            s = run_paired(self.paired, self.out, resume=self._resume, fsync=True)
            tmp = self.out.with_name(f".{self.out.name}.tmp")
            tmp.write_text(json.dumps(jsonable(s, what="closed-loop probe summary"), indent=1))
            os.replace(tmp, self.out)
            self.summary, self.state = s, "finished"
        except Exception as e:  # noqa: BLE001 - reported through ``state`` / ``error``
            self.error, self.state = f"{type(e).__name__}: {e}", "error"

    def progress(self) -> dict[str, Any]:
        return {**read_probe(self.folder), "state": self.state, "error": self.error}


def read_probe(folder: str | os.PathLike) -> dict[str, Any]:
    """What a probe folder holds: its settings, episodes done per arm and the summary of the pairs
    finished so far (``summary`` None before the first pair)."""
    folder = Path(folder)
    settings = json.loads((folder / "settings.json").read_text()) if (folder / "settings.json").is_file() else {}
    paths = arm_paths(folder / "probe.json")
    done = {a: (len(read_results(p).episodes) if p.is_file() and p.stat().st_size else 0) for a, p in paths.items()}
    summary = paired_summary(paths["control"], paths["intervention"]) if all(done.values()) else None
    state = "finished" if (folder / "probe.json").is_file() else "unfinished"
    return {"id": folder.name, "settings": settings, "done": done, "summary": summary, "state": state}


def list_probes(root: str | os.PathLike) -> list[Path]:
    """The probe folders under ``root`` (each with a ``settings.json``), newest first."""
    root = Path(root)
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if p.is_dir() and (p / "settings.json").is_file()]
    return sorted(found, key=lambda p: p.stat().st_mtime, reverse=True)


class ProbeBusy(ProbeError):
    """A closed-loop probe runs in this process already (one at a time: both arms use every core)."""


_JOBS: dict[str, ProbeJob] = {}  # resolved folder -> this process's job (the API's and the viewer's)
_JOBS_LOCK = threading.Lock()


def start_probe(root: str | os.PathLike, paired: PairedCampaign) -> ProbeJob:
    """Start ``paired`` on a background thread in a new folder under ``root``
    (``YYYYmmdd-HHMMSS-<policy>-<intervention>``); ProbeBusy while another probe of this process runs."""
    name = re.sub(r"[^a-z0-9_.-]+", "-", f"{Path(paired.policy).name}-{paired.intervention.kind}".lower()).strip("-.")
    pid = f"{time.strftime('%Y%m%d-%H%M%S')}-{name}"[:95]
    with _JOBS_LOCK:
        _refuse_if_running()
        folder, n = Path(root) / pid, 2
        while folder.exists():
            folder, n = Path(root) / f"{pid}-{n}", n + 1
        job = _JOBS[str(folder.resolve())] = ProbeJob(paired, folder)
    return job


def resume_probe(folder: str | os.PathLike, device: str = "cpu") -> ProbeJob:
    """Continue an unfinished probe folder (its ``settings.json``): only the episodes its arms'
    results files lack are run, as ``workbench closed-loop-probe --resume`` does."""
    d = read_probe(folder := Path(folder))
    if d["state"] == "finished":
        raise ProbeError(f"closed-loop probe {folder.name} has finished already: nothing to resume")
    st = d["settings"]
    try:
        iv = Intervention.from_dict(st["intervention"])
        paired = build_paired(str(st["policy"]), str(st["task"]), iv.kind, int(st["episodes"]), int(st["seed"]),
                              cells=iv.cells, modality=iv.modality, h_mm=iv.h_mm, donor_offset=iv.donor_offset,
                              device=device, n_action_steps=st.get("n_action_steps"))
    except (KeyError, TypeError, ValueError) as e:
        raise ProbeError(f"closed-loop probe {folder.name}: settings.json cannot be resumed ({e!r})") from None
    with _JOBS_LOCK:
        _refuse_if_running()
        job = _JOBS[str(folder.resolve())] = ProbeJob(paired, folder, resume=True)
    return job


def _refuse_if_running() -> None:
    for k, j in _JOBS.items():
        if j.state == "running":
            raise ProbeBusy(f"closed-loop probe {Path(k).name} is running already; wait for it to finish")


def probe_progress(folder: str | os.PathLike) -> dict[str, Any]:
    """:func:`read_probe` of ``folder``, with the state and error of this process's job for it
    (``running``, ``finished``, ``error``) where it has one."""
    job = _JOBS.get(str(Path(folder).resolve()))
    return job.progress() if job is not None else read_probe(folder)


# ----------------------------------------------------------------------------------------------
# statistics


def paired_summary(control_file: str | os.PathLike, intervention_file: str | os.PathLike) -> dict[str, Any]:
    """The probe's summary from the two results files: pairs by episode index (episodes both arms
    have; a pair whose seeds differ is refused), statistics over all pairs and per split."""
    rc, ri = read_results(control_file), read_results(intervention_file)
    cc, ci = rc.campaign, ri.campaign
    for k in ("policy_id", "task", "seed", "episodes", "n_action_steps"):
        if cc.get(k) != ci.get(k):
            raise ResultsFileError(f"the arms are not paired: {k} is {cc.get(k)!r} in {control_file} and "
                                   f"{ci.get(k)!r} in {intervention_file}")
    c_by, i_by = {r.index: r for r in rc.episodes}, {r.index: r for r in ri.episodes}
    idx = sorted(set(c_by) & set(i_by))
    for i in idx:
        if c_by[i].seed != i_by[i].seed:
            raise ResultsFileError(f"episode {i}: reset seed {c_by[i].seed} in the control arm, "
                                   f"{i_by[i].seed} in the intervention arm: not paired")
    pairs = [{"index": i, "seed": c_by[i].seed, "split": c_by[i].split, "control": bool(c_by[i].success),
              "intervention": bool(i_by[i].success), "control_failure": c_by[i].failure,
              "intervention_failure": i_by[i].failure} for i in idx]
    splits: dict[str, Any] = {"all": paired_stats([p["control"] for p in pairs], [p["intervention"] for p in pairs])}
    for name in sorted({p["split"] for p in pairs if p["split"]}):
        sel = [p for p in pairs if p["split"] == name]
        splits[name] = paired_stats([p["control"] for p in sel], [p["intervention"] for p in sel])
    expected = int(cc.get("episodes") or 0)
    return {"format": FORMAT, "version": 1, "policy": cc.get("policy"), "task": cc.get("task"),
            "seed": cc.get("seed"), "episodes": expected, "n_action_steps": cc.get("n_action_steps"),
            "intervention": (ci.get("probe") or {}).get("intervention"), "splits": splits, "pairs": pairs,
            "complete": len(idx) == expected and not rc.missing and not ri.missing,
            "missing": {"control": rc.missing, "intervention": ri.missing},
            "results_files": {"control": str(rc.path), "intervention": str(ri.path)}}


def format_summary(s: dict[str, Any]) -> str:
    """A few readable lines: per split, both arms' rates, the difference with its interval, p."""
    iv = s.get("intervention") or {}
    lines = [f"closed-loop probe: {Intervention.from_dict(iv).text() if iv else '?'} on {s.get('task')} "
             f"({s.get('episodes')} start states from seed {s.get('seed')}"
             + (f", {s['n_action_steps']} actions per inference" if s.get("n_action_steps") else "") + ")"]
    for name, st in s["splits"].items():
        if not st["pairs"]:
            continue
        lo, hi = st["difference_ci95"]
        lines.append(f"  {name:<8} control {st['control_successes']}/{st['pairs']}  intervention "
                     f"{st['intervention_successes']}/{st['pairs']}  difference {100 * st['difference']:+.1f} pp "
                     f"[{100 * lo:+.1f}, {100 * hi:+.1f}]  McNemar p = {st['mcnemar_p']:.3g}")
    if not s.get("complete"):
        m = s.get("missing") or {}
        lines.append(f"  incomplete: control misses {len(m.get('control', []))}, intervention misses "
                     f"{len(m.get('intervention', []))} episode(s); continue with --resume")
    return "\n".join(lines)


__all__ = ["ARMS", "ArmCampaign", "INTERVENTIONS", "Intervention", "PairedCampaign", "ProbeEnv", "ProbeError",
           "ProbeRunner", "arm_paths", "box_mask", "format_summary", "mcnemar_exact_p", "newcombe_paired_interval",
           "paired_stats", "paired_summary", "parse_cells", "policy_grid", "read_probe", "run_paired", "target_cells",
           "ProbeBusy", "ProbeJob", "build_paired", "list_probes", "PROBES_FOLDER", "probe_progress", "resume_probe",
           "start_probe"]
