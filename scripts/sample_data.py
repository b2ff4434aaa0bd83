"""Regenerate everything in ``sample_data/`` from scratch: seeded, reproducible, resumable.

    .venv/bin/python scripts/sample_data.py [--stage all|demos|episodes|robosuite|taskcheck|policies|eval|readme]
                                            [--only NAME]

Stages (each skips work that is already complete, so an interrupted run continues where it stopped):

1. ``demos``     scripted-expert demonstrations of stack_extract for training (build/demos/, not in git)
2. ``episodes``  a few recorded episodes of each task for the workbench (sample_data/episodes/<task>/)
   ``robosuite``  two small robosuite Lift episodes for the workbench (sample_data/robosuite/Lift/;
                 builds .venv-robosuite with scripts/robosuite_env.sh where they are missing)
   ``taskcheck`` linear probes: stack height from frozen RGB / depth features (task_check.json)
3. ``policies``  train the bundled policies (build/runs/<name>/, resumable), then copy the policy
                 checkpoint (weights, config, stats; no optimizer state) to sample_data/policies/<name>/
4. ``eval``      closed-loop evaluation of each bundled policy on unseen seeds -> eval.json / eval.md
5. ``readme``    sample_data/README.md with the exact commands, settings and measured wall times
                 (from what is already there: it runs nothing else, so ``--stage readme`` alone is cheap)

Wall times of every stage are recorded in sample_data/BUILD.json.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
BUILD = ROOT / "build"
SAMPLE = ROOT / "sample_data"

DEMOS = {"task": "stack_extract", "episodes": 200, "seed": 0}
SAMPLE_EPISODES = {"stack_extract": {"episodes": 5, "seed": 90_000}, "pick_place": {"episodes": 1, "seed": 90_000}}
COMMON = ["--batch-size", "32", "--state-noise", "0.01", "--ckpt-every", "1000", "--val-every", "500",
          "--threads", "1", "--seed", "0"]
POLICIES = {
    "stereopatch_act": ["--variant", "stereopatch", "--head", "act", "--steps", "4000"],
    "appearance_act": ["--variant", "appearance", "--head", "act", "--steps", "4000"],
    "patch_mlp_act": ["--variant", "patch_mlp", "--head", "act", "--steps", "4000"],
    "stereopatch_dp": ["--variant", "stereopatch", "--head", "dp", "--steps", "3000", "--dp-down-dims", "32", "64", "128"],
}
# robosuite's Lift at a size kept small for the repository (policies use 160 x 320 and 64 x 64)
ROBOSUITE_EPISODES = {"task": "robosuite/Lift", "episodes": 2, "seed": 90_000,
                      "env_kwargs": {"image_size": (80, 160), "wrist_size": (32, 32)}}
ROBOSUITE_OUT = SAMPLE / "robosuite" / "Lift"
EVAL = {"task": "stack_extract", "episodes": 50, "seed": 100_000}
POLICY_FILES = ("train_log.jsonl", "run.json")  # beside the inference-only checkpoint


def _run(cmd: list[str], log: Path | None = None) -> None:
    print("+", " ".join(cmd), flush=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    if log is None:
        subprocess.run(cmd, check=True, env=env)
    else:
        with open(log, "a") as f:
            subprocess.run(cmd, check=True, env=env, stdout=f, stderr=subprocess.STDOUT)


def _times() -> dict:
    p = SAMPLE / "BUILD.json"
    return json.loads(p.read_text()) if p.exists() else {}


def _record(stage: str, seconds: float, **extra) -> None:
    import fcntl

    SAMPLE.mkdir(exist_ok=True)
    BUILD.mkdir(exist_ok=True)
    with open(BUILD / ".build_json.lock", "w") as lock:  # parallel trainings record their times too
        fcntl.flock(lock, fcntl.LOCK_EX)
        t = _times()
        t[stage] = {"wall_s": round(seconds, 1), **extra}
        tmp = SAMPLE / "BUILD.json.tmp"
        tmp.write_text(json.dumps(t, indent=2) + "\n")
        os.replace(tmp, SAMPLE / "BUILD.json")


def _episodes_complete(folder: Path, n: int) -> bool:
    from stereopatch.data.episode import list_episodes, open_episode

    if not folder.exists():
        return False
    eps = list_episodes(folder)
    return len(eps) >= n and all(open_episode(p).complete for p in eps)


def stage_demos() -> None:
    out = BUILD / "demos" / DEMOS["task"]
    if _episodes_complete(out, DEMOS["episodes"]):
        print(f"demos: {out} complete")
        return
    t = time.perf_counter()
    _run([str(BIN / "stereopatch"), "collect", "--task", DEMOS["task"], "--episodes", str(DEMOS["episodes"]),
          "--out", str(out), "--seed", str(DEMOS["seed"]), "--overwrite"])
    _record("demos", time.perf_counter() - t, **DEMOS)


def stage_episodes() -> None:
    for task, spec in SAMPLE_EPISODES.items():
        out = SAMPLE / "episodes" / task
        if _episodes_complete(out, spec["episodes"]):
            print(f"episodes: {out} complete")
            continue
        t = time.perf_counter()
        _run([str(BIN / "stereopatch"), "collect", "--task", task, "--episodes", str(spec["episodes"]),
              "--out", str(out), "--seed", str(spec["seed"]), "--overwrite"])
        _record(f"episodes/{task}", time.perf_counter() - t, **spec)


def stage_robosuite() -> None:
    spec = ROBOSUITE_EPISODES
    if _episodes_complete(ROBOSUITE_OUT, spec["episodes"]):
        print(f"robosuite: {ROBOSUITE_OUT} complete")
        return
    _run(["bash", str(ROOT / "scripts" / "robosuite_env.sh")])  # idempotent: returns at once when built
    t = time.perf_counter()
    # the CLI has no image-size options: the collection's own function, as the CLI calls it
    _run([sys.executable, "-c", "from stereopatch.envs.collect import collect_episodes; "
          f"collect_episodes({spec['task']!r}, {spec['episodes']}, {str(ROBOSUITE_OUT)!r}, seed={spec['seed']}, "
          f"env_kwargs={spec['env_kwargs']!r}, overwrite=True)"])
    _record(spec["task"], time.perf_counter() - t, episodes=spec["episodes"], seed=spec["seed"])


def _robosuite_section() -> str:
    """sample_data/README.md's lines on the robosuite episodes, from their manifests."""
    spec, rows, size = ROBOSUITE_EPISODES, [], 0
    for m in sorted(ROBOSUITE_OUT.glob("episode_*/manifest.json")):
        man, ep = json.loads(m.read_text()), m.parent
        size += sum(f.stat().st_size for f in ep.rglob("*") if f.is_file())
        out = man.get("outcome") or {}
        ms = [k for k, v in (out.get("milestones") or {}).items() if v]
        what = "success" if out.get("success") else f"failed ({out.get('failure_class') or 'timeout'})"
        rows.append(f"| `{ep.parent.name}/{ep.name}` | {out.get('seed')} | {out.get('steps')} | {what}"
                    + (f" ({', '.join(ms)})" if ms else "") + " |")
    if not rows:
        return ""
    (h, w), (wh, ww) = spec["env_kwargs"]["image_size"], spec["env_kwargs"]["wrist_size"]
    return f"""## robosuite episodes (`robosuite/Lift/`, in git)

{len(rows)} scripted-expert episodes of robosuite 1.5.2's Lift (Panda arm, OSC_POSE controller;
[docs/simulator.md](../docs/simulator.md#robosuite)), recorded from the project's environment
(robosuite itself runs in a `.venv-robosuite` child process) and kept small for the repository: the
scene camera `agentview` at {h} x {w} with metric depth and the eye-in-hand wrist view at {wh} x {ww}
(policies use 160 x 320 and 64 x 64; record those with `stereopatch collect --task robosuite/Lift`);
{size / len(rows) / 1e3:.0f} KB per episode. `workbench serve` (`make run`) lists them beside `episodes/*`.
Stage **robosuite** (`--stage robosuite`) makes them with `bash scripts/robosuite_env.sh` and

```python
from stereopatch.envs.collect import collect_episodes
collect_episodes({spec['task']!r}, {spec['episodes']}, 'sample_data/robosuite/Lift', seed={spec['seed']},
                 env_kwargs={{'image_size': {(h, w)}, 'wrist_size': {(wh, ww)}}})
```

| episode | seed | steps | outcome |
|---|---|---|---|
""" + "\n".join(rows) + "\n\n"


