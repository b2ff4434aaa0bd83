"""Failure triage (engine; pure data, no web or viewer imports): the episodes of a campaign, of a
study cell or of the recordings as one table, filtered and sorted, each with the frame where it
went wrong; two policies' rollouts of the same start state compared frame by frame.

Sources (:class:`Gallery`; ids as the API and the viewer name them):

    campaign:<name>       an evaluation results file (``stereopatch eval``: ``*.results.jsonl``, or an
                          older ``eval.json`` with its ``results``); every loaded policy whose folder
                          holds ``eval.results.jsonl`` / ``eval.json`` is one, named after the policy
    study:<study>/<key>   a finished cell of a registered study (its ``eval.results.jsonl``)
    recordings            the episode folders under the recordings root (live rollouts) whose
                          manifest holds an outcome

A row (:class:`Row`) holds what the files hold: index, seed, split (``seen`` / ``heldout``), kind,
success, failure class (``timeout`` when a failed episode names none), milestones, the first
missed milestone (in the task's order), steps, and ``first_close_m``: the xy distance in metres
from the gripper where it first closes to the object, read from the study's positions analysis
(``analysis/positions_<cell>_<split>.json``, ``err_object_m``) where there is one, else from a
recording whose object was never grasped (the object's recorded position at the end: it has not
moved); None where neither says. ``recording`` is the recorded episode folder when there is one
(``<record>/eval_<seed>`` of a campaign run with ``--record``, ``cells/<key>/episodes/eval_<seed>``
of a study cell); a campaign row without one can be recorded again from the campaign's policy
(:func:`record_campaign_episode`: same reset seed, controller re-seeded, outcome checked).

The failure frame of a recorded episode (:func:`failure_frame`), from its actions and states (the
recordings hold no per-step milestones), by the first missed milestone:

- ``reach`` / ``grasp`` missed: the frame of the first close command (gripper command > 0.5: the
  grasp that missed), else the frame where the gripper is lowest (closest to the table);
- ``lift`` missed: the first close command too (what it closed on did not come up);
- a later milestone (``place``) or a failure with every milestone reached (``multi``): the first
  frame after the first close where the command opens again (the release), else the last frame;
- a success: the first close, else frame 0.

Divergence of two rollouts of the same start state (:func:`divergence`): per frame ``t`` of their
common length, the Euclidean distance of the two actions with every dimension divided by its range
(the env's ``action_low`` .. ``action_high`` in the manifest; else the pooled range of both), so
1.0 is a whole workspace; the divergence frame is the frame of the largest distance (the first
one on ties).
"""

from __future__ import annotations

import json
import os
import re
import threading
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from .episodes import check_frame

SORT_KEYS = ("index", "seed", "first_close_m", "steps", "failure", "split", "outcome")
OUTCOMES = ("all", "failed", "succeeded")
# names: no "/", no space or control character (spelt out, not \s: Python, the schema's ECMA regex and
# pydantic's Rust regex disagree on what \s holds, and the schema must state exactly this rule)
SOURCE_RE = re.compile(r"^(campaign:[^/\x00-\x20\x7f]{1,200}|study:[^/\x00-\x20\x7f]{1,200}/[0-9a-f]{6,64}|recordings)$")


class TriageError(ValueError):
    """Bad input to the gallery (unknown source, sort key, filter value): a one-line reason."""


class TriageNotFound(TriageError):
    """What was asked for does not exist (a source, an episode index)."""


@dataclass
class Row:
    """One episode of a source (see the module docstring)."""

    source: str
    index: int
    seed: int | None
    split: str | None
    kind: str | None
    success: bool
    failure: str | None
    milestones: dict[str, bool]
    first_missed: str | None
    steps: int | None
    first_close_m: float | None = None
    recording: str | None = None
    task: str = ""

    @property
    def outcome(self) -> str:
        return "success" if self.success else "failure"

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["outcome"] = self.outcome
        d["recorded"] = self.recording is not None
        d.pop("recording")
        return d


def first_missed(milestones: dict[str, bool], order: Sequence[str]) -> str | None:
    """The first milestone of ``order`` not reached (None when all were)."""
    for m in order:
        if not milestones.get(m, False):
            return m
    return None


def _failure(success: bool, failure: str | None) -> str | None:
    return None if success else (failure or "timeout")


