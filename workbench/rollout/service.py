"""One live rollout at a time inside ``workbench serve``: what the viewer's Rollout panel and the
HTTP API (``/api/rollout/*``, ``workbench/api/rollout.py``) share. No UI or web library is imported
here: the panel wires viser to :class:`RolloutService`, the API's rollout router calls its methods
(dict results, :class:`~workbench.errors.SessionError` subclasses for user errors).

The service does not know the Session: it is given two functions, one that finds a policy's
checkpoint folder by name and one that registers recorded episode folders (``service_for`` builds
them from a Session). A rollout runs on its own threads (the runner's); every finished or
interrupted episode is registered as soon as the run ends, so it appears in the episode list for
full inspection. Frames reach viewers through a latest-wins Broadcast (never slowing control).

The e-stop latch (:class:`~workbench.rollout.safety.EStop`) belongs to the service, not to a run:
it exists whether or not a run is active, every runner obeys it, and it outlives the run. An
e-stop pressed while nothing runs latches it; a latched e-stop refuses the next ``start`` (409)
until it is cleared; a run that stops or finishes while latched leaves it latched; ``clear_estop``
works with or without a run. Banner, status line, API and CLI all show ``latch.state()``.
"""

import logging
import tempfile
import threading
import time
import weakref
from pathlib import Path
from typing import Any, Callable

from stereopatch.core.jsonsafe import jsonable

from ..errors import Conflict, SessionError
from .envs import open_env
from .publish import Broadcast, Subscription
from .safety import EStop
from .targets import TargetRefused

log = logging.getLogger("workbench.rollout")

ACTIVE = ("resetting", "running", "paused", "estopped")
COMMANDS = ("pause", "resume", "step", "stop", "estop", "clear_estop")


class RolloutConflict(Conflict):
    """A rollout command that does not fit the current run (409)."""


PolicyPath = Callable[[str], "Path | str"]  # a loaded policy's name -> its checkpoint folder or ws:// server (NotFound if unknown)
Register = Callable[[Path], list[str]]  # a recorded episode folder -> the ids it was registered under


class BridgeNotAllowed(SessionError):
    """A bridge outside the operator's --allow-bridge list (refused before connecting)."""

    status = 403


