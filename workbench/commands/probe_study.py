"""``workbench probe-study``: the counterfactual probes over a whole dataset, one resumable unit per episode.

Job folder (``--out DIR``)::

    DIR/probe_study.json            the job: policy, episode root, probes, options (fixed for --resume)
    DIR/units/<probe>/<episode>.json one finished unit: the probe's result on that episode
    DIR/aggregate.json              per-episode and dataset figures (written at the end of every run)
    DIR/probe_study.png             the plot (``--plot`` names another .png or .svg)

A unit is one (probe, episode): the probe's batched pass over the episode's frames
(``probes.run_depth_edit`` / ``probes.run_deletion`` on that episode alone). Every finished unit is
written at once, atomically (temporary name, fsync, rename: ``stereopatch.study.cells.write_json``,
as the study runner writes its markers), so a job killed at any moment loses only the units in
flight. A re-run with ``--resume`` skips the finished units; a unit file that does not parse, does
not hold the unit it is named for, or whose numbers do not fit it (all NaN, fewer values than the
frames it reports: :func:`check_unit`) is reported and redone. The aggregate is always recomputed
from the unit files, so it never depends on which run computed which unit.

Units run in this process (default) or, with ``--ray-address``, as Ray tasks (``local``: an
embedded Ray instance on 127.0.0.1 that the job starts and stops, ``stereopatch.core.raynet``, as
``stereopatch study run`` and ``stereopatch eval --ray-address`` do; ``HOST:PORT``: a running
cluster). Results do not depend on where a unit ran.

Aggregation (docs/diagnostics.md, *Probe studies*). Depth edit: an episode's slope is the mean of
its frames' slopes (as ``workbench depth-edit`` on that episode reports it); the dataset slope is the
mean over all frames of all episodes (every frame weighs the same), with two seeded percentile
bootstrap 95% intervals: over frames (frames resampled) and over episodes (episodes resampled with
all their frames: the interval when episodes, not frames, are the independent draws). The same
for the control region. Deletion: a frame's ``auc_X`` is the mean of its curve ``delta_X(k)`` over
``k = 1..K``; an episode's is the mean over its frames; the dataset's the mean over all frames, with
the same two intervals, per modality (depth, RGB) and ranking (attention, random, saliency).
"""

from __future__ import annotations

import fcntl
import math
import re
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterator, Literal, Optional, Sequence

import numpy as np

from stereopatch.core.jsonsafe import jsonable

from workbench.diagnostics.contract import Capability, require

from .common import DiagnosticsInputError, episodes_under, guarded, open_policy

PROBES = ("depth-edit", "deletion")
# what each probe needs of the policy (as probes.run_depth_edit / run_deletion check it)
NEEDS = {"depth-edit": (Capability.BATCHED, Capability.SUPPORT),
         "deletion": (Capability.SALIENCY, Capability.BATCHED, Capability.SUPPORT)}
JOB_FILE = "probe_study.json"
AGGREGATE = "aggregate.json"


class ProbeStudyError(ValueError):
    """The job cannot run as asked (bad input, a folder holding another job, --resume missing)."""


# ----------------------------------------------------------------------------------------------
# units


def probes_of(probe: str) -> list[str]:
    """``depth-edit``, ``deletion`` or ``both`` -> the probes to run."""
    p = str(probe).strip().lower()
    if p == "both":
        return list(PROBES)
    if p not in PROBES:
        raise ProbeStudyError(f"unknown probe {probe!r}; known: depth-edit, deletion, both")
    return [p]


def unit_path(root: Path, probe: str, episode: str) -> Path:
    """Where the unit (probe, episode) is kept; nested episode names become ``a__b``."""
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", episode.replace("/", "__"))
    return Path(root) / "units" / probe / f"{safe}.json"