def _split(s: Any) -> str | None:
    if s is None:
        return None
    return "seen" if s == "seen" else "heldout"


# ----------------------------------------------------------------------------------------------
# sources


@dataclass
class Source:
    """A source's header and rows; ``policy`` the folder of the policy that ran it (when known)."""

    id: str
    label: str
    task: str
    rows: list[Row]
    policy: str | None = None
    campaign: dict[str, Any] = field(default_factory=dict)
    note: str = ""

    def summary(self) -> dict[str, Any]:
        n = len(self.rows)
        fails = sum(not r.success for r in self.rows)
        return {"id": self.id, "label": self.label, "task": self.task, "episodes": n, "failures": fails,
                "recorded": sum(r.recording is not None for r in self.rows),
                "policy": Path(self.policy).name if self.policy else None, "note": self.note,
                "seeds": [self.campaign.get("seed"), self.campaign.get("episodes")] if self.campaign else None}


def campaign_source(sid: str, results: str | os.PathLike) -> Source:
    """The rows of an evaluation results file (or an older summary JSON)."""
    from stereopatch.evaluation.results import ResultsFileError, campaign_from_file, read_results

    try:
        res = read_results(results)
    except ResultsFileError as e:
        raise TriageError(str(e)) from None
    camp = campaign_from_file(res.campaign, res.path) if not res.legacy else dict(res.campaign)
    order = list(camp.get("milestone_order") or [])
    task = str(camp.get("task") or "")
    record = camp.get("record")
    rows = []
    for e in res.episodes:
        rec = None
        if record and e.seed is not None:
            p = Path(record) / f"eval_{int(e.seed):06d}"
            rec = str(p) if (p / "manifest.json").is_file() else None
        rows.append(Row(source=sid, index=int(e.index), seed=int(e.seed), split=_split(e.split), kind=e.kind,
                        success=bool(e.success), failure=_failure(bool(e.success), e.failure),
                        milestones=dict(e.milestones), first_missed=first_missed(e.milestones, order),
                        steps=int(e.steps), first_close_m=_close_from_extras(e.milestones, e.extras, rec),
                        recording=rec, task=task))
    pol = camp.get("policy")
    policy = pol if isinstance(pol, str) and pol != "expert" and (Path(pol) / "config.json").is_file() else None
    return Source(id=sid, label=f"campaign {sid.split(':', 1)[1]} ({task}, {len(rows)} episodes)", task=task,
                  rows=rows, policy=policy, campaign=camp)


def _close_from_extras(milestones: dict[str, bool], extras: dict[str, Any], recording: str | None) -> float | None:
    """First-close distance from a recording whose object was never grasped (see the module docstring)."""
    if recording is None or milestones.get("grasp", False):
        return None
    obj = (extras or {}).get("object_pos")
    if obj is None:
        return None
    try:
        ep = _open(recording)
        act, state = np.asarray(ep.array("action")), np.asarray(ep.array("state"))
    except Exception:  # noqa: BLE001 - an unreadable recording has no distance; opening it says why
        return None
    t = _first_close(act, _gripper_dim(ep))
    if t is None:
        return None
    return float(np.linalg.norm(state[t, :2].astype(np.float64) - np.asarray(obj, np.float64)[:2]))


