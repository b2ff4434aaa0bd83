"""Less work per control step in closed loop: what reusing the chunk between inferences and caching the
encoder features of unchanged frames buy, in live simulator rollouts of a bundled policy.

    .venv/bin/python bench/closed_loop_reuse.py [--quick] [--episodes N] [--policy DIR] [--task T] [--threads 1]
                                                [--modes ensemble,queue] [--head-precision bfloat16]

The bundled ``stereopatch_act`` (chunk 10, ``n_action_steps`` 5, temporal ensembling k = 0.01) runs
``--episodes`` episodes of ``stack_extract`` (reset seeds 100000 + i, the bundled evaluation's) in
each executor mode (``stereopatch.core.executor.ChunkExecutor``):

- ``ensemble``: the policy's default, one inference every control step;
- ``queue_N``: the chunk reused for N steps (receding horizon), one inference every N steps, for
  N = the config's ``n_action_steps`` and N = the whole chunk.

Per mode: success k/n with its Wilson 95% interval, inferences per step, model ms per step, and the
whole ``act`` call per step (p50). For caching, every inference's RGB and depth frames are digested
as ``FeatureMemo`` keys them (``stereopatch.encoders.memo.input_digest``) and looked up among the
episode's earlier frames: ``unchanged_frame_fraction`` is the share of encoder inputs a memo would
have answered, ``digest_ms_p50`` what the lookup costs per frame. Actions are never changed by the
memo (it returns the encoder's own outputs), so its saving is that share of the encoder time
(``encoder_ms_per_inference``; for the paper preset scale by its encoder ms, bench/vs_lerobot.py).
``--head-precision bfloat16`` runs the policy with that option (``Policy.set_head_precision``): its
closed-loop success against the float32 run's. Prints ONE JSON line, with ``load_before`` /
``load_after``. ``--quick``: 10 episodes per mode.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def load() -> float:
    return round(os.getloadavg()[0], 2)


class FrameLedger:
    """Digests of the frames that reached the encoders in one episode: how many were seen before."""

    def __init__(self):
        self.seen: set[str] = set()
        self.frames = self.repeats = 0
        self.digest_ms: list[float] = []

    def add(self, *arrays) -> None:
        import torch

        from stereopatch.encoders.memo import input_digest

        for a in arrays:
            t = time.perf_counter()
            d = input_digest(torch.from_numpy(np.ascontiguousarray(a)))
            self.digest_ms.append((time.perf_counter() - t) * 1e3)
            self.frames += 1
            self.repeats += d in self.seen
            self.seen.add(d)


def run_mode(policy, task: str, mode: str, n_steps: int | None, episodes: int, seed: int) -> dict:
    from stereopatch.envs import make_env
    from stereopatch.evaluation.controllers import PolicyController
    from stereopatch.evaluation.evaluate import episode_options, run_episode
    from stereopatch.evaluation.report import wilson_interval

    env = make_env(task)
    ctrl = PolicyController(policy, mode=mode, n_action_steps=n_steps)
    ctrl.check(env.spec)
    wins = steps = infers = 0
    model_ms = act_ms = 0.0
    act_each: list[float] = []
    enc_ms: list[float] = []
    frames = repeats = 0
    digest_ms: list[float] = []
    inner = ctrl.act

    def act(obs, info=None):
        a = inner(obs, info)
        d = ctrl.last
        act_each.append(d.act_ms)
        if d.replanned:
            ledger.add(obs.rgb, obs.depth)
            t = ctrl.executor.last_output.timing
            enc_ms.append(t.get("rgb_encoder", 0.0) + t.get("depth_encoder", 0.0))
        return a

    ctrl.act = act
    t0 = time.perf_counter()
    try:
        for i in range(episodes):
            ledger = FrameLedger()
            n0 = len(act_each)
            r = run_episode(env, ctrl, seed + i, episode_options(task, i))
            wins += bool(r.success)
            steps += len(act_each) - n0
            frames, repeats = frames + ledger.frames, repeats + ledger.repeats
            digest_ms += ledger.digest_ms
    finally:
        env.close()
    infers = len(enc_ms)
    lo, hi = wilson_interval(wins, episodes)
    return {"mode": mode, "n_action_steps": ctrl.executor.n_action_steps if mode == "queue" else None,
            "success": f"{wins}/{episodes}", "success_rate": wins / episodes, "success_ci95": [round(lo, 3), round(hi, 3)],
            "steps": steps, "inferences_per_step": round(infers / max(steps, 1), 3),
            "act_ms_per_step_p50": round(float(np.median(act_each)), 2),
            "act_ms_per_step_mean": round(float(np.mean(act_each)), 2),
            "encoder_ms_per_inference": round(float(np.median(enc_ms)), 2),
            "unchanged_frame_fraction": round(repeats / max(frames, 1), 4),
            "digest_ms_p50": round(float(np.median(digest_ms)), 3) if digest_ms else None,
            "wall_s": round(time.perf_counter() - t0, 1)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="10 episodes per mode")
    ap.add_argument("--episodes", type=int, default=None)
    ap.add_argument("--policy", default=str(ROOT / "sample_data" / "policies" / "stereopatch_act"))
    ap.add_argument("--task", default="stack_extract")
    ap.add_argument("--seed", type=int, default=100000)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--modes", default="ensemble,queue", help="ensemble and/or queue (queue: both chunk lengths)")
    ap.add_argument("--head-precision", default="float32", choices=("float32", "bfloat16"))
    a = ap.parse_args()
    out: dict = {"bench": "closed_loop_reuse", "load_before": load(), "threads": a.threads}
    import torch

    from stereopatch.checkpoint.store import load_policy

    torch.set_num_threads(a.threads)
    episodes = a.episodes or (10 if a.quick else 50)
    policy = load_policy(a.policy).set_head_precision(a.head_precision)
    chunk, n_cfg = int(policy.chunk), int(policy.cfg.n_action_steps)
    wanted = a.modes.split(",")
    modes = ([("ensemble", None)] if "ensemble" in wanted else []) + (
        [("queue", n_cfg)] + ([("queue", chunk)] if chunk != n_cfg else []) if "queue" in wanted else [])
    if not modes or set(wanted) - {"ensemble", "queue"}:
        raise SystemExit(f"--modes: a comma list of ensemble, queue; got {a.modes!r}")
    t0 = time.perf_counter()
    res = {(m if m == "ensemble" else f"queue_{n}"): run_mode(policy, a.task, m, n, episodes, a.seed) for m, n in modes}
    ens = res.get("ensemble")
    out.update(policy=Path(a.policy).name, task=a.task, episodes=episodes, chunk=chunk, head_precision=a.head_precision,
               modes=res, act_ms_per_step_ratio=None if ens is None else {
                   k: round(ens["act_ms_per_step_mean"] / v["act_ms_per_step_mean"], 2) for k, v in res.items()
                   if k != "ensemble"},
               unchanged_frame_fraction=next(iter(res.values()))["unchanged_frame_fraction"],
               wall_s=round(time.perf_counter() - t0, 1), load_after=load())
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