def run_unit(policy: Any, episode: Any, probe: str, options: dict[str, Any]) -> dict[str, Any]:
    """One unit: ``probe`` on the one ``episode`` (a ``NamedEpisode``) -> a JSON-safe dict."""
    from workbench.diagnostics.probes import run_deletion, run_depth_edit

    t0 = time.perf_counter()
    o = options
    if probe == "depth-edit":
        res = run_depth_edit(policy, [episode], region=o["region"], h_mm=o["h_mm"], readout=o["readout"], k=o["k"],
                             seed=o["seed"], n_boot=o["n_boot"], per_episode=o["per_episode"], steps=o["steps"])
        out = res.to_dict()
    else:
        res = run_deletion(policy, [episode], block=o["block"], k_max=o["k_max"], n_random=o["n_random"],
                           k_actions=o["k"], seed=o["seed"], steps=o["steps"])
        out = res.to_dict()
        # per frame: the area under each curve (the curve's mean over k), for the dataset intervals
        out["frame_auc"] = {m: {n: [float(x) for x in np.asarray(c, np.float64).mean(1)] for n, c in cs.items()}
                            for m, cs in res.frame_curves.items()}
    return {"unit": f"{probe}:{episode.name}", "probe": probe, "episode": episode.name,
            "wall_s": round(time.perf_counter() - t0, 3), "result": jsonable(out, what=f"{probe} result")}


def check_unit(d: Any, probe: str, episode: str) -> str | None:
    """Why the stored unit ``d`` is not a finished (probe, episode) unit, or None when it is. Besides
    its shape, its numbers must agree with it: one value per frame it reports, one curve point per
    deletion size, and not all of a list NaN (``null``); a unit whose numbers are all NaN is damage
    (a torn or hand-edited file), not a result, and is redone."""
    if not isinstance(d, dict):
        return "not a JSON object"
    if d.get("unit") != f"{probe}:{episode}" or d.get("probe") != probe or d.get("episode") != episode:
        return f"it holds unit {d.get('unit')!r}"
    r = d.get("result")
    if not isinstance(r, dict):
        return "no result"
    fr = r.get("frames")
    if not isinstance(fr, list) or not fr or not all(isinstance(f, dict) for f in fr):
        return "no frames"
    if probe == "depth-edit":
        if not all("slope" in f and "control_slope" in f for f in fr):
            return "no per-frame slopes"
        for key in ("slope", "control_slope"):
            why = _numbers([f[key] for f in fr], len(fr), f"per-frame {key}s")
            if why:
                return why
        return None
    fa = r.get("frame_auc")
    if not isinstance(fa, dict) or "depth" not in fa or not isinstance(r.get("curves"), dict):
        return "no per-frame areas"
    ks = r.get("k")
    if not isinstance(ks, list) or not ks or not all(_is_int(k) and k >= 1 for k in ks):
        return "no deletion sizes k"
    for mod, ranks in fa.items():
        if not isinstance(ranks, dict) or not ranks:
            return f"no {mod} areas"
        for name, vals in ranks.items():
            why = _numbers(vals, len(fr), f"{mod} {name} areas")
            if why:
                return why
        curves = r.get("curves" if mod == "depth" else f"{mod}_curves")
        if not isinstance(curves, dict) or set(curves) != set(ranks):
            return f"{mod} curves do not match its areas"
        for name, c in curves.items():
            why = _numbers(c, len(ks), f"{mod} {name} curve", "deletion sizes")
            if why:
                return why
    return None


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _numbers(vals: Any, n: int, what: str, per: str = "frames") -> str | None:
    """Why ``vals`` is not ``n`` numbers (``null`` allowed) with at least one finite, or None."""
    if not isinstance(vals, list):
        return f"{what}: not a list"
    if len(vals) != n:
        return f"{what}: {len(vals)} values for {n} {per}"
    if any(v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))) for v in vals):
        return f"{what}: not numbers"
    if not any(v is not None and math.isfinite(v) for v in vals):
        return f"{what}: all NaN"
    return None