def study_source(sid: str, folder: str | os.PathLike, key: str) -> Source:
    """The rows of study cell ``key`` (its results, its recordings, its positions analysis)."""
    from stereopatch.study import cells as C
    from stereopatch.study.report import kind_of, read_episodes, split_of
    from stereopatch.study.status import CellDamaged, StudyFolderError, scan_cells

    root = Path(folder)
    try:
        _, cells, damaged = scan_cells(root)
    except StudyFolderError as e:
        raise TriageError(str(e)) from None
    cell = next((c for c in cells if c["key"] == key), None)
    if cell is None:
        bad = next((d for d in damaged if d["key"] == key), None)
        if bad is not None:
            raise TriageError(f"cell {key} is damaged: {bad['reason']}")
        raise TriageNotFound(f"study {root.name!r} has no cell {key!r}")
    cdir = C.cell_dir(root, cell)
    try:
        eps = read_episodes(cdir)
    except CellDamaged as e:
        raise TriageError(f"cell {key} is damaged: {e}") from None
    from stereopatch.evaluation.evaluate import milestone_order

    task = str(cell.get("task") or "")
    try:
        order = milestone_order(task)
    except KeyError:
        order = []
    close = _positions(root / "analysis", str(cell.get("name", "")))
    rows = []
    for e in eps:
        seed = int(e["seed"])
        rec = cdir / "episodes" / f"eval_{seed:06d}"
        ms = dict(e.get("milestones") or {})
        ok = bool(e.get("success"))
        rows.append(Row(source=sid, index=int(e["index"]), seed=seed, split=split_of(e), kind=kind_of(e), success=ok,
                        failure=_failure(ok, e.get("failure")), milestones=ms, first_missed=first_missed(ms, order),
                        steps=e.get("steps"), first_close_m=close.get(int(e["index"])),
                        recording=str(rec) if (rec / "manifest.json").is_file() else None, task=task))
    pol = C.train_dir(root, cell) if "train_key" in cell else None
    policy = str(pol) if pol is not None and (pol / "config.json").is_file() else None
    note = "" if policy else "the cell's policy is not in the study folder (a shipped study): its episodes cannot be recorded again"
    sname = sid.split(":", 1)[1].split("/", 1)[0] if sid.startswith("study:") else root.name
    return Source(id=sid, label=f"study {sname} / {cell.get('name', key)}", task=task, rows=rows, policy=policy,
                  note=note)


def _positions(analysis: Path, cell_name: str) -> dict[int, float]:
    """index -> ``err_object_m`` from ``analysis/positions_<cell>_<split>.json`` (every split found)."""
    out: dict[int, float] = {}
    if not cell_name or not analysis.is_dir():
        return out
    for f in sorted(analysis.glob(f"positions_{cell_name}_*.json")):
        try:
            rows = json.loads(f.read_text()).get("episodes") or []
        except (OSError, ValueError, AttributeError):
            continue
        for r in rows:
            if isinstance(r, dict) and r.get("err_object_m") is not None and "index" in r:
                out[int(r["index"])] = float(r["err_object_m"])
    return out


def recordings_source(root: str | os.PathLike | None) -> Source:
    """The recorded episodes under ``root`` whose manifest holds an outcome (one row each, by name)."""
    rows: list[Row] = []
    task = ""
    if root is not None and Path(root).is_dir():
        mans = sorted(Path(root).glob("*/manifest.json")) + sorted(Path(root).glob("*/*/manifest.json"))
        for i, m in enumerate(mans):
            try:
                man = json.loads(m.read_text())
            except (OSError, ValueError):
                continue
            out = man.get("outcome") if isinstance(man, dict) else None
            if not isinstance(out, dict) or "success" not in out:
                continue
            ms = {str(k): bool(v) for k, v in (out.get("milestones") or {}).items()}
            order = list(((man.get("extra") or {}).get("env_spec") or {}).get("extras", {}).get("milestones") or ms)
            ok = bool(out["success"])
            ts = out.get("task_state") or {}
            task = task or str(man.get("task") or "").split(" ")[0]
            rows.append(Row(source="recordings", index=i, seed=out.get("seed"), split=_split(ts.get("split")),
                            kind=ts.get("position_kind"), success=ok,
                            failure=_failure(ok, out.get("failure_class", out.get("failure"))), milestones=ms,
                            first_missed=first_missed(ms, order), steps=out.get("steps", man.get("frames")),
                            recording=str(m.parent), task=str(man.get("task") or "").split(" ")[0]))
        for r in rows:
            if r.first_close_m is None and r.recording:
                r.first_close_m = _close_from_extras(r.milestones, _task_state(r.recording), r.recording)
    return Source(id="recordings", label=f"recordings ({len(rows)} episodes)", task=task, rows=rows)


def _task_state(recording: str) -> dict[str, Any]:
    try:
        return (json.loads((Path(recording) / "manifest.json").read_text()).get("outcome") or {}).get("task_state") or {}
    except (OSError, ValueError, AttributeError):
        return {}


# ----------------------------------------------------------------------------------------------
# filter and sort


