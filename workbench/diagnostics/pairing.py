"""Automatic swap pairs, per task (:func:`plan_pairs`): for ``stack_extract`` similar RGB, different
geometry (paper RQ3, :func:`plan_stack_pairs`); for ``pick_place`` each episode's frame with the next
episode's at the same phase (the same start pose, the object elsewhere: :func:`plan_object_pairs`).

Two frames make a pair when their episodes have the stack at the same location but different stack
heights (block counts) and the frames are at the same phase of the episode. From the high, narrow
top view such frames look nearly alike in RGB while their depth differs by whole block heights.

Stack facts per episode come from what the recorder wrote, looked up in this order:

1. the manifest (``extra``, ``source``, then anywhere else, searched recursively) for ``n_blocks``
   and ``location`` (or ``stack_xy``), as the simulator's ``task_state()`` / reset options name them;
2. ``key=value`` words in the task string (``"stack_extract n_blocks=3 location=1"``);
3. the simulator, replayed: episodes recorded from the built-in ``stack_extract`` (``stereopatch
   collect`` writes the reset seed and options to ``source``) are reset again with that seed, without
   rendering, and the simulator's ``task_state()`` gives ``n_blocks`` and ``location`` exactly;
4. failing all, the first frame's depth: the stack top is the nearest surface to the camera;
   its height above the table (the median depth) and its cell give ``height_m`` and a location.

Phases: ``phase="time"`` picks frames at the same normalised time ``tau`` in both episodes
(``t = round(tau * (T - 1))``); ``phase="gripper"`` measures tau along the approach, from the
first frame to the first gripper closing (first frame whose gripper value has moved by more than
half its range from the start; the gripper is the action (or state) dimension named ``gripper``,
else the last one), so approaches of different durations line up.
"""

from __future__ import annotations

import itertools
import re
from dataclasses import dataclass
from typing import Any, Iterable, Sequence

import numpy as np

from .swaps import SwapPair

DEFAULT_PHASES = (0.0, 0.25, 0.5, 0.75)


@dataclass
class StackInfo:
    """Where the stack is and how tall: ``location`` (an index or a rounded-xy key), ``height``
    (block count, or metres when derived from depth), and where the facts came from."""

    location: Any
    height: float
    source: str

    def to_dict(self) -> dict[str, Any]:
        loc = self.location if isinstance(self.location, (int, str)) else list(self.location)
        return {"location": loc, "height": self.height, "source": self.source}


def _find_key(obj: Any, names: Sequence[str]) -> Any:
    """The first value stored under one of ``names`` anywhere in nested dicts/lists (breadth first)."""
    queue = [obj]
    while queue:
        x = queue.pop(0)
        if isinstance(x, dict):
            for n in names:
                if n in x and x[n] is not None:
                    return x[n]
            queue.extend(x.values())
        elif isinstance(x, (list, tuple)):
            queue.extend(v for v in x if isinstance(v, (dict, list, tuple)))
    return None


def _location_key(loc: Any) -> Any:
    if isinstance(loc, (int, np.integer)):
        return int(loc)
    if isinstance(loc, str):
        return loc
    arr = np.asarray(loc, dtype=np.float64).ravel()
    return tuple(np.round(arr[:2] / 0.02).astype(int).tolist())  # 2 cm bins for continuous xy


def stack_info(ep: Any, table_min_height: float = 0.01) -> StackInfo | None:
    """The stack location and height of episode ``ep`` (see the module docstring), or None."""
    m = getattr(ep, "manifest", {}) or {}
    for where in ("extra", "source", None):
        scope = m if where is None else m.get(where) or {}
        n = _find_key(scope, ("n_blocks", "stack_height", "num_blocks"))
        loc = _find_key(scope, ("location", "stack_location"))
        if loc is None:
            loc = _find_key(scope, ("stack_xy",))
        if n is not None and loc is not None:
            return StackInfo(location=_location_key(loc), height=float(n), source=f"manifest.{where or '*'}")
    task = str(getattr(ep, "task", "") or m.get("task", ""))
    words = dict(re.findall(r"(\w+)\s*=\s*([\w.\-]+)", task))
    if "n_blocks" in words and "location" in words:
        loc = words["location"]
        return StackInfo(location=int(loc) if loc.lstrip("-").isdigit() else loc, height=float(words["n_blocks"]),
                         source="task")
    replay = _replay_stack(m)
    if replay is not None:
        return replay
    try:
        obs = ep.observation(0)
    except Exception:  # noqa: BLE001 - no readable first frame: no facts
        return None
    d = np.asarray(obs.depth, dtype=np.float64)
    ok = np.isfinite(d) & (d > 0)
    if not ok.any():
        return None
    table = float(np.median(d[ok]))
    near = float(np.percentile(d[ok], 0.5))
    height = table - near
    if height < table_min_height:
        return None
    rows, cols = np.nonzero(ok & (d <= near + 0.005))
    v, u = float(rows.mean()), float(cols.mean())
    H, W = d.shape
    loc = (int(round(u / W * 10)), int(round(v / H * 5)))  # coarse image-plane bins
    return StackInfo(location=loc, height=round(height, 3), source="depth")