class RolloutService:
    """Start / control / observe live rollouts (see the module docstring).

    ``policy_path(name)``: the checkpoint folder of a policy the workbench knows (raises
    :class:`~workbench.errors.NotFound` for unknown names); ``register(folder)``: make recorded
    episodes inspectable, returning their ids. ``record_root``: where rollouts are recorded
    (default: a new temporary folder; ``workbench serve`` gives its recordings root, and
    :meth:`load_recorded` lists what earlier runs left there)."""

    def __init__(self, policy_path: PolicyPath, register: Register, record_root: str | Path | None = None):
        self.policy_path, self.register = policy_path, register
        self.record_root = Path(record_root) if record_root else Path(tempfile.mkdtemp(prefix="workbench-rollouts-"))
        self.broadcast = Broadcast()
        self._lock = threading.Lock()
        self.runner: Any = None
        self.policy: Any = None  # the rollout's own Policy copy (the panel's attention uses it)
        self.config: dict[str, Any] = {}
        self.recorded: list[str] = []
        self.recordings: list[dict[str, Any]] = []  # one row per recorded episode (see ``status``)
        self.run_recorded: list[str] = []  # the ids the current (or last) run recorded: cleared by ``start``
        self._rec: Any = None  # the current run's recorder (its folders, while it runs)
        self._estop_listeners: dict[Any, Callable[[dict[str, Any]], None]] = {}
        self.latch = EStop()  # the e-stop, run or no run (see the module docstring)
        self.latch.on_trigger(lambda _src: self._estop_changed())
        self.latch.on_clear(self._estop_changed)
        self.error: str | None = None
        self._env: Any = None
        self._listeners: dict[Any, Callable[[], None]] = {}
        self._watcher: threading.Thread | None = None
        self.depth_source: str | None = None  # e.g. onnx:PATH (workbench serve --depth-source)

    # -- listeners --------------------------------------------------------------------------------
    def on_change(self, key: Any, fn: Callable[[], None]) -> None:
        """Call ``fn()`` when recorded episodes were registered (one listener per ``key``)."""
        with self._lock:
            self._listeners[key] = fn

    def on_estop(self, key: Any, fn: Callable[[dict[str, Any]], None] | None) -> None:
        """Call ``fn(estop)`` on the latching (or clearing) thread the moment the e-stop latches or
        is cleared (run or no run); ``estop`` is the status's ``estop`` map (``latch.state()``:
        ``latched``, ``source``, ``latched_at_ms``, ``text``, ...). One listener per ``key``;
        ``None`` removes it."""
        with self._lock:
            if fn is None:
                self._estop_listeners.pop(key, None)
            else:
                self._estop_listeners[key] = fn

    def _estop_changed(self) -> None:
        with self._lock:
            fns = list(self._estop_listeners.values())
        est = self.latch.state()
        for fn in fns:
            try:
                fn(est)
            except Exception as e:  # a broken listener (a closed client) must not stop the others
                log.warning("rollout: an e-stop listener failed: %s", e)

    def subscribe(self) -> Subscription:
        """Latest-wins LiveFrames of whatever rollout runs now and later."""
        return self.broadcast.subscribe()

    # -- running ----------------------------------------------------------------------------------
    @property
    def active(self) -> bool:
        r = self.runner
        return r is not None and r.state in ACTIVE

    def start(self, env: str = "sim:stack_extract", policy: str = "expert", token: str | None = None,
              episodes: int = 1, seed: int = 0, rate: float | None = None, mode: str | None = None,
              max_steps: int | None = None, start_paused: bool = False, inference: str = "sync") -> dict[str, Any]:
        """Start a rollout. ``policy``: ``expert``, the name of a policy loaded in the Session, or a
        policy server ``ws://HOST:PORT``; the policy is checked against the environment first
        (``check.check_rollout``: a mismatch is refused, 422, with every mismatch in the message);
        ``env``: ``sim:TASK`` or a bridge URL ``ws://HOST:PORT`` (``token`` for it); ``inference``:
        ``sync`` or ``async`` (see ``workbench rollout --help``)."""
        from .check import check_rollout
        from .controllers import ExpertController, policy_controller
        from .recorder import RolloutRecorder
        from .runner import RunConfig, Runner

        with self._lock:
            if self.active:
                raise RolloutConflict("a rollout is already running: stop it first")
            if self.latch.is_set:
                raise RolloutConflict(f"{self.latch.state()['text']}: clear it first (clear_estop), then start")
            pol = None if policy == "expert" else self._open_policy(policy)
            try:
                e = open_env(env, token, depth_source=self.depth_source)
            except TargetRefused as ex:
                _close(pol)
                raise BridgeNotAllowed(str(ex)) from None
            except Exception as ex:
                _close(pol)
                raise SessionError(f"cannot open {env!r}: {type(ex).__name__}: {ex}") from None
            if pol is not None:
                try:  # the contract check: nothing moves with features the policy was not trained on
                    check_rollout(pol, policy, e, env)
                except SessionError:
                    e.close()
                    _close(pol)
                    raise
            try:
                ctrl = ExpertController(e) if pol is None else policy_controller(
                    pol, e.spec, mode=mode, inference=inference, rate_hz=rate or None, name=policy)
                realtime = rate is None or rate > 0
                cfg = RunConfig(episodes=int(episodes), seed=int(seed), realtime=realtime,
                                rate_hz=rate if realtime else None, max_steps=max_steps, start_paused=start_paused)
                rec = RolloutRecorder(self.record_root, flush_every=5)
                runner = Runner(e, ctrl, cfg, recorder=rec, env_name=env, policy_name=policy,
                                broadcast=self.broadcast, latch=self.latch)
            except Exception as ex:
                e.close()
                _close(pol)
                raise SessionError(f"cannot start the rollout: {ex}") from None
            self.runner, self.policy, self._env, self.error = runner, pol, e, None
            self._rec, self.run_recorded = rec, []
            self.config = {"env": env, "policy": policy, "episodes": int(episodes), "seed": int(seed), "rate": rate,
                           "mode": getattr(ctrl, "mode", None), "inference": inference if pol is not None else None,
                           "max_steps": max_steps, "start_paused": start_paused,
                           "depth_source": self.depth_source or "rendered"}
            runner.start()
            self._watcher = threading.Thread(target=self._watch, args=(runner, e, rec, ctrl), name="rollout-watch",
                                             daemon=True)
            self._watcher.start()
        return self.status()

    def _open_policy(self, policy: str) -> Any:
        """The rollout's own copy of ``policy`` (diagnostics keep theirs): a loaded policy's name
        (its checkpoint folder, or the ``ws://`` server it was registered from), or a policy server
        ``ws://HOST:PORT`` named directly (loopback or allowed servers only, as for ``--policy``)."""
        from stereopatch.remote import is_remote, open_policy

        spec = policy if is_remote(policy) else str(self.policy_path(policy))  # NotFound for unknown names
        try:
            return open_policy(spec)
        except Exception as e:
            raise SessionError(f"cannot load policy {policy!r}: {e}") from None

    def _watch(self, runner: Any, env: Any, rec: Any, ctrl: Any) -> None:
        runner.wait()
        getattr(ctrl, "close", lambda: None)()
        _close(getattr(ctrl, "policy", None))
        try:
            rec.close()
        finally:
            try:
                env.close()
            except Exception as e:  # the run is over; a failing close leaves nothing to undo
                log.warning("rollout: closing the environment failed: %s", e)
        ids: list[str] = []
        rows: list[dict[str, Any]] = []
        by_path = {r.get("path"): r for r in runner.results if r.get("path")}
        for path in rec.paths:
            try:
                got = self.register(path)
            except Exception as e:  # e.g. nothing was recorded before an early failure
                self.error = self.error or f"could not register {path}: {e}"
                continue
            ids += got
            r = by_path.get(str(path), {})
            rows += [{"id": i, "name": Path(path).name, "policy": r.get("policy") or runner.policy_name,
                      "task": r.get("task") or runner.spec.task, "seed": r.get("seed"),
                      "outcome": r.get("outcome", "interrupted"), "failure": r.get("failure"),
                      "steps": r.get("steps"), "interventions_by_rule": r.get("interventions_by_rule") or {},
                      "clip_minor": r.get("clip_minor")}
                     for i in got]
        with self._lock:
            known = {row["id"] for row in self.recordings}
            self.recordings += [row for row in rows if row["id"] not in known]
            self.recorded += [i for i in ids if i not in self.recorded]
            self.run_recorded += [i for i in ids if i not in self.run_recorded]
            listeners = list(self._listeners.values())
        for fn in listeners:
            try:
                fn()
            except Exception as e:  # a broken listener (a closed client) must not stop the others
                log.warning("rollout: a recordings listener failed: %s", e)

    def command(self, name: str, source: str = "api", reason: str | None = None) -> dict[str, Any]:
        """``pause``, ``resume``, ``step``, ``stop`` on the current run (409 when none is active);
        ``estop`` and ``clear_estop`` on the service's latch, run or no run. ``source`` names the
        caller (``viewer``, ``api``, ...): who latched (``estop``) or cleared (``clear_estop``);
        ``reason`` is kept with an ``estop``."""
        if name not in COMMANDS:
            raise SessionError(f"unknown rollout command {name!r}; known: {', '.join(COMMANDS)}")
        r = self.runner
        active = self.active
        out: dict[str, Any] = {}
        if name == "estop":
            t = time.perf_counter()
            try:
                if r is not None and active:
                    r.estop(source, reason)
                else:
                    self.latch.trigger(source, reason)
            except ValueError as e:  # a malformed source
                raise SessionError(str(e)) from None
            out["trigger_ms"] = (time.perf_counter() - t) * 1e3
            return {**self.status(), **out}
        if name == "clear_estop":
            if r is not None and active:
                r.clear_estop(by=source)  # the robot-side latch too; the run goes to paused
            else:
                self.latch.clear(by=source)
            return self.status()
        if r is None or not active:
            raise RolloutConflict("no rollout is running")
        if name == "step":
            r.step_once()
        elif name == "resume":
            if self.latch.is_set:
                raise RolloutConflict(f"{self.latch.state()['text']}: clear it first (clear_estop), then resume")
            r.resume()
        else:
            getattr(r, name)()
        return {**self.status(), **out}

    def wait(self, timeout: float | None = None) -> bool:
        """Wait for the current run and its bookkeeping (recordings registered)."""
        w = self._watcher
        if w is None:
            return True
        w.join(timeout)
        return not w.is_alive()

    def load_recorded(self) -> list[dict[str, Any]]:
        """Register every episode already under ``record_root`` (earlier runs, before a restart) and
        list it in ``recordings`` with what its manifest says; an episode whose manifest cannot be
        read is listed with outcome ``damaged`` and the reason in ``error`` (never raised). Returns
        the new rows."""
        from stereopatch.data.store import EpisodeError, list_episodes

        try:
            found = list_episodes(self.record_root) if self.record_root.is_dir() else []
        except (EpisodeError, OSError) as e:
            self.error = f"cannot list the recordings in {self.record_root}: {e}"
            return []
        rows: list[dict[str, Any]] = []
        for path in found:
            try:
                got = self.register(path)
            except Exception as e:  # e.g. vanished meanwhile: say so, list the others
                log.warning("rollout: could not register %s: %s", path, e)
                continue
            row = recorded_row(path)
            rows += [{"id": i, **row} for i in got]
        with self._lock:
            known = {row["id"] for row in self.recordings}
            rows = [row for row in rows if row["id"] not in known]
            self.recordings += rows
            self.recorded += [row["id"] for row in rows if row["id"] not in self.recorded]
        return rows

    def status(self) -> dict[str, Any]:
        r = self.runner
        rec = self._rec
        base = {"record_root": str(self.record_root), "recorded": list(self.recorded),
                "recordings": [dict(r) for r in self.recordings], "run_recorded": list(self.run_recorded),
                "recording": [Path(p).name for p in (rec.paths if rec is not None and self.active else [])],
                "config": dict(self.config), "error": self.error}
        if r is None:
            return jsonable({"state": "idle", **base, "estop": self.latch.state()})
        snap = r.snapshot()
        snap.pop("chunk", None)  # the chunk goes to viewers by frame, not by polling
        return jsonable({**snap, **base, "error": snap.get("error") or self.error, "estop": self.latch.state()})

    def close(self) -> None:
        r = self.runner
        if r is not None and self.active:
            r.stop("server shutdown")
        self.wait(30)
        self.broadcast.close()