def select(rows: Iterable[Row], *, outcome: str = "all", split: str | None = None, failure: str | None = None,
           kind: str | None = None, sort: str = "index", descending: bool = False) -> list[Row]:
    """The rows that pass every filter, sorted by ``sort`` (rows without that value last)."""
    if outcome not in OUTCOMES:
        raise TriageError(f"unknown outcome {outcome!r}; choose one of {', '.join(OUTCOMES)}")
    if sort not in SORT_KEYS:
        raise TriageError(f"unknown sort key {sort!r}; choose one of {', '.join(SORT_KEYS)}")
    out = [r for r in rows
           if (outcome == "all" or (outcome == "failed") != r.success)
           and (split in (None, "", "all") or r.split == split)
           and (failure in (None, "", "all") or r.failure == failure)
           and (kind in (None, "", "all") or r.kind == kind)]

    def key(r: Row) -> Any:
        v = r.outcome if sort == "outcome" else getattr(r, sort)
        return v

    have = [r for r in out if key(r) is not None]
    none = [r for r in out if key(r) is None]
    have.sort(key=lambda r: (key(r), r.index), reverse=descending)
    return have + sorted(none, key=lambda r: r.index)


def facets(rows: Sequence[Row]) -> dict[str, list[str]]:
    """The values the filters may take in these rows (splits, failure classes, kinds)."""
    return {"split": sorted({r.split for r in rows if r.split}), "failure": sorted({r.failure for r in rows if r.failure}),
            "kind": sorted({r.kind for r in rows if r.kind})}


# ----------------------------------------------------------------------------------------------
# frames of a recorded episode


def _open(path: str | os.PathLike) -> Any:
    from stereopatch.data.store import open_episode

    return open_episode(path)


def _gripper_dim(ep: Any) -> int:
    names = list(getattr(ep, "action_names", None) or (getattr(ep, "manifest", {}) or {}).get("action_names") or [])
    return names.index("gripper") if "gripper" in names else -1


def _first_close(actions: np.ndarray, dim: int = -1) -> int | None:
    if actions.ndim != 2 or not len(actions):
        return None
    hit = np.flatnonzero(actions[:, dim] > 0.5)
    return int(hit[0]) if hit.size else None


def failure_frame(actions: np.ndarray, states: np.ndarray, missed: str | None, success: bool,
                  gripper_dim: int = -1) -> tuple[int, str]:
    """``(frame, why)``: where a recorded episode went wrong (module docstring)."""
    a, s = np.asarray(actions, np.float64), np.asarray(states, np.float64)
    n = len(a)
    if n == 0:
        return 0, "the recording has no frames"
    close = _first_close(a, gripper_dim)
    if success:
        return (close, "success: the first close command") if close is not None else (0, "success: frame 0")
    if missed in ("reach", "grasp", "lift"):
        if close is not None:
            return close, f"{missed} missed: the first close command"
        t = int(np.argmin(s[:, 2])) if s.ndim == 2 and s.shape[1] >= 3 else n - 1
        return t, f"{missed} missed, the gripper never closed: its lowest point"
    what = f"{missed} missed" if missed else "every milestone reached, still a failure"
    if close is not None:
        after = np.flatnonzero(a[close:, gripper_dim] < 0.5)
        if after.size:
            return int(close + after[0]), f"{what}: the release after the first close"
    return n - 1, f"{what}: the last frame"


_MEMO: "dict[tuple, Any]" = {}  # (what, path, manifest stamp, ...) -> value: failure frames and thumbnails
_MEMO_MAX = 1024
_MEMO_LOCK = threading.Lock()


def _memo(key: tuple, path: str | os.PathLike, make: Any) -> Any:
    """``make()`` cached under ``key`` until the recording's manifest changes (bounded, oldest out)."""
    try:
        st = (Path(path) / "manifest.json").stat()
        stamp = (st.st_mtime_ns, st.st_size)
    except OSError:
        return make()
    k = (*key, str(path), stamp)
    with _MEMO_LOCK:
        if k in _MEMO:
            return _MEMO[k]
    v = make()
    with _MEMO_LOCK:
        if len(_MEMO) >= _MEMO_MAX:
            _MEMO.pop(next(iter(_MEMO)))
        _MEMO[k] = v
    return v


def episode_failure_frame(path: str | os.PathLike, row: Row) -> tuple[int, str]:
    """:func:`failure_frame` of the recorded episode at ``path`` for ``row`` (cached per recording)."""
    def make() -> tuple[int, str]:
        ep = _open(path)
        if len(ep) == 0:  # a rollout stopped before its first step writes no arrays
            return 0, "the recording has no frames"
        return failure_frame(np.asarray(ep.array("action")), np.asarray(ep.array("state")), row.first_missed,
                             row.success, _gripper_dim(ep))

    return _memo(("failure", row.first_missed, row.success), path, make)