def read_unit(path: Path, probe: str, episode: str) -> tuple[dict[str, Any] | None, str | None]:
    """``(unit, None)`` for a finished unit file, ``(None, why)`` for a corrupt one, ``(None, None)``
    when there is none."""
    import json

    if not path.is_file():
        return None, None
    try:
        d = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        return None, f"unreadable ({type(e).__name__})"
    why = check_unit(d, probe, episode)
    return (d, None) if why is None else (None, why)


# ----------------------------------------------------------------------------------------------
# aggregation


def _boot_frames(values: np.ndarray, n_boot: int, seed: int) -> list[float | None]:
    from workbench.diagnostics.probes import bootstrap_mean_ci

    lo, hi = bootstrap_mean_ci(values, n_boot=n_boot, seed=seed)
    return [_f(lo), _f(hi)]


def bootstrap_episodes_ci(groups: Sequence[np.ndarray], *, n_boot: int = 2000, seed: int = 0) -> list[float | None]:
    """Seeded percentile-bootstrap 95% interval of the mean over all frames when whole episodes
    (``groups``: each episode's frame values) are resampled with replacement."""
    groups = [np.asarray(g, np.float64) for g in groups if np.asarray(g).size]
    if not groups:
        return [None, None]
    sums = np.array([g.sum() for g in groups])
    counts = np.array([g.size for g in groups], np.float64)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(groups), size=(int(n_boot), len(groups)))
    boots = sums[idx].sum(1) / counts[idx].sum(1)
    return [_f(float(np.percentile(boots, 2.5))), _f(float(np.percentile(boots, 97.5)))]


def _f(x: Any) -> float | None:
    return None if x is None or not math.isfinite(float(x)) else float(x)


def _summary(groups: list[np.ndarray], n_boot: int, seed: int) -> dict[str, Any]:
    allv = np.concatenate(groups) if groups else np.zeros(0)
    return {"mean": _f(allv.mean()) if allv.size else None, "frames": int(allv.size),
            "ci95_frames": _boot_frames(allv, n_boot, seed), "ci95_episodes": bootstrap_episodes_ci(groups, n_boot=n_boot,
                                                                                                 seed=seed)}


def _values(xs: Sequence[Any]) -> np.ndarray:
    return np.asarray([np.nan if x is None else float(x) for x in xs], np.float64)


def aggregate_depth_edit(units: Sequence[dict[str, Any]], *, n_boot: int = 2000, seed: int = 0) -> dict[str, Any]:
    """Per-episode slopes and the dataset slope (mean over frames) with intervals over frames and
    over episodes, target and control (module docstring). Frames without a slope are left out."""
    eps, tg, cg, readouts = [], [], [], {}
    for u in units:
        r = u["result"]
        s = _values([f["slope"] for f in r["frames"]])
        c = _values([f["control_slope"] for f in r["frames"]])
        s, c = s[np.isfinite(s)], c[np.isfinite(c)]
        tg.append(s)
        cg.append(c)
        readouts[r.get("readout")] = readouts.get(r.get("readout"), 0) + 1
        eps.append({"episode": u["episode"], "frames": len(r["frames"]), "readout": r.get("readout"),
                    "slope": _f(s.mean()) if s.size else None, "slope_ci95": r.get("slope_ci95"),
                    "control_slope": _f(c.mean()) if c.size else None,
                    "control_slope_ci95": r.get("control_slope_ci95"), "geometric_slope": r.get("geometric_slope")})
    t, c = _summary(tg, n_boot, seed), _summary(cg, n_boot, seed)
    geo = [e["geometric_slope"] for e in eps if e["geometric_slope"] is not None]
    return {"episodes": eps, "frames": t["frames"], "slope": t["mean"], "slope_ci95_frames": t["ci95_frames"],
            "slope_ci95_episodes": t["ci95_episodes"], "control_slope": c["mean"],
            "control_slope_ci95_frames": c["ci95_frames"], "control_slope_ci95_episodes": c["ci95_episodes"],
            "geometric_slope": _f(float(np.mean(geo))) if geo else None, "readouts": readouts,
            "h_mm": units[0]["result"].get("h_mm") if units else None}


