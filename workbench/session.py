"""What the workbench has loaded, and the lock that guards it.

A :class:`Session` holds the registered policies (loaded lazily, on first use) and episodes, and
per-frame caches of what the panels show: observations, :class:`~workbench.diagnostics.engine.FrameAnalysis`
(actions + Trace -> AttentionBundle + saliency, from one forward and one backward pass; for callers
that show no saliency, the forward pass alone: :meth:`Session.prediction`), saliency timelines, swap
results and latency profiles. Loaded policies share one memo of frozen-encoder features, filled from the on-disk feature cache before a frame is analysed
(:class:`workbench.features.SessionFeatures`): after ``stereopatch features`` no panel re-encodes a
frame, and any other frame is encoded at most once. The viewer (viser callbacks on a thread pool) and the
HTTP API (uvicorn worker threads) share one Session:

- ``session.lock`` (re-entrant) guards the registries and caches; it is held only for dictionary
  work, never while a model runs;
- ``session.compute_lock`` serialises model evaluation (one torch computation at a time keeps a
  2-core machine responsive and makes cached results deterministic). It is first-come-first-served
  and long work takes it per slice (one timed call of a profile, one micro-batch of a swap pass, one
  frame of an export), so no request holds the others up for longer than a slice
  (``workbench/compute.py``); ``session.jobs`` lets one long job run and one wait, and refuses
  more with :class:`Busy` (HTTP 429);
- two requests for the same uncached frame compute it once (the second waits for the first).

Every cache is byte-bounded and they share one budget (``cache_mb``: analyses 1/2, observations 1/4,
encoder features 3/16, other results 1/16; :data:`CACHE_SHARES`), sized by what each value keeps
alive (:func:`nbytes`) and reported by :meth:`Session.cache_report` (``/api/health``). Stored frames
whose state, action or timestamp is not finite are refused (InvalidData, 422) before any number is
computed from them.

Paths that come from a user (the UI's "load" boxes, API requests) resolve only inside the
configured data roots (:meth:`Session.resolve`). Every number comes from ``workbench.diagnostics``
or the Policy; this module only caches and routes. The cached analyses themselves (frame analysis,
timeline, swaps, probes, support, profile; through the policy contract only) are
:class:`workbench.analyses.Analyses`, which the Session extends; the caches' LRU and byte sizes are
in ``workbench/caches.py``.
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from stereopatch.core.validation import DataError, expand_user

from .analyses import Analyses, ProgressFn
from .backends import policy_backend
from .caches import CACHE_SHARES, DEFAULT_CACHE_MB, LRU, MISC_ENTRIES, analysis_bytes, nbytes, obs_bytes
from .compute import FairLock, JobGate
from .episodes import check_frame
from .errors import Busy, InvalidData, NotFound, PathNotAllowed, SessionError, from_data_error

_LRU = LRU  # the name the memory tests know it by


def rss_mb() -> float | None:
    """This process's resident memory in MB (Linux ``/proc``; None elsewhere)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return round(int(line.split()[1]) / 1024.0, 1)
    except OSError:
        pass
    return None


def repo_root() -> Path:
    """The checkout the workbench runs from (editable install), else the working directory."""
    here = Path(__file__).resolve().parent.parent
    return here if (here / "pyproject.toml").is_file() else Path.cwd()


def default_policy_dirs() -> list[Path]:
    """``sample_data/policies/*`` (folders holding a checkpoint); empty when missing."""
    d = repo_root() / "sample_data" / "policies"
    return sorted(p for p in d.iterdir() if (p / "config.json").is_file()) if d.is_dir() else []


def default_episode_dirs() -> list[Path]:
    """``sample_data/episodes/*`` (one folder per task), then the bundled robosuite recordings
    ``sample_data/robosuite/*``; empty when missing."""
    out: list[Path] = []
    for d in (repo_root() / "sample_data" / "episodes", repo_root() / "sample_data" / "robosuite"):
        if d.is_dir():
            out += sorted(p for p in d.iterdir() if p.is_dir() and not p.name.startswith("."))
    return out


RECORDINGS_ENV = "WORKBENCH_RECORDINGS"  # overrides the default recordings root (the tests set it)