def _train_state(run: Path) -> int:
    p = run / "train_state.json"
    return int(json.loads(p.read_text())["step"]) if p.exists() else 0


def stage_policies(only: str | None) -> None:
    for name, args in POLICIES.items():
        if only and name != only:
            continue
        run = BUILD / "runs" / name
        steps = int(args[args.index("--steps") + 1])
        dst = SAMPLE / "policies" / name
        done = _train_state(run)
        if done < steps:
            t = time.perf_counter()
            cmd = [str(BIN / "stereopatch"), "train", "--data", str(BUILD / "demos" / DEMOS["task"]),
                   "--out", str(run), "--name", name, "--cache-dir", str(BUILD / "feature_cache"), *COMMON, *args]
            if done > 0:
                cmd.append("--resume")
            elif run.exists():
                shutil.rmtree(run)
            run.parent.mkdir(parents=True, exist_ok=True)
            _run(cmd, BUILD / "runs" / f"{name}.log")
            _record(f"train/{name}", time.perf_counter() - t + _times().get(f"train/{name}", {}).get("wall_s", 0),
                    steps=steps)
        if f"train/{name}" not in _times() and (run / "train_log.jsonl").exists():
            # trained by an earlier invocation: recover its wall time from the training log
            log = [json.loads(x) for x in (run / "train_log.jsonl").read_text().splitlines() if x.strip()]
            prev = [0] + [r["step"] for r in log]
            wall = sum((r["step"] - p) / max(r["steps_per_s"], 1e-9) for r, p in zip(log, prev))
            _record(f"train/{name}", wall, steps=steps, note="from train_log.jsonl")
        from stereopatch.checkpoint.store import load_policy, save_policy

        # inference-only weights (DP: the EMA copy) keep the bundled policies small
        save_policy(load_policy(run), dst, training_state=False)
        for f in POLICY_FILES:
            if (run / f).exists():
                shutil.copy2(run / f, dst / f)
        if (dst / "run.json").exists():  # it names its data relative to itself: rebase them to the copy
            from stereopatch.evaluation.results import relative_path, resolve_path

            r = json.loads((dst / "run.json").read_text())
            r["data"] = [relative_path(resolve_path(d, run / "run.json"), dst / "run.json") for d in r.get("data", [])]
            (dst / "run.json").write_text(json.dumps(r, indent=1))
        print(f"policies: {dst} ready")