def aggregate_deletion(units: Sequence[dict[str, Any]], *, n_boot: int = 2000, seed: int = 0) -> dict[str, Any]:
    """Per-episode and dataset areas ``auc`` per modality and ranking (mean over frames) with
    intervals over frames and over episodes, and the dataset's mean curves."""
    eps = []
    groups: dict[str, dict[str, list[np.ndarray]]] = {}
    curves: dict[str, dict[str, list[tuple[int, list[float]]]]] = {}
    for u in units:
        r = u["result"]
        e_auc: dict[str, dict[str, float | None]] = {}
        for mod, ranks in r["frame_auc"].items():
            e_auc[mod] = {}
            for name, vals in ranks.items():
                v = _values(vals)
                v = v[np.isfinite(v)]
                groups.setdefault(mod, {}).setdefault(name, []).append(v)
                e_auc[mod][name] = _f(v.mean()) if v.size else None
        for mod_key, mod in (("curves", "depth"), ("rgb_curves", "rgb")):
            for name, cv in (r.get(mod_key) or {}).items():
                curves.setdefault(mod, {}).setdefault(name, []).append((len(r["frames"]), cv))
        eps.append({"episode": u["episode"], "frames": len(r["frames"]), "auc": e_auc})
    auc = {m: {n: _summary(g, n_boot, seed) for n, g in rs.items()} for m, rs in groups.items()}
    mean_curves = {}
    for m, rs in curves.items():
        mean_curves[m] = {}
        for n, items in rs.items():  # frame-weighted: each episode's curve is the mean over its frames
            w = np.array([k for k, _ in items], np.float64)
            c = np.array([_values(cv) for _, cv in items])
            mean_curves[m][n] = [_f(x) for x in (w[:, None] * c).sum(0) / w.sum()]
    k = units[0]["result"].get("k") if units else None
    return {"episodes": eps, "frames": int(sum(e["frames"] for e in eps)), "k": k, "auc": auc, "curves": mean_curves}


# ----------------------------------------------------------------------------------------------
# the plot


def save_plot(agg: dict[str, Any], path: str | Path) -> Path:
    """One panel per probe: per-episode slopes with the dataset slope and its interval (depth edit),
    the dataset's mean deletion curves (deletion). ``.png`` or ``.svg``."""
    path = Path(path)
    if path.suffix.lower() not in (".png", ".svg"):
        raise ProbeStudyError(f"--plot {str(path)!r} must end in .png or .svg")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover - exercised only without the extra
        raise ProbeStudyError("plots need matplotlib: pip install 'stereopatch-workbench[studies]'") from None
    panels = [p for p in ("depth_edit", "deletion") if agg.get(p)]
    fig, axes = plt.subplots(1, max(1, len(panels)), figsize=(6.2 * max(1, len(panels)), 4.4), squeeze=False)
    for ax, p in zip(axes[0], panels):
        a = agg[p]
        if p == "depth_edit":
            names = [e["episode"] for e in a["episodes"]]
            x = np.arange(len(names))
            for off, key, ci, label, col in ((-0.12, "slope", "slope_ci95", "target", "tab:blue"),
                                             (0.12, "control_slope", "control_slope_ci95", "control", "tab:gray")):
                y = np.array([np.nan if e[key] is None else e[key] for e in a["episodes"]])
                lo = np.array([np.nan if not e[ci] or e[ci][0] is None else e[ci][0] for e in a["episodes"]])
                hi = np.array([np.nan if not e[ci] or e[ci][1] is None else e[ci][1] for e in a["episodes"]])
                ax.errorbar(x + off, y, yerr=[np.maximum(0, y - lo), np.maximum(0, hi - y)], fmt="o", color=col,
                            capsize=3, label=f"{label} (episode, 95% CI over its frames)")
                if a[key] is not None:
                    ax.axhline(a[key], color=col, lw=1)
                    band = a[f"{key}_ci95_episodes"]
                    if band[0] is not None:
                        ax.axhspan(band[0], band[1], color=col, alpha=0.15)
            if a.get("geometric_slope") is not None:
                ax.axhline(a["geometric_slope"], color="tab:red", ls="--", lw=1, label="geometric (reads metric height)")
            ax.set_xticks(x, names, rotation=45, ha="right", fontsize=7)
            ax.set_ylabel("slope (mm of action per mm of depth)")
            ax.set_title(f"depth edit: dataset slope {a['slope']:+.3f} over {a['frames']} frames"
                         if a["slope"] is not None else "depth edit")
        else:
            ks = a.get("k") or []
            for mod, style in (("depth", "-"), ("rgb", "--")):
                for name, col in (("attention", "tab:orange"), ("saliency", "tab:green"), ("random", "tab:gray")):
                    c = (a["curves"].get(mod) or {}).get(name)
                    if c:
                        ax.plot(ks[:len(c)], [np.nan if v is None else v for v in c], style, color=col,
                                label=f"{mod} {name}")
            ax.set_xticks(ks)
            ax.set_xlabel("deleted cells k")
            ax.set_ylabel("action delta (RMS, normalised units)")
            ax.set_title(f"deletion curves over {a['frames']} frames")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------------------------