_REPLAY_ENVS: dict[str, Any] = {}


def _replay_stack(m: dict[str, Any]) -> StackInfo | None:
    """Stack facts of a built-in-simulator episode from its recorded reset seed (None if not one)."""
    src = m.get("source") or {}
    task = str(m.get("task", ""))
    seed = src.get("seed")
    if task != "stack_extract" or seed is None or "simulator" not in src:
        return None
    try:
        env = _REPLAY_ENVS.get(task)
        if env is None:
            from stereopatch.envs import make_env

            env = _REPLAY_ENVS[task] = make_env(task, render=False)
        env.reset(int(seed), options=dict(src.get("options") or {}))
        st = env.task_state()
        return StackInfo(location=_location_key(st["location"]), height=float(st["n_blocks"]), source="replay")
    except Exception:  # noqa: BLE001 - no simulator here, or a foreign recording: fall back to depth
        return None


def _gripper_series(ep: Any) -> np.ndarray | None:
    m = getattr(ep, "manifest", {}) or {}
    for key, names in (("action", m.get("action_names") or []), ("state", m.get("state_names") or [])):
        if key not in getattr(ep, "keys", []):
            continue
        arr = np.asarray(ep.array(key), dtype=np.float64)
        if arr.ndim != 2 or arr.shape[0] == 0:
            continue
        idx = next((i for i, n in enumerate(names) if "grip" in str(n).lower()), arr.shape[1] - 1)
        return arr[:, idx]
    return None


def approach_end(ep: Any) -> int:
    """Index of the first gripper closing (see module docstring); the last frame when none."""
    T = len(ep)
    g = _gripper_series(ep)
    if g is None or T < 2:
        return T - 1
    dev = np.abs(g - g[0])
    if dev.max() <= 1e-6:
        return T - 1
    return int(np.argmax(dev > 0.5 * dev.max()))


def phase_frame(ep: Any, tau: float, phase: str = "time") -> int:
    """Frame index at normalised phase ``tau`` in [0, 1] of ``ep`` (``phase`` time or gripper)."""
    if phase not in ("time", "gripper"):
        raise ValueError(f"phase must be 'time' or 'gripper', got {phase!r}")
    end = len(ep) - 1 if phase == "time" else approach_end(ep)
    return int(round(float(np.clip(tau, 0.0, 1.0)) * end))


@dataclass
class PairRef:
    """A planned pair: base and donor (episode, frame) and the stack facts that made it."""

    base_episode: str
    base_frame: int
    donor_episode: str
    donor_frame: int
    tau: float
    location: Any
    base_height: float
    donor_height: float

    def to_dict(self) -> dict[str, Any]:
        loc = self.location if isinstance(self.location, (int, str)) else list(self.location)
        return {"base": {"episode": self.base_episode, "frame": self.base_frame},
                "donor": {"episode": self.donor_episode, "frame": self.donor_frame}, "tau": self.tau,
                "location": loc, "base_height": self.base_height, "donor_height": self.donor_height}


def plan_stack_pairs(episodes: Sequence[Any], *, phases: Iterable[float] = DEFAULT_PHASES, phase: str = "time",
                     max_pairs: int | None = None, min_height_diff: float = 0.5) -> list[PairRef]:
    """Pairs of frames from episodes at the same stack location with heights differing by at least
    ``min_height_diff`` (blocks, or metres for depth-derived facts), at every phase in ``phases``.

    Each unordered episode pair is used once, the lower stack as base. Episodes without stack facts
    are skipped. The order is deterministic (by location, heights, names, tau); ``max_pairs`` keeps
    that many spread evenly over the whole list (so every location and height pairing stays
    represented), ``None`` or 0 keeps all.
    """
    infos = []
    for ep in episodes:
        if len(ep) < 1:
            continue
        si = stack_info(ep)
        if si is not None:
            infos.append((ep, si))
    by_loc: dict[Any, list] = {}
    for ep, si in infos:
        by_loc.setdefault(si.location, []).append((ep, si))
    out: list[PairRef] = []
    taus = [float(t) for t in phases]
    for loc in sorted(by_loc, key=repr):
        group = sorted(by_loc[loc], key=lambda x: (x[1].height, x[0].name))
        for (ea, sa), (eb, sb) in itertools.combinations(group, 2):
            if abs(sb.height - sa.height) < min_height_diff:
                continue
            base, donor = (ea, eb) if sa.height <= sb.height else (eb, ea)
            hb, hd = min(sa.height, sb.height), max(sa.height, sb.height)
            for tau in taus:
                out.append(PairRef(base_episode=base.name, base_frame=phase_frame(base, tau, phase),
                                   donor_episode=donor.name, donor_frame=phase_frame(donor, tau, phase), tau=tau,
                                   location=loc, base_height=hb, donor_height=hd))
    if max_pairs and len(out) > max_pairs:
        keep = np.unique(np.linspace(0, len(out) - 1, int(max_pairs)).round().astype(int))
        out = [out[i] for i in keep]
    return out