def stage_eval(only: str | None) -> None:
    for name in POLICIES:
        if only and name != only:
            continue
        dst = SAMPLE / "policies" / name
        if not (dst / "model.safetensors").exists():
            print(f"eval: {name} not trained yet, skipped")
            continue
        if (dst / "eval.json").exists() and json.loads((dst / "eval.json").read_text()).get("episodes") == EVAL["episodes"]:
            print(f"eval: {dst}/eval.json present")
            continue
        t = time.perf_counter()
        _run([str(BIN / "stereopatch"), "eval", "--policy", str(dst), "--task", EVAL["task"], "--episodes",
              str(EVAL["episodes"]), "--seed", str(EVAL["seed"]), "--workers", "2", "--json", str(dst / "eval.json"),
              "--markdown", str(dst / "eval.md"), "--results", str(BUILD / "eval" / f"{name}.results.jsonl"),
              "--resume", "--quiet"])  # an interrupted evaluation continues where it stopped
        s = json.loads((dst / "eval.json").read_text())
        _record(f"eval/{name}", time.perf_counter() - t, success=s["success_str"])


def stage_taskcheck() -> None:
    out = SAMPLE / "task_check.json"
    if out.exists():
        print(f"taskcheck: {out} present")
        return
    t = time.perf_counter()
    _run([str(BIN / "stereopatch"), "task-check", "--task", "stack_extract", "--episodes", "600", "--seed", "50000",
          "--json", str(out), "--quiet"])
    _record("task_check", time.perf_counter() - t)


