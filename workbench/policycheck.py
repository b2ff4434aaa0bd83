"""The contract check: does a policy read and write what the data or the environment holds?
(docs/policies.md, "Contract check"; the command is ``workbench policy check``.)

:func:`check` compares a policy's :class:`~stereopatch.remote.features.PolicyFeatures` with a
:class:`DataFeatures` (from episode manifests, :func:`episodes_features`, or from an environment's
``EnvSpec``, :func:`env_features`) and returns every :class:`Mismatch`: a key the policy reads that
the data lacks, camera image shapes, dtypes, state and action dimensions, their names and units
where both sides know them, and normalisation statistics missing or not finite. Every rollout runs
it before anything moves (``workbench/rollout/service.py``, ``workbench rollout``) and refuses on a
mismatch with the list (:class:`ContractMismatch`).

A workbench foundation: it reads manifests and specs, never opens a model or a connection.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

from stereopatch.remote.features import GENERIC_UNITS, Feature, PolicyFeatures

from .errors import SessionError

__all__ = ["Mismatch", "DataFeatures", "ContractMismatch", "check", "episodes_features", "env_features",
           "require_match", "report"]

# Observation keys and the env camera roles they come from
IMAGE_KEYS = ("rgb", "rgb_right", "wrist")


@dataclass(frozen=True)
class Mismatch:
    """One difference: ``feature`` (``rgb``, ``state``, ``action``, ``stats.action.std``, ...),
    ``problem`` (one phrase), what the ``policy`` and the ``data`` have (as text)."""

    feature: str
    problem: str
    policy: str | None = None
    data: str | None = None

    def line(self) -> str:
        both = f" (policy: {self.policy}; data: {self.data})" if self.policy is not None or self.data is not None else ""
        return f"{self.feature}: {self.problem}{both}"

    def to_dict(self) -> dict[str, Any]:
        return {"feature": self.feature, "problem": self.problem, "policy": self.policy, "data": self.data}


@dataclass
class DataFeatures:
    """What episodes or an environment hold: ``features`` by key (Observation keys and ``action``),
    the ``source`` in words, and ``cameras`` (Observation key -> the data's own camera name)."""

    source: str
    features: dict[str, Feature]
    cameras: dict[str, str] = field(default_factory=dict)
    problems: list[Mismatch] = field(default_factory=list)  # disagreements inside the data itself

    def to_dict(self) -> dict[str, Any]:
        return {"source": self.source, "features": [f.to_dict() for f in self.features.values()],
                "cameras": dict(self.cameras)}


class ContractMismatch(SessionError):
    """A policy whose features do not match the data or environment (422): the message lists them."""

    status = 422

    def __init__(self, policy: str, target: str, mismatches: list[Mismatch]):
        self.mismatches = list(mismatches)
        lines = "; ".join(m.line() for m in mismatches)
        super().__init__(f"policy {policy!r} does not match {target}: {len(mismatches)} mismatch"
                         f"{'es' if len(mismatches) != 1 else ''}: {lines}")


def _shape(s: Iterable[int]) -> str:
    return str(tuple(int(x) for x in s))


def _units_known(u: str | None) -> bool:
    return u is not None and u.strip().lower() not in GENERIC_UNITS


def _manifest_features(m: Mapping[str, Any]) -> dict[str, Feature]:
    arrays = m.get("arrays") or {}
    units = m.get("units") or {}
    names = {"state": m.get("state_names") or None, "action": m.get("action_names") or None}
    out = {}
    for key, a in arrays.items():
        if not isinstance(a, Mapping):
            continue
        import numpy as np

        try:
            dtype = np.dtype(a.get("dtype")).name
        except TypeError:
            dtype = str(a.get("dtype"))
        nm = names.get(key)
        out[key] = Feature(key, tuple(int(x) for x in a.get("shape") or ()), dtype,
                           names=None if not nm else tuple(str(n) for n in nm),
                           units=None if key not in units else str(units[key]),
                           camera=key if key in IMAGE_KEYS else ("rgb" if key == "depth" else None))
    return out


def episodes_features(folder: str | Path, limit: int | None = None) -> DataFeatures:
    """The features of the episodes under ``folder`` (one episode folder or a tree of them), read from
    their manifests only. Episodes that disagree with the first are listed in ``problems``.
    Raises ValueError when ``folder`` holds no episode."""
    from stereopatch.data.episode import list_episodes
    from stereopatch.data.episode_format import read_manifest

    root = Path(folder)
    if not root.exists():
        raise ValueError(f"episodes folder {str(root)!r} does not exist")
    paths = list_episodes(root)
    if not paths:
        raise ValueError(f"no episodes under {str(root)!r}")
    if limit is not None:
        paths = paths[:limit]
    first: dict[str, Feature] | None = None
    first_name = ""
    problems: list[Mismatch] = []
    for p in paths:
        feats = _manifest_features(read_manifest(Path(p)))
        if first is None:
            first, first_name = feats, Path(p).name
            continue
        for key in sorted(set(first) | set(feats)):
            a, b = first.get(key), feats.get(key)
            if a is None or b is None:
                problems.append(Mismatch(key, f"present in {first_name if b is None else Path(p).name} only",
                                         None, None))
            elif (a.shape, a.dtype, a.names) != (b.shape, b.dtype, b.names):
                problems.append(Mismatch(key, f"episodes differ: {first_name} has {_shape(a.shape)} {a.dtype}, "
                                              f"{Path(p).name} has {_shape(b.shape)} {b.dtype}"))
    src = f"episodes {str(root)!r} ({len(paths)} episode{'s' if len(paths) != 1 else ''})"
    return DataFeatures(src, first or {}, {k: k for k in IMAGE_KEYS if k in (first or {})}, problems)


def env_features(spec: Any, name: str = "environment") -> DataFeatures:
    """The features of an environment's ``EnvSpec``: the first camera is ``rgb`` (with a registered
    ``depth``), a camera named ``right`` is ``rgb_right``, one named ``wrist`` (or robosuite's ``*_eye_in_hand``) is
    ``wrist``; state and
    action float32 with the spec's names."""
    cams = list(spec.camera_names)
    sizes = {k: tuple(int(x) for x in v) for k, v in dict(spec.image_sizes).items()}
    feats: dict[str, Feature] = {}
    cameras: dict[str, str] = {}
    problems: list[Mismatch] = []
    roles = {}
    if cams:
        roles["rgb"] = cams[0]
    for c in cams[1:]:
        if c == "wrist" or c.endswith("wrist") or c.endswith("eye_in_hand"):  # robosuite: robot0_eye_in_hand
            roles.setdefault("wrist", c)
        elif c in ("right", "rgb_right") or c.endswith("right"):
            roles.setdefault("rgb_right", c)
    for key, cam in roles.items():
        if cam not in sizes:
            problems.append(Mismatch(key, f"camera {cam!r} has no image size in the environment's spec"))
            continue
        hw = sizes[cam][:2]
        feats[key] = Feature(key, (*hw, 3), "uint8", camera=cam)
        cameras[key] = cam
        if key == "rgb":
            feats["depth"] = Feature("depth", hw, "float32", units="m", camera=cam)
    feats["state"] = Feature("state", (int(spec.state_dim),), "float32", names=tuple(spec.state_names))
    feats["action"] = Feature("action", (int(spec.action_dim),), "float32", names=tuple(spec.action_names))
    return DataFeatures(f"{name} (task {getattr(spec, 'task', '') or '?'})", feats, cameras, problems)


def _compare(pf: Feature, df: Feature | None, where: str) -> list[Mismatch]:
    k = pf.key
    if df is None:
        what = f"{k} (camera {pf.camera!r})" if pf.camera and pf.camera != k else k
        return [Mismatch(k, f"the policy reads {what} but {where} has no {k!r}", _shape(pf.shape), "missing")]
    out = []
    if tuple(pf.shape) != tuple(df.shape):
        label = "image shape" if k in IMAGE_KEYS or k == "depth" else "dimensions"
        out.append(Mismatch(k, f"{label} differ", _shape(pf.shape), _shape(df.shape)))
    if pf.dtype and df.dtype and pf.dtype != df.dtype:
        out.append(Mismatch(k, "dtypes differ", pf.dtype, df.dtype))
    if pf.names is not None and df.names is not None and tuple(pf.names) != tuple(df.names):
        out.append(Mismatch(k, "dimension names differ", ", ".join(pf.names), ", ".join(df.names)))
    if _units_known(pf.units) and _units_known(df.units) and pf.units.strip() != df.units.strip():
        out.append(Mismatch(k, "units differ", pf.units, df.units))
    return out


def check(policy: PolicyFeatures, data: DataFeatures) -> list[Mismatch]:
    """Every mismatch between what ``policy`` reads and writes and what ``data`` holds (empty: they match)."""
    out = list(data.problems)
    for f in policy.inputs:
        out += _compare(f, data.features.get(f.key), data.source)
    for f in policy.outputs:
        d = data.features.get(f.key)
        if d is None and f.key == "action":
            out.append(Mismatch("action", f"{data.source} records no actions to compare with", _shape(f.shape),
                                "missing"))
            continue
        out += _compare(f, d, data.source)
    if policy.chunk < 1:
        out.append(Mismatch("chunk", "the policy declares no action chunk length", str(policy.chunk), None))
    for line in policy.stats_problems():
        feat, _, problem = line.partition(": ")
        out.append(Mismatch(f"stats.{feat}", problem))
    return out


def report(policy: PolicyFeatures, data: DataFeatures, mismatches: list[Mismatch]) -> dict[str, Any]:
    """The JSON report: ``ok``, ``mismatches`` (objects and ``lines``), both sides' features."""
    return {"ok": not mismatches, "policy": policy.name, "data": data.source, "mismatches": [m.to_dict() for m in mismatches],
            "lines": [m.line() for m in mismatches], "policy_features": policy.to_dict(), "data_features": data.to_dict()}


def require_match(policy_name: str, features: PolicyFeatures, data: DataFeatures) -> None:
    """Raise :class:`ContractMismatch` listing every mismatch (nothing when they match)."""
    found = check(features, data)
    if found:
        raise ContractMismatch(policy_name, data.source, found)