def load_pairs(refs: Sequence[PairRef], episodes_by_name: dict[str, Any]) -> list[SwapPair]:
    """Read the frames of planned pairs into :class:`SwapPair` objects."""
    cache: dict[tuple[str, int], Any] = {}

    def obs(name: str, t: int):
        if (name, t) not in cache:
            cache[(name, t)] = episodes_by_name[name].observation(t)
        return cache[(name, t)]

    out = []
    for r in refs:
        out.append(SwapPair(base=obs(r.base_episode, r.base_frame), donor=obs(r.donor_episode, r.donor_frame),
                            label=f"{r.base_episode}@{r.base_frame} <- {r.donor_episode}@{r.donor_frame}",
                            base_ref={"episode": r.base_episode, "frame": r.base_frame,
                                      "height": r.base_height, "tau": r.tau},
                            donor_ref={"episode": r.donor_episode, "frame": r.donor_frame,
                                       "height": r.donor_height}))
    return out


def episode_task(ep: Any) -> str:
    """The task an episode was recorded on: the first word of its manifest's ``task`` ("" if none)."""
    m = getattr(ep, "manifest", {}) or {}
    words = str(getattr(ep, "task", "") or m.get("task", "") or "").split()
    return words[0] if words else ""


def plan_object_pairs(episodes: Sequence[Any], *, phases: Iterable[float] = DEFAULT_PHASES, phase: str = "time",
                      max_pairs: int | None = None) -> list[PairRef]:
    """Pairs for a pick-and-place task: each episode (by name) with the next one as donor, at every
    phase in ``phases``; with three or more episodes the last one's donor is the first. Both start
    from the same pose with the object elsewhere, so the donor's RGB and depth both move the object:
    which of the two moves the first actions is the question (the study's own diagnostics pair
    episodes the same way). ``location`` is ``"object"``, the heights 0; ``max_pairs`` as in
    :func:`plan_stack_pairs`."""
    eps = sorted((e for e in episodes if len(e) >= 1), key=lambda e: e.name)
    if len(eps) < 2:
        return []
    links = list(zip(eps, eps[1:])) + ([(eps[-1], eps[0])] if len(eps) > 2 else [])
    out: list[PairRef] = []
    taus = [float(t) for t in phases]
    for base, donor in links:
        for tau in taus:
            out.append(PairRef(base_episode=base.name, base_frame=phase_frame(base, tau, phase),
                               donor_episode=donor.name, donor_frame=phase_frame(donor, tau, phase), tau=tau,
                               location="object", base_height=0.0, donor_height=0.0))
    if max_pairs and len(out) > max_pairs:
        keep = np.unique(np.linspace(0, len(out) - 1, int(max_pairs)).round().astype(int))
        out = [out[i] for i in keep]
    return out


PLANNERS = {"stack_extract": plan_stack_pairs, "pick_place": plan_object_pairs}
PAIRS_NEED = {"stack_extract": "stack_extract episodes at the same stack location with different stack heights",
              "pick_place": "two pick_place episodes"}


def _image_shapes(ep: Any) -> Any:
    """The shapes of an episode's RGB and depth images (None where its first frame cannot be read)."""
    try:
        fr = ep.frame(0, keys=("rgb", "depth"))
        return tuple(tuple(np.shape(fr[k])) for k in ("rgb", "depth"))
    except Exception:  # noqa: BLE001 - an unreadable episode pairs with nothing; the planner skips it
        return None


def plan_pairs(task: str, episodes: Sequence[Any], **kw: Any) -> list[PairRef]:
    """The automatic pairs of ``task`` among the ``episodes`` recorded on that task (see
    :data:`PLANNERS`), each pair from episodes whose images have one size (a swap needs that: the
    recordings of a campaign at another camera size pair among themselves); a task without a planner
    raises ValueError naming the known ones."""
    if task not in PLANNERS:
        raise ValueError(f"no automatic swap pairs for task {task!r}; known: {', '.join(PLANNERS)}")
    groups: dict[Any, list[Any]] = {}
    for e in episodes:
        if episode_task(e) == task:
            groups.setdefault(_image_shapes(e), []).append(e)
    groups.pop(None, None)
    if len(groups) <= 1:
        return PLANNERS[task](next(iter(groups.values()), []), **kw)
    out = [r for key in sorted(groups, key=repr) for r in PLANNERS[task](groups[key], **kw)]
    max_pairs = kw.get("max_pairs")
    if max_pairs and len(out) > max_pairs:  # spread over all groups, as each planner spreads its own
        keep = np.unique(np.linspace(0, len(out) - 1, int(max_pairs)).round().astype(int))
        out = [out[i] for i in keep]
    return out