def _close(policy: Any) -> None:
    """Close a policy server's connection (a checkpoint policy has nothing to close)."""
    try:
        getattr(policy, "close", lambda: None)()
    except Exception as e:  # closing must not hide what went wrong before
        log.warning("rollout: closing the policy failed: %s", e)


def recorded_row(path: Path) -> dict[str, Any]:
    """A ``recordings`` row (without ``id``) of a rollout episode folder, from its manifest:
    ``name, policy, task, seed, outcome, failure, steps, interventions_by_rule, clip_minor`` (and
    ``error``). An episode that did not finish is ``interrupted``; one that cannot be read is
    ``damaged``, with the reason in ``error``."""
    from stereopatch.data.store import open_episode

    from .runner import outcome_word

    row: dict[str, Any] = {"name": Path(path).name, "policy": None, "task": None, "seed": None,
                           "outcome": "damaged", "failure": None, "steps": None, "interventions_by_rule": {},
                           "clip_minor": None, "error": None}
    try:
        ep = open_episode(path)
        m = ep.manifest
        src, out = dict(m.get("source") or {}), dict(m.get("outcome") or {})
        seed = src.get("seed")
        row.update(policy=src.get("policy"), task=ep.task or None, seed=int(seed) if isinstance(seed, int) else None,
                   failure=out.get("failure_class"), steps=out.get("steps", len(ep)),
                   interventions_by_rule={str(k): int(v) for k, v in (out.get("interventions_by_rule") or {}).items()},
                   clip_minor=out.get("clip_minor"))
        row["outcome"] = (outcome_word(bool(out.get("success")), out.get("failure_class"), out.get("stopped"))
                          if ep.complete else "interrupted")
    except Exception as e:  # a damaged recording is listed as such, never raised
        row["error"] = f"{type(e).__name__}: {e}" if not str(e).startswith("episode") else str(e)
    return row