def stage_readme() -> None:
    times = _times()
    tc = json.loads((SAMPLE / "task_check.json").read_text()) if (SAMPLE / "task_check.json").exists() else None
    rows = []
    for name in POLICIES:
        p = SAMPLE / "policies" / name / "eval.json"
        if p.exists():
            s = json.loads(p.read_text())
            lo, hi = s["success_ci95"]
            rows.append(f"| `{name}` | {s['success_str']} | [{100 * lo:.1f}, {100 * hi:.1f}]% | "
                        + ", ".join(f"{k} {v}" for k, v in s["milestones_str"].items()) + " | "
                        + (", ".join(f"{k} {v}" for k, v in sorted(s["failures"].items())) or "-") + " |")
    text = f"""# Sample data

Everything here is produced by one seeded command from a fresh clone:

```bash
make sample-data          # = .venv/bin/python scripts/sample_data.py --stage all
```

It is resumable (each stage skips finished work; training continues from its last checkpoint) and
writes intermediate data to `build/` (not in git). Stages and settings:

1. **demos**: `stereopatch collect --task {DEMOS['task']} --episodes {DEMOS['episodes']} --seed {DEMOS['seed']}`
   (scripted expert with small noise) into `build/demos/`.
2. **episodes** (in git): """ + ", ".join(f"`{t}`: {s['episodes']} episode(s) from seed {s['seed']}"
                                            for t, s in SAMPLE_EPISODES.items()) + """ in `episodes/<task>/`.
3. **policies** (in git, `policies/<name>/`): `stereopatch train --data build/demos/stack_extract """ + " ".join(COMMON) + """` plus

""" + "\n".join(f"   - `{n}`: `{' '.join(a)}`" for n, a in POLICIES.items()) + f"""

4. **eval**: `stereopatch eval --policy sample_data/policies/<name> --task {EVAL['task']} --episodes {EVAL['episodes']} --seed {EVAL['seed']}`
   (seeds never used for training) -> `eval.json`, `eval.md` beside each policy.

""" + (f"""## Task check: is stack_extract height-ambiguous in RGB?

`stereopatch task-check --task stack_extract --episodes {tc['episodes']}`: linear probes (multinomial
logistic regression, held-out test split) from the frozen compact encoders' first-frame features to
the stack height (1-4 blocks); chance (majority class) is {100 * tc['chance_accuracy']:.1f}%.

| features | whole grid | 3x3 cells around the stack |
|---|---|---|
| RGB encoder | {100 * tc['rgb_probe']['test_accuracy']:.1f}% | {100 * tc['rgb_probe_local']['test_accuracy']:.1f}% |
| depth encoder | {100 * tc['depth_probe']['test_accuracy']:.1f}% | {100 * tc['depth_probe_local']['test_accuracy']:.1f}% |

The depth features hold the height (near-perfect where the stack is); the RGB features do little
better than chance. A linear read-out over the whole grid is weaker for depth because the stack's
cell moves with its location and the gripper's own depth varies.

""" if tc else "") + _robosuite_section() + f"""## Results (closed loop, {EVAL['task']}, {EVAL['episodes']} unseen seeds)

| policy | success | 95% Wilson CI | milestones | failures |
|---|---|---|---|---|
""" + "\n".join(rows) + """

## Wall time of each stage on the 2-core CPU that produced it

| stage | wall time (s) |
|---|---|
""" + "\n".join(f"| {k} | {v['wall_s']} |" for k, v in times.items()) + "\n"
    (SAMPLE / "README.md").write_text(text)
    print(f"wrote {SAMPLE / 'README.md'}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--stage", default="all",
                    choices=["all", "demos", "episodes", "robosuite", "taskcheck", "policies", "eval", "readme"])
    ap.add_argument("--only", default=None, help="only this policy (policies / eval stages)")
    ap.add_argument("--jobs", type=int, default=2, help="policies trained at the same time (one CPU thread each)")
    a = ap.parse_args()
    if a.only and a.only not in POLICIES:
        ap.error(f"--only: unknown policy {a.only!r}; known: {', '.join(POLICIES)}")
    if a.stage in ("all", "demos"):
        stage_demos()
    if a.stage in ("all", "episodes"):
        stage_episodes()
    if a.stage in ("all", "robosuite"):
        stage_robosuite()
    if a.stage in ("all", "taskcheck"):
        stage_taskcheck()
    if a.stage in ("all", "policies"):
        if a.only or a.jobs <= 1:
            stage_policies(a.only)
        else:  # one process per policy, `jobs` at a time (each trains on one thread)
            names, running = list(POLICIES), []
            while names or running:
                while names and len(running) < a.jobs:
                    n = names.pop(0)
                    running.append(subprocess.Popen([sys.executable, __file__, "--stage", "policies", "--only", n]))
                time.sleep(5)
                for p in [p for p in running if p.poll() is not None]:
                    running.remove(p)
                    if p.returncode:
                        raise SystemExit(f"training failed: {' '.join(p.args)} (exit {p.returncode})")
    if a.stage in ("all", "eval"):
        stage_eval(a.only)
    if a.stage in ("all", "readme"):
        stage_readme()


if __name__ == "__main__":
    main()