def default_recordings_root() -> Path:
    """Where ``workbench serve`` keeps its recordings (live rollouts and .rrd exports) unless
    ``--recordings DIR`` says otherwise: ``$WORKBENCH_RECORDINGS``, else
    ``$XDG_DATA_HOME/stereopatch-workbench/recordings`` (``~/.local/share/...``). Never inside the
    bundled ``sample_data`` (the default data root), which the workbench only reads."""
    env = os.environ.get(RECORDINGS_ENV)
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_DATA_HOME") or str(Path("~/.local/share").expanduser())
    return Path(base).expanduser() / "stereopatch-workbench" / "recordings"


def open_recordings_root(path: str | os.PathLike | None = None) -> Path:
    """The recordings root ``path`` (default: :func:`default_recordings_root`), absolute and
    created; ValueError with a one-line reason when it is a file or cannot be created."""
    try:
        p = expand_user(path).resolve() if path else default_recordings_root().resolve()
    except (DataError, OSError, RuntimeError) as e:
        raise ValueError(f"recordings folder {str(path)!r} cannot be used: {e}") from None
    if p.exists() and not p.is_dir():
        raise ValueError(f"recordings folder {str(p)!r} is a file, not a folder")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(f"cannot create the recordings folder {str(p)!r}: {e.strerror or e}") from None
    if not os.access(p, os.W_OK | os.X_OK):
        raise ValueError(f"the recordings folder {str(p)!r} is not writable")
    return p


# ----------------------------------------------------------------------------------------------
# registry entries


@dataclass
class PolicyEntry:
    """A registered policy checkpoint: ``info`` from ``checkpoint.describe`` (no model built),
    ``policy`` once loaded, ``error`` when loading failed. ``loadable`` is False for a checkpoint
    that was registered broken (``error`` says why; it is listed, never loaded)."""

    name: str
    path: Path
    info: dict[str, Any] = field(default_factory=dict)
    policy: Any = None
    error: str | None = None
    load_ms: float | None = None
    loadable: bool = True
    remote: str | None = None  # the ws:// address of a policy server (None: a checkpoint folder)

    def to_dict(self) -> dict[str, Any]:
        i = self.info
        return {"name": self.name, "path": self.remote or str(self.path), "loaded": self.policy is not None,
                "loadable": self.loadable, "error": self.error, "head": i.get("head"),
                "variant": (i.get("perception") or {}).get("variant"),
                "grid": (i.get("perception") or {}).get("grid"),
                "image_size": (i.get("perception") or {}).get("image_size"), "chunk": i.get("chunk"),
                "state_dim": i.get("state_dim"), "action_dim": i.get("action_dim"),
                "has_attention": i.get("has_attention", (i.get("perception") or {}).get("variant") == "stereopatch"),
                "load_ms": None if self.load_ms is None else round(self.load_ms, 1)}


@dataclass
class EpisodeEntry:
    """A registered episode: ``id`` (unique, URL-safe: ``root:relative/path``), its folder, its root."""

    id: str
    path: Path
    root: Path
    _episode: Any = None

    @property
    def episode(self) -> Any:
        if self._episode is None:
            from stereopatch.data.store import open_episode

            self._episode = open_episode(self.path)
        return self._episode

    def to_dict(self) -> dict[str, Any]:
        from stereopatch.data.store import episode_summary

        s = episode_summary(self.episode if self._episode is not None else self.path)
        s.pop("path", None)
        return {"id": self.id, "path": str(self.path), **s}


@dataclass
class _Vectors:
    """The per-frame vectors :func:`_check_finite` reads, without images."""

    state: Any = None
    action: Any = None
    timestamp: float = 0.0

    @property
    def extras(self) -> dict[str, Any]:
        return {} if self.action is None else {"action": self.action}


def _check_finite(eid: str, t: int, obs: Any) -> None:
    """Refuse a stored frame whose state, action or timestamp is not finite (InvalidData, 422).

    The episode writer never stores such values (``episode_format``), so they mean the arrays were
    written or edited by something else; a policy fed a NaN state answers NaN everywhere (null numbers
    in JSON, an argmax that lands on cell 0), so no number is computed from the frame at all. Depth
    may hold NaN: it marks invalid pixels."""
    from stereopatch.data.episode_format import VECTOR_KEYS

    fields = {"state": obs.state, **{k: obs.extras[k] for k in VECTOR_KEYS if k != "state" and k in obs.extras},
              "timestamp": obs.timestamp}
    for name, v in fields.items():
        a = np.asarray(v, dtype=np.float64) if v is not None else None
        if a is None or np.isfinite(a).all():
            continue
        bad = np.flatnonzero(~np.isfinite(a.reshape(-1)))
        shown = ", ".join(str(int(i)) for i in bad[:8]) + (", ..." if len(bad) > 8 else "")
        where = "" if a.ndim == 0 else f" at index {shown}" if len(bad) == 1 else f" at indices {shown}"
        raise InvalidData(f"episode {eid!r} frame {t}: field {name!r} holds non-finite values (NaN/inf){where}; "
                          "the stored data is damaged (the episode writer refuses such frames)")