_SERVICES: "weakref.WeakKeyDictionary[Any, RolloutService]" = weakref.WeakKeyDictionary()
_SERVICES_LOCK = threading.Lock()


def service_for(session: Any, record_root: str | Path | None = None) -> RolloutService:
    """The RolloutService of ``session`` (created on first use; one per Session): policies are
    looked up by ``session.policy_source(name)`` (a checkpoint folder or a ``ws://`` server; else
    ``session.policy_entry(name).path``), recorded episodes registered with
    ``session.add_episodes(folder, confine=False)`` (outside the data roots, like the ones given at
    start-up). Rollouts record under ``record_root``, else the Session's recordings root
    (``session.recordings_path()``: ``serve --recordings``); the episodes already there are
    registered and listed when the service is created (:meth:`RolloutService.load_recorded`). The
    service holds the Session weakly, so a dropped Session frees its service."""
    ref = weakref.ref(session)

    def policy_path(name: str) -> Path | str:
        s = ref()
        source = getattr(s, "policy_source", None)  # a checkpoint folder, or a policy server's ws:// address
        return source(name) if source is not None else s.policy_entry(name).path

    def register(folder: Path) -> list[str]:
        return ref().add_episodes(folder, confine=False)

    with _SERVICES_LOCK:
        svc = _SERVICES.get(session)
        if svc is None:
            root = record_root if record_root is not None else session.recordings_path()
            svc = _SERVICES[session] = RolloutService(policy_path, register, root)
            for row in svc.load_recorded():
                if row.get("error"):
                    session.messages.append(f"damaged recording {row['name']!r}: {row['error']}")
        return svc


def close_service(session: Any) -> None:
    """Stop ``session``'s live rollout (if one was ever started) and release its service."""
    with _SERVICES_LOCK:
        svc = _SERVICES.pop(session, None)
    if svc is not None:
        svc.close()