# the job


def _lock(root: Path):
    """An exclusive lock on the job folder: two runs never work on one job at once."""
    f = open(root / ".lock", "a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        raise ProbeStudyError(f"{root} is in use by another 'probe-study' run") from None
    return f


def prepare(root: Path, job: dict[str, Any], resume: bool) -> None:
    """Check the output folder against the job (:func:`check_folder`) and write ``probe_study.json``."""
    from stereopatch.study.cells import write_json

    check_folder(root, job, resume)
    write_json(root / JOB_FILE, job)


def check_folder(root: Path, job: dict[str, Any], resume: bool) -> None:
    """Whether ``root`` may hold this job: empty, or (with ``resume``) holding the same job."""
    from stereopatch.study.cells import read_json

    manifest = root / JOB_FILE
    if manifest.is_file():
        old = read_json(manifest, None)
        if not isinstance(old, dict):
            raise ProbeStudyError(f"{manifest} is unreadable; pick another --out")
        if not resume:
            raise ProbeStudyError(f"{root} already holds a probe study; pass --resume to continue it "
                                  "(finished units are kept) or pick another --out")
        diff = [k for k in ("policy", "episodes", "probes", "options") if old.get(k) != job.get(k)]
        if diff:
            raise ProbeStudyError(f"{root} holds a probe study with other {', '.join(diff)}; "
                                  "--resume continues it only with the same ones (or pick another --out)")
    elif root.exists() and any(not p.name.startswith(".") for p in root.iterdir()):
        raise ProbeStudyError(f"{root} is not empty and holds no probe study; pick another --out")


def _progress(total: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc="probe-study units", unit="unit", disable=not enabled, file=sys.stderr,
                leave=True)


_WORKER: dict[str, Any] = {}  # per Ray worker process: the policy of the last job


def _unit_task(policy_path: str, device: str, ep_path: str, name: str, probe: str,
               options: dict[str, Any]) -> dict[str, Any]:
    import torch

    from stereopatch.data.store import open_episode

    from ..episodes import NamedEpisode

    torch.set_num_threads(1)
    key = (policy_path, device)
    if _WORKER.get("key") != key:
        _WORKER.update(key=key, policy=open_policy(policy_path, device).policy)
    return run_unit(_WORKER["policy"], NamedEpisode(open_episode(ep_path), name), probe, options)


def _serial(pol: Any, todo: list[tuple[str, str, Path]], options: dict[str, Any]
            ) -> Iterator[tuple[tuple[str, str, Path], dict[str, Any] | None, str | None]]:
    from stereopatch.data.store import open_episode

    from ..episodes import NamedEpisode

    for u in todo:
        probe, name, path = u
        try:
            yield u, run_unit(pol, NamedEpisode(open_episode(path), name), probe, options), None
        except (ValueError, IndexError, KeyError) as e:  # the probe cannot run on this episode
            yield u, None, f"{type(e).__name__}: {e}"


def _on_ray(policy_path: str, device: str, todo: list[tuple[str, str, Path]], options: dict[str, Any]
            ) -> Iterator[tuple[tuple[str, str, Path], dict[str, Any] | None, str | None]]:
    """The units as Ray tasks (Ray initialised by the caller), results as they finish."""
    import ray

    pending: dict[Any, tuple[str, str, Path]] = {}
    try:
        fn = ray.remote(num_cpus=1, max_retries=1)(_unit_task)
        limit = max(1, int(ray.cluster_resources().get("CPU", 1)) * 2)
        queue = list(todo)
        while queue or pending:
            while queue and len(pending) < limit:
                probe, name, path = u = queue.pop(0)
                pending[fn.remote(policy_path, device, str(path), name, probe, options)] = u
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                u = pending.pop(ref)
                try:
                    yield u, ray.get(ref), None
                except Exception as e:  # noqa: BLE001 - the task raised or its worker died: the unit failed
                    cause = getattr(e, "cause", None) or e
                    yield u, None, f"{type(cause).__name__}: {cause}".splitlines()[0][:500]
    finally:
        for ref in pending:  # stopped early (an error, a closed generator)
            ray.cancel(ref, force=True)


def run_probe_study(policy: str, episodes: str, out: str, *, probe: str = "both", resume: bool = False,
                    ray_address: Optional[str] = None, device: str = "cpu", options: dict[str, Any] | None = None,
                    plot: Optional[str] = None, progress: bool = True,
                    log: Callable[[str], None] = lambda s: print(s, file=sys.stderr)) -> dict[str, Any]:
    """Run every unfinished unit of the job, then write the aggregate and the plot; returns the
    aggregate (``failed`` lists units that raised; ``skipped`` / ``redone`` count finished and
    corrupt units found)."""
    from stereopatch.study.cells import write_json

    probes = probes_of(probe)
    from stereopatch.remote import is_remote

    remote = is_remote(policy)
    if not remote and not Path(policy).is_dir():
        raise ProbeStudyError(f"policy checkpoint {policy!r} does not exist")
    eps = episodes_under(episodes)
    opts = dict(DEFAULT_OPTIONS, **(options or {}))
    bad = sorted(set(opts) - set(DEFAULT_OPTIONS))
    if bad:
        raise ProbeStudyError(f"unknown options {bad}; known: {sorted(DEFAULT_OPTIONS)}")
    if plot is not None and Path(plot).suffix.lower() not in (".png", ".svg"):
        raise ProbeStudyError(f"--plot {plot!r} must end in .png or .svg")
    pol = open_policy(policy, device).policy  # a capability the probes need and the policy lacks: one line,
    for p in probes:                          # before anything is written
        require(pol, *NEEDS[p])
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    lock = _lock(root)
    t0 = time.perf_counter()
    try:
        job = {"policy": str(policy) if remote else str(Path(policy).resolve()),
               "episodes": str(Path(episodes).resolve()), "probes": probes, "options": jsonable(opts, what="options")}
        check_folder(root, job, resume)
        todo, skipped, redone = [], 0, []
        for p in probes:
            for name, path in eps:
                d, why = read_unit(unit_path(root, p, name), p, name)
                if d is not None:
                    skipped += 1
                    continue
                if why is not None:
                    log(f"probe-study: unit {p}:{name} is corrupt ({why}): redoing it")
                    redone.append(f"{p}:{name}")
                todo.append((p, name, path))
        failed: list[dict[str, str]] = []
        ray_info: dict[str, Any] = {}
        info = None
        if todo and ray_address is not None:  # connect (or start) first: a bad address changes nothing here
            from stereopatch.core.raynet import init_ray

            info = init_ray(None if ray_address == "local" else ray_address)
            ray_info = {k: info[k] for k in ("address", "embedded")}
        try:
            prepare(root, job, resume)
            if todo:
                bar = _progress(len(todo), progress)
                runs = _serial(pol, todo, opts) if info is None else _on_ray(policy, device, todo, opts)
                try:
                    for (p, name, _), unit, err in runs:
                        if unit is not None:
                            write_json(unit_path(root, p, name), unit)  # committed as soon as it is finished
                        else:
                            failed.append({"unit": f"{p}:{name}", "error": err or "unknown error"})
                            log(f"probe-study: unit {p}:{name} failed: {err}")
                        bar.update(1)
                finally:
                    bar.close()
        finally:
            if info is not None:
                from stereopatch.core.raynet import shutdown_ray

                shutdown_ray(info)  # the instance this job started (or its connection)
        agg = aggregate(root, probes, [n for n, _ in eps], opts)
        agg.update(skipped=skipped, redone=redone, failed=failed, ran=len(todo) - len(failed),
                   wall_s=round(time.perf_counter() - t0, 3), ray=ray_info or None)
        target = Path(plot) if plot else root / "probe_study.png"
        agg["plot"] = str(save_plot(agg, target)) if any(agg.get(k) for k in ("depth_edit", "deletion")) else None
        write_json(root / AGGREGATE, agg)
        return agg
    finally:
        lock.close()


DEFAULT_OPTIONS: dict[str, Any] = {
    "region": "auto", "h_mm": [-30.0, -20.0, -10.0, 0.0, 10.0, 20.0, 30.0], "readout": "auto", "k": 10,
    "per_episode": 4, "seed": 0, "n_boot": 2000, "steps": None, "block": 0, "k_max": 10, "n_random": 3,
}


def aggregate(root: Path, probes: Sequence[str], episodes: Sequence[str], options: dict[str, Any]) -> dict[str, Any]:
    """The aggregate of the finished unit files under ``root`` (units missing or corrupt are left out
    and counted in ``missing``)."""
    out: dict[str, Any] = {"command": "probe-study", "probes": list(probes), "episodes_total": len(episodes)}
    for p in probes:
        units, missing = [], []
        for name in episodes:
            d, _ = read_unit(unit_path(root, p, name), p, name)
            (units.append(d) if d is not None else missing.append(name))
        key = p.replace("-", "_")
        fn = aggregate_depth_edit if p == "depth-edit" else aggregate_deletion
        out[key] = fn(units, n_boot=int(options["n_boot"]), seed=int(options["seed"])) if units else None
        if out[key] is not None:
            out[key]["missing"] = missing
    return out


# ----------------------------------------------------------------------------------------------
# command line


def probe_study(policy: str, episodes: str, out: str, probe: str = "both", resume: bool = False,
                ray_address: Optional[str] = None, region: str = "auto",
                h_mm: tuple[float, ...] = (-30.0, -20.0, -10.0, 0.0, 10.0, 20.0, 30.0),
                readout: Literal["auto", "grasp_z", "z_mean"] = "auto", per_episode: int = 4, block: int = 0,
                k_max: int = 10, n_random: int = 3, k: int = 10, seed: int = 0, n_boot: int = 2000,
                steps: Optional[int] = None, device: str = "auto", plot: Optional[str] = None,
                progress: bool = True, json: bool = False) -> int:  # noqa: A002 - the flag is --json
    """The counterfactual probes over a whole dataset: one resumable unit per (probe, episode), each
    committed to --out as it finishes; then aggregate.json (per-episode slopes, the dataset slope with
    bootstrap 95% intervals over frames and over episodes; deletion areas likewise) and a plot.

    Args:
        policy: policy checkpoint folder.
        episodes: folder of recorded episodes (every episode under it is a unit).
        out: job folder (units/, aggregate.json, the plot).
        probe: depth-edit, deletion or both.
        resume: continue the job in --out: finished units are skipped, corrupt unit files redone.
        ray_address: run the units as Ray tasks: 'local' (an embedded Ray on 127.0.0.1, started and stopped by the job) or HOST:PORT of a cluster; default: in this process.
        region: depth edit: 'auto' (the target each episode records) or R0,C0,R1,C1 in patch cells.
        h_mm: depth edit: the edits in millimetres.
        readout: depth edit: grasp_z, z_mean or auto (per episode, as 'workbench depth-edit').
        per_episode: depth edit: approach frames per episode.
        block: deletion: fusion block whose attention ranks the cells.
        k_max: deletion: largest number of deleted cells K.
        n_random: deletion: random cell orders.
        k: leading chunk actions the readouts run over.
        seed: seed of the DP noise, the random orders and the bootstraps.
        n_boot: bootstrap resamples for the 95% intervals.
        steps: DDIM step count (DP; default: the policy's).
        device: auto, cpu, cuda, cuda:N or mps (auto: the first GPU when torch sees one).
        plot: the plot file (.png or .svg); default --out/probe_study.png.
        progress: show a progress bar on stderr.
        json: print the aggregate as one JSON object instead of the text report.
    """
    import json as _json

    from stereopatch.core.device import resolve_device

    @guarded("probe-study")
    def run() -> int:
        if len(set(h_mm)) < 2 or not all(math.isfinite(h) for h in h_mm):
            raise DiagnosticsInputError(f"--h-mm needs at least two different finite values, got {list(h_mm)}")
        for flag, v in (("--per-episode", per_episode), ("--k-max", k_max), ("--k", k), ("--n-boot", n_boot)):
            if v < 1:
                raise DiagnosticsInputError(f"{flag} must be at least 1, got {v}")
        if n_random < 0:
            raise DiagnosticsInputError(f"--n-random must be at least 0, got {n_random}")
        probes_of(probe)
        dev = str(resolve_device(device))
        try:
            agg = run_probe_study(policy, episodes, out, probe=probe, resume=resume, ray_address=ray_address,
                                  device=dev, plot=plot, progress=progress,
                                  options={"region": region, "h_mm": [float(h) for h in h_mm], "readout": readout,
                                           "k": k, "per_episode": per_episode, "seed": seed, "n_boot": n_boot,
                                           "steps": steps, "block": block, "k_max": k_max, "n_random": n_random})
        except Exception as e:
            from stereopatch.core.raynet import RayConnectError

            if isinstance(e, RayConnectError):
                raise DiagnosticsInputError(str(e)) from None
            raise
        if json:
            print(_json.dumps(agg, allow_nan=False))
        else:
            _report(agg, out)
        return 1 if agg["failed"] else 0

    return run()


def _report(agg: dict[str, Any], out: str) -> None:
    def f(x: Any, fmt: str = "+.3f") -> str:
        return "n/a" if x is None else format(x, fmt)

    print(f"probe study in {out}: {agg['ran']} units run, {agg['skipped']} finished before, "
          f"{len(agg['redone'])} redone, {len(agg['failed'])} failed")
    d = agg.get("depth_edit")
    if d:
        ci, ce = d["slope_ci95_frames"], d["slope_ci95_episodes"]
        print(f"  depth edit over {len(d['episodes'])} episodes, {d['frames']} frames: slope {f(d['slope'])} mm/mm "
              f"(95% CI over frames [{f(ci[0])}, {f(ci[1])}], over episodes [{f(ce[0])}, {f(ce[1])}]), "
              f"control {f(d['control_slope'])}")
    e = agg.get("deletion")
    if e:
        for mod in ("depth", "rgb"):
            a = e["auc"].get(mod) or {}
            print(f"  deletion {mod:<5} auc attention {f((a.get('attention') or {}).get('mean'), '.4f')}  "
                  f"random {f((a.get('random') or {}).get('mean'), '.4f')}  "
                  f"saliency {f((a.get('saliency') or {}).get('mean'), '.4f')}  ({e['frames']} frames)")
    if agg.get("plot"):
        print(f"  plot: {agg['plot']}")
    for u in agg["failed"]:
        print(f"  failed: {u['unit']}: {u['error']}")