def divergence(a: np.ndarray, b: np.ndarray, low: Sequence[float] | None = None,
               high: Sequence[float] | None = None) -> dict[str, Any]:
    """Frame-by-frame distance of two action sequences (module docstring): ``distance`` per frame of
    the common length, ``frame`` of the largest, ``max``, ``frames`` (common length), ``scale`` used."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1]:
        raise TriageError(f"the two episodes' actions do not match: {a.shape} vs {b.shape}")
    n = min(len(a), len(b))
    if n == 0:
        raise TriageError("one of the two episodes has no frames")
    if low is not None and high is not None and len(low) == a.shape[1] == len(high):
        scale = np.asarray(high, np.float64) - np.asarray(low, np.float64)
    else:
        both = np.concatenate([a[:n], b[:n]])
        scale = both.max(0) - both.min(0)
    scale = np.where(scale > 1e-12, scale, 1.0)
    d = np.linalg.norm((a[:n] - b[:n]) / scale, axis=1)
    t = int(np.argmax(d))
    return {"frames": n, "frames_a": len(a), "frames_b": len(b), "distance": d.tolist(), "frame": t,
            "max": float(d[t]), "scale": scale.tolist()}


def episode_divergence(path_a: str | os.PathLike, path_b: str | os.PathLike) -> dict[str, Any]:
    """:func:`divergence` of two recorded episodes (the first one's manifest gives the action range)."""
    ea, eb = _open(path_a), _open(path_b)
    spec = ((getattr(ea, "manifest", {}) or {}).get("extra") or {}).get("env_spec") or {}
    return divergence(np.asarray(ea.array("action")), np.asarray(eb.array("action")), spec.get("action_low"),
                      spec.get("action_high"))


def thumbnail(path: str | os.PathLike, frame: int | None = None, width: int = 112) -> np.ndarray:
    """The reference RGB of a recorded episode's ``frame`` (default: its last frame) at ``width`` px."""
    import cv2

    def make() -> np.ndarray:
        ep = _open(path)
        n = len(ep)
        if n == 0:  # a rollout stopped before its first step: the frame-range rule, as for frames
            check_frame(os.path.basename(os.fspath(path)), 0, frame or 0, error=TriageError)
        t = n - 1 if frame is None else int(min(max(frame, 0), n - 1))
        rgb = np.asarray(ep.frame(t, keys=("rgb",))["rgb"])
        h = max(1, round(rgb.shape[0] * width / rgb.shape[1]))
        return cv2.resize(rgb, (width, h), interpolation=cv2.INTER_AREA)

    return _memo(("thumb", frame, width), path, make)


# ----------------------------------------------------------------------------------------------
# recording a campaign's episode again


def record_campaign_episode(src: Source, row: Row, out_root: str | os.PathLike) -> dict[str, Any]:
    """Run campaign episode ``row.index`` of ``src`` again with its policy and record it under
    ``out_root/eval_<seed>`` (same reset seed and options, the controller re-seeded, one torch
    thread); returns ``{"path", "outcome_matches", "success", "failure"}``."""
    if src.policy is None:
        raise TriageError(f"{src.id}: the campaign's policy is not here ({src.campaign.get('policy')!r}): "
                          "its episodes cannot be recorded again")
    from stereopatch.evaluation.evaluate import Campaign, EpisodeRunner

    import torch

    c = src.campaign
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        runner = EpisodeRunner(Campaign(str(src.policy), str(c.get("task") or src.task), int(c.get("episodes") or len(src.rows)),
                                        int(c.get("seed") or 0), dict(c.get("env") or {}), str(out_root),
                                        n_action_steps=c.get("n_action_steps")),  # the campaign's execution
                               overwrite_record=True)
        try:
            r = runner.run(int(row.index))
        finally:
            runner.close()
    finally:
        torch.set_num_threads(old)
    failure = _failure(bool(r.success), r.failure)
    return {"path": str(Path(out_root) / f"eval_{int(r.seed):06d}"), "success": bool(r.success), "failure": failure,
            "outcome_matches": bool(r.success) == row.success and (row.success or failure == row.failure)}


# ----------------------------------------------------------------------------------------------
# the registry


def _stamp(paths: Iterable[Path]) -> tuple:
    out = []
    for p in paths:
        try:
            st = p.stat()
            out.append((str(p), st.st_mtime_ns, st.st_size))
        except OSError:
            out.append((str(p), 0, 0))
    return tuple(out)


def campaign_file(folder: str | os.PathLike) -> Path | None:
    """The results file of a policy folder (``eval.results.jsonl``, else ``eval.json``), or None."""
    for name in ("eval.results.jsonl", "eval.json"):
        p = Path(folder) / name
        if p.is_file():
            return p
    return None


class Gallery:
    """The campaigns registered by hand (name -> results file) and the sources' rows, cached until
    their files change. ``sources(...)`` is handed what the front end knows: the loaded policies'
    folders, the registered studies' folders, the recordings root."""

    def __init__(self) -> None:
        self.campaigns: dict[str, Path] = {}
        self.lock = threading.RLock()
        self._cache: dict[str, tuple[tuple, Source]] = {}

    def add_campaign(self, results: str | os.PathLike, name: str | None = None) -> str:
        from stereopatch.evaluation.results import ResultsFileError, read_results

        p = Path(results)
        if p.is_dir():
            f = campaign_file(p) or next(iter(sorted(p.glob("*.results.jsonl"))), None)
            if f is None:
                raise TriageNotFound(f"{p} holds no results file (*.results.jsonl or eval.json)")
            p = f
        try:
            read_results(p)
        except ResultsFileError as e:
            raise TriageError(str(e)) from None
        base = re.sub(r"[^A-Za-z0-9_.-]+", "_", name or p.name.removesuffix(".results.jsonl").removesuffix(".json"))
        with self.lock:
            for n, q in self.campaigns.items():
                if q == p.resolve():
                    return n
            n, i = base, 2
            while n in self.campaigns:
                n, i = f"{base}-{i}", i + 1
            self.campaigns[n] = p.resolve()
            return n

    def campaign_files(self, policies: dict[str, Path]) -> dict[str, Path]:
        out = {}
        for name, folder in policies.items():
            f = campaign_file(folder)
            if f is not None:
                out[name] = f
        with self.lock:
            out.update(self.campaigns)
        return out

    def source_ids(self, *, policies: dict[str, Path], studies: dict[str, Path], recordings: Path | None) -> list[str]:
        ids = [f"campaign:{n}" for n in self.campaign_files(policies)]
        for sname, folder in studies.items():
            try:
                from stereopatch.study.status import scan_cells

                _, cells, _ = scan_cells(folder)
            except Exception:  # noqa: BLE001 - an unreadable study lists no cells here (its own routes say why)
                continue
            ids += [f"study:{sname}/{c['key']}" for c in cells if (Path(folder) / "cells" / c["key"] / "eval.results.jsonl").is_file()
                    or (Path(folder) / "cells" / c["key"] / "eval.json").is_file()]
        ids.append("recordings")
        return ids

    def source(self, sid: str, *, policies: dict[str, Path], studies: dict[str, Path],
               recordings: Path | None) -> Source:
        """Source ``sid`` with its rows (cached until its files change)."""
        if not isinstance(sid, str) or not SOURCE_RE.match(sid):
            raise TriageError(f"invalid source {sid!r}: expected campaign:NAME, study:STUDY/CELLKEY or recordings")
        if sid.startswith("campaign:"):
            name = sid.split(":", 1)[1]
            files = self.campaign_files(policies)
            if name not in files:
                raise TriageNotFound(f"no campaign {name!r}; known: {', '.join(files) or 'none'}")
            f = files[name]
            stamp = _stamp([f])
            make = lambda: campaign_source(sid, f)  # noqa: E731
        elif sid.startswith("study:"):
            sname, key = sid.split(":", 1)[1].split("/", 1)
            if sname not in studies:
                raise TriageNotFound(f"no study {sname!r}; known: {', '.join(studies) or 'none'}")
            cdir = Path(studies[sname]) / "cells" / key
            stamp = _stamp([cdir / "eval.results.jsonl", cdir / "eval.json", cdir / "episodes"])
            make = lambda: study_source(sid, studies[sname], key)  # noqa: E731
        else:
            root = Path(recordings) if recordings is not None else None
            mans = sorted(root.glob("*/manifest.json")) + sorted(root.glob("*/*/manifest.json")) if root and root.is_dir() else []
            stamp = _stamp(mans)
            make = lambda: recordings_source(root)  # noqa: E731
        with self.lock:
            hit = self._cache.get(sid)
            if hit and hit[0] == stamp:
                return hit[1]
        src = make()
        with self.lock:
            self._cache[sid] = (stamp, src)
        return src

    def forget(self, sid: str) -> None:
        with self.lock:
            self._cache.pop(sid, None)


def row_of(src: Source, index: int) -> Row:
    for r in src.rows:
        if r.index == index:
            return r
    raise TriageNotFound(f"{src.id} has no episode {index}")


def same_start(a: Source, b: Source, index: int) -> Row:
    """The row of ``b`` with the same reset seed as episode ``index`` of ``a`` (the same start state)."""
    ra = row_of(a, index)
    for r in b.rows:
        if r.seed is not None and r.seed == ra.seed:
            return r
    raise TriageNotFound(f"{b.id} has no episode with seed {ra.seed} (the start state of {a.id} episode {index})")


def open_row(session: Any, src: Source, row: Row, *, study_open: Any = None) -> dict[str, Any]:
    """Register ``row``'s policy and recorded episode with ``session`` (a Session: ``add_policy``,
    ``add_episodes``, ``recordings_path``), recording it first when a campaign row has no recording
    (its policy runs it again); ``study_open(index)`` opens a study cell's episode (the study
    library's own Open, which refuses a cell without its policy). Returns ``{"policy", "episode",
    "frame", "why", "rerun", "outcome_matches", "path"}`` with the failure frame."""
    rerun, matches, policy = False, True, None
    if src.id.startswith("study:"):
        if study_open is None:
            raise TriageError(f"{src.id}: study episodes open through the study library")
        out = study_open(row.index)
        policy, eid, rerun, matches = out.get("policy"), out.get("episode"), bool(out.get("rerun")), out.get("outcome_matches", True)
        path = str(session.episode_entry(eid).path) if eid else None
    else:
        path = row.recording
        if path is None:
            if src.policy is None:
                raise TriageError(f"{src.id} episode {row.index} has no recording and the campaign's policy is not "
                                  "here to record it again")
            slug = re.sub(r"[^A-Za-z0-9_.-]+", "_", src.id.split(":", 1)[-1])
            rec = record_campaign_episode(src, row, Path(session.recordings_path()) / "gallery" / slug)
            path, rerun, matches = rec["path"], True, rec["outcome_matches"]
            row.recording = path
        if src.policy is not None:
            policy = session.add_policy(src.policy, confine=False)
        ids = session.add_episodes(path, confine=False)
        eid = ids[0] if ids else None
    frame, why = episode_failure_frame(path, row) if path else (0, "no recording")
    return {"policy": policy, "episode": eid, "frame": int(frame), "why": why, "rerun": rerun,
            "outcome_matches": bool(matches), "path": path, "success": row.success, "failure": row.failure,
            "first_missed": row.first_missed}


_GALLERIES: "dict[int, tuple[Any, Gallery]]" = {}
_GLOCK = threading.Lock()


def gallery_for(owner: Any) -> Gallery:
    """The one :class:`Gallery` of ``owner`` (a Session: the API and the viewer share it)."""
    import weakref

    with _GLOCK:
        hit = _GALLERIES.get(id(owner))
        if hit is not None and hit[0]() is owner:
            return hit[1]
        g = Gallery()
        _GALLERIES[id(owner)] = (weakref.ref(owner, lambda _r, k=id(owner): _GALLERIES.pop(k, None)), g)
        return g


def rows_csv(rows: Sequence[Row]) -> str:
    """The rows as CSV (header line, one line per row; milestones as ``name=0/1`` words)."""
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["index", "seed", "split", "kind", "outcome", "failure", "first_missed", "steps", "first_close_m",
                "milestones", "recorded"])
    for r in rows:
        w.writerow([r.index, "" if r.seed is None else r.seed, r.split or "", r.kind or "", r.outcome, r.failure or "",
                    r.first_missed or "", "" if r.steps is None else r.steps,
                    "" if r.first_close_m is None else f"{r.first_close_m:.4f}",
                    " ".join(f"{k}={int(bool(v))}" for k, v in r.milestones.items()), int(r.recording is not None)])
    return buf.getvalue()