def _unique(name: str, taken: Iterable[str]) -> str:
    taken = set(taken)
    if name not in taken:
        return name
    i = 2
    while f"{name}#{i}" in taken:
        i += 1
    return f"{name}#{i}"


# ----------------------------------------------------------------------------------------------
# the session


class Session(Analyses):
    """Loaded policies and episodes, their caches and the locks (see the module docstring).

    ``policies`` / ``episodes``: checkpoint folders / episode folders or roots to register now;
    ``data_roots``: folders user-supplied paths must stay inside (default: ``sample_data`` plus the
    folders holding what was given here); ``cache_mb``: the memory budget of every cache together
    (module docstring). Nothing heavy happens here: policies load on first use. ``head_precision``:
    ``Policy.set_head_precision`` of every policy loaded (bfloat16 is an opt-in); ``head_backend``: aten,
    onednn (a DP head keeps aten, its fusion follows) or auto (serve's default; ``workbench/backends.py``)."""

    def __init__(self, policies: Sequence[str | os.PathLike] = (), episodes: Sequence[str | os.PathLike] = (),
                 data_roots: Sequence[str | os.PathLike] | None = None, *, cache_mb: int = DEFAULT_CACHE_MB,
                 recordings_dir: str | os.PathLike | None = None, feature_cache: str | os.PathLike | None | bool = None,
                 device: str = "cpu", head_precision: str = "float32", head_backend: str = "aten"):
        from .features import SessionFeatures

        self.lock = threading.RLock()
        self.compute_lock = FairLock()
        self.jobs = JobGate(running=1, waiting=1, error=Busy)
        self.policies: dict[str, PolicyEntry] = {}
        self.episodes: dict[str, EpisodeEntry] = {}
        self.messages: list[str] = []  # problems met while registering (shown by the UI)
        if int(cache_mb) < 16:
            raise ValueError(f"cache_mb must be at least 16 (got {cache_mb})")
        self.cache_mb = int(cache_mb)
        share = {k: (self.cache_mb << 20) * v // sum(CACHE_SHARES.values()) for k, v in CACHE_SHARES.items()}
        self._obs = LRU(share["observations"], obs_bytes)
        self._analysis = LRU(share["analysis"], analysis_bytes)
        # timelines, profiles, swaps, probe results: bounded by bytes and by count
        self._misc = LRU(share["results"], nbytes, max_entries=MISC_ENTRIES)
        # frozen features: disk cache + shared memo
        self.features = SessionFeatures(feature_cache, memo_mb=max(1, share["features"] >> 20))
        self.device, self.head_precision, self.head_backend = device, head_precision, head_backend  # checked by serve
        self._pending: dict[Any, threading.Event] = {}
        self._listeners: list[ProgressFn] = []
        self.progress: dict[str, Any] = {"message": "idle", "fraction": 1.0, "time": time.time()}
        roots = [Path(r) for r in data_roots] if data_roots is not None else self._default_roots(policies, episodes)
        self.data_roots: list[Path] = []
        for r in roots:
            try:
                rr = expand_user(r).resolve()
            except DataError as e:
                self.messages.append(f"data root {str(r)!r} skipped: {e}")
                continue
            if rr not in self.data_roots:
                self.data_roots.append(rr)
        self.recordings_dir = Path(recordings_dir) if recordings_dir else None
        for p in policies:
            try:
                self.add_policy(p, confine=False)
            except NotFound as e:
                self.messages.append(str(e))
            except SessionError as e:  # an invalid checkpoint: listed as unloadable with the reason
                self._add_unloadable(p, str(e))
        for e in episodes:
            try:
                self.add_episodes(e, confine=False)
            except SessionError as err:
                self.messages.append(str(err))

    @staticmethod
    def _default_roots(policies: Sequence[Any], episodes: Sequence[Any]) -> list[Path]:
        roots = [repo_root() / "sample_data"]
        for p, parent in [(p, True) for p in policies] + [(e, False) for e in episodes]:
            if str(p).strip().lower().startswith(("ws://", "wss://")):
                continue  # a policy server: no folder
            try:
                r = expand_user(p).resolve()
            except DataError:
                continue  # reported when the policy / episodes are registered
            roots.append(r.parent if parent else r)
        return roots

    # -- progress --------------------------------------------------------------------------------

    def on_progress(self, fn: ProgressFn) -> None:
        """Call ``fn(message, fraction)`` whenever a long task reports progress."""
        with self.lock:
            self._listeners.append(fn)

    def report(self, message: str, fraction: float) -> None:
        with self.lock:
            self.progress = {"message": message, "fraction": float(fraction), "time": time.time()}
            listeners = list(self._listeners)
        for fn in listeners:
            try:
                fn(message, float(fraction))
            except Exception:  # noqa: BLE001 - a broken listener (closed client) must not stop the work
                pass

    # -- paths -----------------------------------------------------------------------------------

    def resolve(self, path: str | os.PathLike) -> Path:
        """A user-supplied path as an absolute path inside one of the data roots.

        Relative paths are tried against each root in order. ``..``, symlinks and absolute paths that
        lead outside every root raise :class:`PathNotAllowed`; a path that does not exist raises
        :class:`NotFound`."""
        s = str(path)
        if not s or "\x00" in s:
            raise SessionError("empty or invalid path")
        try:
            p = expand_user(s)
        except DataError as e:
            raise from_data_error(e) from None
        candidates = [p] if p.is_absolute() else [r / p for r in self.data_roots]
        inside = False
        for c in candidates:
            try:
                rc = c.resolve()
                if any(rc == r or rc.is_relative_to(r) for r in self.data_roots):
                    inside = True
                    if rc.exists():
                        return rc
            except OSError as e:  # a name over the file system's limits (ENAMETOOLONG), a loop of links
                raise SessionError(f"path {s[:200]!r} cannot be used: {e.strerror or e}") from None
        if not inside:
            raise PathNotAllowed(f"path {s!r} is outside the data roots ({self._roots_text()})")
        raise NotFound(f"path {s!r} does not exist under the data roots ({self._roots_text()})")

    def _roots_text(self) -> str:
        return ", ".join(str(r) for r in self.data_roots) or "none configured"

    # -- registering -----------------------------------------------------------------------------

    def add_policy(self, path: str | os.PathLike, *, confine: bool = True, name: str | None = None) -> str:
        """Register a checkpoint folder (``checkpoint.describe`` validates it and reads its config; no
        weights are loaded) or a policy server ``ws://HOST:PORT`` (:meth:`_add_remote`); returns its
        name. ``confine``: the path must lie inside the data roots. A checkpoint that would not load
        raises InvalidData (422) with describe's reason."""
        from stereopatch.checkpoint.store import describe
        from stereopatch.remote import is_remote

        if is_remote(path):
            return self._add_remote(str(path), name=name)
        p = self.resolve(path) if confine else self._local_path(path)
        if not p.exists():
            raise NotFound(f"policy checkpoint {str(path)!r} does not exist")
        try:
            info = describe(p)
        except DataError as e:
            raise from_data_error(e, f"{p} is not a readable policy checkpoint") from None
        except OSError as e:
            raise InvalidData(f"{p} is not a readable policy checkpoint: {e}") from None
        if info["problems"]:
            raise InvalidData(f"policy checkpoint {p} cannot be loaded: {'; '.join(info['problems'])}")
        with self.lock:
            for n, ent in self.policies.items():
                if ent.path == p:
                    return n
            n = _unique(name or p.name, self.policies)
            self.policies[n] = PolicyEntry(name=n, path=p, info=info)
            return n

    def _add_remote(self, url: str, *, name: str | None = None) -> str:
        """Register the policy a policy server serves (``stereopatch.remote.open_policy``: connected
        now, so a server that is not there, refuses or speaks another protocol is one InvalidData
        line). The entry's ``remote`` is the address, its ``info`` what the server's spec says (as
        ``describe`` says it of a checkpoint), its ``policy`` the connected client."""
        from stereopatch.remote import open_policy

        url = url.strip()
        with self.lock:
            for n, ent in self.policies.items():
                if ent.remote == url:
                    return n
        try:
            rp = open_policy(url)
        except DataError as e:
            raise from_data_error(e, f"policy server {url!r}") from None
        spec = rp.spec
        cams = list(spec.get("cameras") or [])
        scene = next((c for c in cams if c.get("has_depth")), cams[0] if cams else {})
        grid = spec.get("grid")
        info = {"head": rp.cfg.head, "chunk": rp.chunk, "state_dim": rp.state_dim, "action_dim": rp.action_dim,
                "perception": {"variant": (spec.get("extras") or {}).get("variant"), "grid": grid,
                               "image_size": list(scene.get("image_shape") or [])[:2] or None},
                "has_attention": any("attention" in str(c) for c in rp.capabilities), "remote": url, "problems": []}
        with self.lock:
            n = _unique(name or rp.name, self.policies)
            self.policies[n] = PolicyEntry(name=n, path=Path(url), info=info, policy=rp, remote=url)
        return n

    def policy_source(self, name: str) -> str:
        """Where policy ``name`` comes from: its checkpoint folder, or its server's ``ws://`` address
        (what ``stereopatch.remote.open_policy`` opens again, e.g. a rollout's own copy)."""
        ent = self.policy_entry(name)
        return ent.remote or str(ent.path)

    @staticmethod
    def _local_path(path: str | os.PathLike) -> Path:
        try:
            return expand_user(path).resolve()
        except DataError as e:
            raise from_data_error(e, f"path {str(path)!r}") from None

    def _add_unloadable(self, path: str | os.PathLike, why: str) -> str:
        """List ``path`` as a policy that cannot be loaded (``loadable`` False, ``error`` = ``why``)."""
        remote = str(path).strip() if str(path).strip().lower().startswith(("ws://", "wss://")) else None
        p = Path(remote) if remote else self._local_path(path)
        with self.lock:
            n = _unique(p.name or str(p), self.policies)
            self.policies[n] = PolicyEntry(name=n, path=p, error=why, loadable=False, remote=remote)
        self.messages.append(f"policy {n!r} cannot be loaded: {why}")
        return n

    def add_episodes(self, path: str | os.PathLike, *, confine: bool = True) -> list[str]:
        """Register every episode under ``path`` (an episode folder or a folder of them); returns their ids."""
        from stereopatch.data.store import EpisodeError, list_episodes

        p = self.resolve(path) if confine else self._local_path(path)
        if not p.is_dir():
            raise NotFound(f"episode folder {str(path)!r} does not exist")
        try:
            found = list_episodes(p)
        except EpisodeError as e:
            raise SessionError(str(e)) from None
        if not found:
            raise NotFound(f"no episodes under {p}")
        ids = []
        with self.lock:
            known = {e.path: i for i, e in self.episodes.items()}
            for ep in found:
                ep = ep.resolve()
                if ep in known:
                    ids.append(known[ep])
                    continue
                rel = ep.name if ep == p else ep.relative_to(p).as_posix()
                eid = _unique(f"{p.name}:{rel}" if ep != p else f"{p.parent.name}:{rel}", self.episodes)
                self.episodes[eid] = EpisodeEntry(id=eid, path=ep, root=p)
                ids.append(eid)
        return ids

    # -- lookups ---------------------------------------------------------------------------------

    def policy_names(self) -> list[str]:
        with self.lock:
            return list(self.policies)

    def loadable_policy_names(self) -> list[str]:
        """The registered policies that were not registered broken (the ones to pick by default)."""
        with self.lock:
            return [n for n, e in self.policies.items() if e.loadable]

    def episode_ids(self) -> list[str]:
        with self.lock:
            return list(self.episodes)

    def policy_entry(self, name: str) -> PolicyEntry:
        with self.lock:
            ent = self.policies.get(name)
        if ent is None:
            raise NotFound(f"unknown policy {name!r}; loaded: {', '.join(self.policy_names()) or 'none'}")
        return ent

    def policy(self, name: str) -> Any:
        """The loaded Policy ``name`` (loaded on first use, progress reported)."""
        ent = self.policy_entry(name)
        if ent.policy is not None:
            return ent.policy
        if not ent.loadable:
            self._raise_policy(ent)
        key = ("policy", name)
        if not self._claim(key):
            return self.policy_entry(name).policy or self._raise_policy(ent)
        try:
            from stereopatch.checkpoint.store import load_policy

            self.report(f"loading policy {name} ...", 0.0)
            t0 = time.perf_counter()
            try:
                with self.compute_lock:
                    pol = load_policy(ent.path, device=self.device).set_head_precision(self.head_precision)
                    pol.set_linear_backend(policy_backend(pol, self.head_backend), strict=False)
                    self.features.attach(pol)
            except (OSError, ValueError) as e:
                with self.lock:
                    ent.error = str(e)
                self.report(f"policy {name} failed to load", 1.0)
                if isinstance(e, DataError):
                    raise from_data_error(e, f"policy {name!r} cannot be loaded") from None
                raise SessionError(f"policy {name!r} cannot be loaded: {e}") from None
            with self.lock:
                ent.policy, ent.error, ent.load_ms = pol, None, (time.perf_counter() - t0) * 1e3
            self.report(f"policy {name} loaded", 1.0)
            return pol
        finally:
            self._release(key)

    def _raise_policy(self, ent: PolicyEntry) -> Any:
        raise InvalidData(f"policy {ent.name!r} cannot be loaded: {ent.error or 'unknown error'}")

    def episode_entry(self, eid: str) -> EpisodeEntry:
        with self.lock:
            ent = self.episodes.get(eid)
        if ent is None:
            shown = ", ".join(self.episode_ids()[:8]) or "none"
            raise NotFound(f"unknown episode {eid!r}; loaded: {shown}")
        return ent

    def episode(self, eid: str) -> Any:
        ent = self.episode_entry(eid)
        try:
            with self.lock:
                return ent.episode
        except DataError as e:
            raise from_data_error(e) from None

    def frames(self, eid: str) -> int:
        return len(self.episode(eid))

    def check_frame(self, eid: str, t: int) -> int:
        """``t`` as a frame index of episode ``eid`` (SessionError when out of range)."""
        return check_frame(eid, self.frames(eid), t, error=SessionError)

    def observation(self, eid: str, t: int) -> Any:
        """Frame ``t`` of episode ``eid`` as an Observation (cached)."""
        t = self.check_frame(eid, t)
        key = (eid, t)
        with self.lock:
            o = self._obs.get(key)
        if o is not None:
            return o
        ep = self.episode(eid)
        try:
            o = ep.observation(t)
        except DataError as e:  # a damaged chunk, a symlink leading out of the episode: 422 / 403
            raise from_data_error(e) from None
        _check_finite(eid, t, o)
        with self.lock:
            self._obs.put(key, o)
        return o

    def check_vectors(self, eid: str) -> None:
        """Every frame's state and action of episode ``eid`` is finite, else InvalidData (422) naming
        the first bad frame and field (small arrays: read whole)."""
        from stereopatch.data.episode_format import VECTOR_KEYS

        ep = self.episode(eid)
        for k in VECTOR_KEYS:
            if k not in ep.keys:
                continue
            try:
                a = np.asarray(ep.array(k), dtype=np.float64)
            except DataError as e:
                raise from_data_error(e) from None
            bad = ~np.isfinite(a.reshape(len(a), -1)).all(axis=1) if len(a) else np.zeros(0, bool)
            if bad.any():
                t = int(np.flatnonzero(bad)[0])
                _check_finite(eid, t, _Vectors(**{k: a[t]}))

    check_finite = staticmethod(_check_finite)  # a frame loaded elsewhere (swap pairs) gets the same check

    def check_compatible(self, name: str, obs: Any) -> None:
        info = self.policy_entry(name).info
        S = int(obs.state.shape[0])
        if info.get("state_dim") is not None and S != int(info["state_dim"]):
            raise SessionError(f"policy {name!r} expects a {info['state_dim']}-dim state but the frame has {S}")

    # -- single-flight caching -------------------------------------------------------------------

    def _claim(self, key: Any) -> bool:
        """True: the caller computes ``key``; False: someone else did meanwhile (we waited)."""
        while True:
            with self.lock:
                ev = self._pending.get(key)
                if ev is None:
                    self._pending[key] = threading.Event()
                    return True
            ev.wait()
            return False

    def _release(self, key: Any) -> None:
        with self.lock:
            ev = self._pending.pop(key, None)
        if ev is not None:
            ev.set()

    def _cached(self, cache: LRU, key: Any, compute: Callable[[], Any]) -> Any:
        def get() -> Any:
            return cache.get(key)

        while True:
            with self.lock:
                v = get()
            if v is not None:
                return v
            if self._claim(key):
                break
        try:
            with self.lock:
                v = get()
            if v is not None:
                return v
            v = compute()
            with self.lock:
                cache.put(key, v)
            return v
        finally:
            self._release(key)

    # -- recordings ------------------------------------------------------------------------------

    def recordings_path(self) -> Path:
        """The recordings root: exported ``<id>.rrd`` files and the live rollouts' episode folders
        (``recordings_dir``: ``serve --recordings``; a fresh temporary folder unless configured)."""
        with self.lock:
            if self.recordings_dir is None:
                import tempfile

                self.recordings_dir = Path(tempfile.mkdtemp(prefix="workbench-recordings-"))
            self.recordings_dir.mkdir(parents=True, exist_ok=True)
            return self.recordings_dir

    def export_recording(self, policy: str | None, eid: str, *, patch: tuple[int, int] | None = None,
                         frames: Sequence[int] | None = None, overwrite: bool = False) -> dict[str, Any]:
        """Export episode ``eid`` with ``policy``'s predictions to ``<recordings>/<id>.rrd``
        (``workbench.record.export_episode``); returns its summary with ``id``. The id is
        ``record.recording_id(policy, eid, patch)``, or, when a recording of that name exists, the
        next free ``<id>-2``, ``<id>-3``, ...: an export never replaces an earlier one unless
        ``overwrite`` (then it replaces ``<id>`` itself)."""
        from workbench import record

        self.episode_entry(eid)
        if policy is not None:
            self.policy_entry(policy)
        rid = record.recording_id(policy, eid, patch)
        with self.jobs.job(f"an export of {eid}"):  # frame by frame: the compute lock per frame analysis
            out = record.export_episode(self, policy, eid, self.recordings_path() / f"{rid}.rrd", patch=patch,
                                        frames=frames, progress=self.report, overwrite=overwrite)
        return {"id": Path(out["path"]).stem, **out}

    def recording_file(self, rid: str) -> Path:
        """The .rrd file of recording ``rid`` (ids are file-name safe; nothing outside the folder)."""
        from workbench.record import ID_RE

        if not ID_RE.match(rid or ""):
            raise SessionError(f"invalid recording id {rid!r}")
        p = self.recordings_path() / f"{rid}.rrd"
        if not p.is_file():
            raise NotFound(f"no recording {rid!r}; export one first (POST /api/recordings)")
        return p

    def list_recordings(self) -> list[dict[str, Any]]:
        if self.recordings_dir is None or not self.recordings_dir.is_dir():
            return []
        return [{"id": p.stem, "bytes": p.stat().st_size} for p in sorted(self.recordings_dir.glob("*.rrd"))]

    # -- summary ---------------------------------------------------------------------------------

    def summary(self) -> dict[str, Any]:
        """What is loaded (for /api/health and the landing page)."""
        with self.lock:
            return {"policies": [e.to_dict() for e in self.policies.values()],
                    "episodes": len(self.episodes), "data_roots": [str(r) for r in self.data_roots],
                    "messages": list(self.messages), "progress": dict(self.progress), "cache": self.cache_report()}

    def cache_report(self) -> dict[str, Any]:
        """Every cache this Session holds, its entries, size and bound (MB), and the process's resident
        memory: ``{"frames", "mb"`` (the frame-analysis cache, as before), ``"total_mb", "bound_mb",
        "caches": {"analysis", "observations", "features", "results"}, "rss_mb"}``."""
        with self.lock:
            caches = {"analysis": self._analysis.info(), "observations": self._obs.info(),
                      "results": self._misc.info()}
        memo = self.features.memo
        caches["features"] = {"entries": len(memo), "mb": round(memo.bytes / 2 ** 20, 1),
                              "max_mb": round(memo.max_bytes / 2 ** 20, 1)}
        return {"frames": caches["analysis"]["entries"], "mb": caches["analysis"]["mb"],
                "total_mb": round(sum(c["mb"] for c in caches.values()), 1), "bound_mb": self.cache_mb,
                "caches": caches, "rss_mb": rss_mb()}
