"""The features a policy reads and writes, in one form for every policy (docs/policies.md, "Contract check").

:class:`PolicyFeatures` names each input (``rgb``, ``rgb_right``, ``depth``, ``wrist``, ``state``)
and output (``action``) with its shape, dtype, per-dimension names and units where the policy knows
them, plus the normalisation statistics it applies. :func:`policy_features` gives it for a bundled
StereoPatch ``Policy`` (from its config and stats) and for a :class:`~stereopatch.remote.client.RemotePolicy`
(from what its server declared at hello); the contract check (``workbench policy check``) compares
it with the features of episodes or an environment.

Keys follow :class:`stereopatch.core.types.Observation`: ``rgb`` is the reference (scene) camera,
``depth`` its registered metric depth, ``rgb_right`` the second stereo image, ``wrist`` the wrist camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

__all__ = ["Feature", "PolicyFeatures", "policy_features", "native_features", "GENERIC_UNITS"]

# units that say nothing checkable ("whatever the training data used")
GENERIC_UNITS = ("", "robot units", "robot units of the training episodes", "unknown")


@dataclass(frozen=True)
class Feature:
    """One input or output: ``key`` (an Observation field or ``action``), ``shape`` of one frame,
    ``dtype`` (numpy name), per-dimension ``names`` and ``units`` when known, ``camera`` name of an image."""

    key: str
    shape: tuple[int, ...]
    dtype: str
    names: tuple[str, ...] | None = None
    units: str | None = None
    camera: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"key": self.key, "shape": list(self.shape), "dtype": self.dtype,
                "names": None if self.names is None else list(self.names), "units": self.units, "camera": self.camera}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], what: str = "feature") -> "Feature":
        if not isinstance(d, Mapping) or not isinstance(d.get("key"), str):
            raise ValueError(f"{what}: expected an object with a string 'key', got {d!r:.80}")
        try:
            shape = tuple(int(x) for x in d.get("shape") or ())
        except (TypeError, ValueError):
            raise ValueError(f"{what} {d['key']!r}: shape must be a list of integers, got {d.get('shape')!r:.60}") from None
        names = d.get("names")
        return cls(key=d["key"], shape=shape, dtype=str(d.get("dtype") or ""),
                   names=None if names is None else tuple(str(n) for n in names),
                   units=None if d.get("units") is None else str(d["units"]),
                   camera=None if d.get("camera") is None else str(d["camera"]))


@dataclass(frozen=True)
class PolicyFeatures:
    """What a policy reads (``inputs``) and writes (``outputs``), its action ``chunk`` length and the
    normalisation ``stats`` it applies: ``{"state": {"mean": [...], "std": [...], "min": [...],
    "max": [...]}, "action": {...}}`` (``None`` for a policy that declares none), with ``stats_mode``
    (``meanstd``, ``minmax``, or None) naming the fields it uses."""

    name: str
    inputs: tuple[Feature, ...]
    outputs: tuple[Feature, ...]
    chunk: int
    stats: Mapping[str, Mapping[str, Any]] | None = None
    stats_mode: str | None = None
    extras: Mapping[str, Any] = field(default_factory=dict)

    def input(self, key: str) -> Feature | None:
        return next((f for f in self.inputs if f.key == key), None)

    def output(self, key: str) -> Feature | None:
        return next((f for f in self.outputs if f.key == key), None)

    def stats_problems(self) -> list[str]:
        """One line per missing or non-finite normalisation statistic (empty when all is well)."""
        if self.stats is None:
            return []
        modes = {"meanstd": ("mean", "std"), "minmax": ("min", "max")}
        out = []
        for key in ("state", "action"):
            feat = self.input(key) if key == "state" else self.output(key)
            dim = int(feat.shape[0]) if feat is not None and feat.shape else None
            st = self.stats.get(key)
            if not isinstance(st, Mapping):
                if key == "state" and dim == 0:
                    continue
                out.append(f"{key}: normalisation statistics missing")
                continue
            need = modes.get(self.stats_mode or "")
            if need is None:  # no declared mode: the pairs it gives must be whole; at least one pair
                need = tuple(f for pair in modes.values() if any(x in st for x in pair) for f in pair) or ("mean", "std")
            for f in need:
                v = st.get(f)
                if v is None:
                    out.append(f"{key}.{f}: normalisation statistic missing")
                    continue
                a = np.asarray(v, dtype=np.float64).reshape(-1)
                if dim is not None and a.size != dim:
                    out.append(f"{key}.{f}: {a.size} values for {dim} dimensions")
                bad = [i for i, x in enumerate(a.tolist()) if not math.isfinite(x)]
                if bad:
                    out.append(f"{key}.{f}: not finite at dimension(s) {', '.join(map(str, bad))}")
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "chunk": int(self.chunk), "inputs": [f.to_dict() for f in self.inputs],
                "outputs": [f.to_dict() for f in self.outputs], "stats_mode": self.stats_mode,
                "stats": None if self.stats is None else {k: {f: np.asarray(v, np.float64).tolist() for f, v in st.items()}
                                                          for k, st in self.stats.items()},
                "extras": dict(self.extras)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "PolicyFeatures":
        if not isinstance(d, Mapping):
            raise ValueError(f"policy features: expected an object, got {type(d).__name__}")
        ins = tuple(Feature.from_dict(x, "input") for x in d.get("inputs") or ())
        outs = tuple(Feature.from_dict(x, "output") for x in d.get("outputs") or ())
        return cls(name=str(d.get("name") or "policy"), inputs=ins, outputs=outs, chunk=int(d.get("chunk") or 0),
                   stats=d.get("stats"), stats_mode=d.get("stats_mode"), extras=dict(d.get("extras") or {}))


def native_features(policy: Any, name: str | None = None) -> PolicyFeatures:
    """The features of a bundled StereoPatch ``Policy`` (its config and normalisation stats). Names and
    units of state and action are not recorded in a checkpoint: they are left unknown."""
    from stereopatch.core.normalize import resolve_mode

    cfg, P = policy.cfg, policy.perception
    H, W = (int(x) for x in cfg.perception.image_size)
    h, w = (int(x) for x in cfg.wrist.image_size)
    use_depth = P.depth_encoder is not None or getattr(P, "raw", None) is not None
    ins = [Feature("rgb", (H, W, 3), "uint8", camera="rgb")]
    if use_depth:
        ins.append(Feature("depth", (H, W), "float32", units="m", camera="rgb"))
    ins += [Feature("wrist", (h, w, 3), "uint8", camera="wrist"),
            Feature("state", (int(policy.state_dim),), "float32")]
    outs = [Feature("action", (int(policy.action_dim),), "float32")]
    st = policy.normalizer.stats
    stats = {k: {f: np.asarray(getattr(getattr(st, k), f), np.float64).tolist() for f in ("mean", "std", "min", "max")}
             for k in ("state", "action")}
    return PolicyFeatures(name=name or str(getattr(cfg, "name", None) or "policy"), inputs=tuple(ins),
                          outputs=tuple(outs), chunk=int(policy.chunk), stats=stats,
                          stats_mode=resolve_mode(cfg.normalization, cfg.head),
                          extras={"head": cfg.head, "perception": cfg.perception.variant})


def policy_features(policy: Any, name: str | None = None) -> PolicyFeatures:
    """:class:`PolicyFeatures` of a bundled Policy or of anything with a ``features()`` method
    (a :class:`~stereopatch.remote.client.RemotePolicy`)."""
    fn = getattr(policy, "features", None)
    if callable(fn) and not hasattr(policy, "perception"):
        return fn()
    return native_features(policy, name)
