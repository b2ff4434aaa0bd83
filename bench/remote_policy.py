"""Benchmark: a policy served over the policy server protocol vs the same policy in process.

    python bench/remote_policy.py [--quick] [--policy DIR] [--threads N]

Prints ONE JSON line:

- ``remote_overhead_ms_p50``: p50 of the remote round trip (``infer``, batch 1, through
  ``stereopatch_policy_server.client``) minus p50 of in-process inference of the same policy
  (the same adapter called directly; goal < 5 ms); the calls alternate, so both see the same load.
  ``transport_ms_p50`` is the paired figure: p50 over calls of (round trip - the server's own time);
  ``protocol_floor_ms_p50`` a ``reset`` round trip (the same thread wake-ups, no inference);
- ``swap_batch_speedup``: 16 observations looped (16 requests) vs batched (one request);
- ``attention_capture_ms_p50``: a ``capture`` round trip (per-layer, per-head attention);
- ``lerobot_act_infer_ms_p50``: a tiny LeRobot ACT (LeRobot's own classes, random weights, built by
  ``tests/lerobot/lerobot_tiny.py``) served from ``.venv-lerobot`` by
  ``stereopatch_policy_server.lerobot``, batch 1 (and ``lerobot_act_capture_ms_p50``); null with
  ``lerobot_act_skipped`` (the reason) when that environment or adapter is missing.

The policy is a bundled StereoPatch compact policy (``sample_data/policies/stereopatch_act``),
served by ``stereopatch.remote.serve_native`` in a child process (``python -m
stereopatch_policy_server``), loopback, no token. torch runs with ``--threads`` intra-op threads
(default 1) on both sides; the 1-minute load average before and after is recorded (other work on
the CPU skews every figure).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from stereopatch_policy_server import protocol as P  # noqa: E402
from stereopatch_policy_server.client import PolicyClient  # noqa: E402

LEROBOT_VENV = ROOT / ".venv-lerobot"
LEROBOT_BUILDER = ROOT / "tests" / "lerobot" / "lerobot_tiny.py"


def _p50(xs) -> float:
    return round(float(np.median(np.asarray(xs, np.float64))), 3)


def _obs(spec: dict, rng: np.random.Generator) -> dict:
    images = {c["name"]: rng.integers(0, 256, tuple(c["image_shape"]), dtype=np.uint8) for c in spec["cameras"]}
    depth = {c["name"]: (0.6 + 0.4 * rng.random(tuple(c["image_shape"][:2]))).astype(np.float32)
             for c in spec["cameras"] if c.get("has_depth")}
    return P.observation(images, rng.standard_normal(spec["state_dim"]), depth=depth)


def _start(python: str, factory: str, kwargs: dict, threads: int, timeout_s: float = 180.0
           ) -> tuple[subprocess.Popen, dict]:
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    p = subprocess.Popen([python, "-m", "stereopatch_policy_server", factory, "--kwargs", json.dumps(kwargs),
                          "--no-token", "--threads", str(threads)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, env=env, cwd=str(ROOT))
    t0 = time.monotonic()
    line = p.stdout.readline()
    if not line:
        p.wait(10)
        raise RuntimeError(f"the policy server did not start: {p.stderr.read().strip().splitlines()[-1:]}")
    if time.monotonic() - t0 > timeout_s:
        p.kill()
        raise RuntimeError("the policy server took too long to start")
    return p, json.loads(line)


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


def _lerobot(reps: int, threads: int) -> dict:
    """A tiny LeRobot ACT (LeRobot's own classes and processors, random weights: built by
    tests/lerobot/lerobot_tiny.py) served from .venv-lerobot by ``stereopatch_policy_server.lerobot``."""
    py = LEROBOT_VENV / "bin" / "python"
    if not py.exists():
        return {"lerobot_act_infer_ms_p50": None, "lerobot_act_skipped": f"no {LEROBOT_VENV.name} (scripts/lerobot_env.sh)"}
    if not LEROBOT_BUILDER.exists():
        return {"lerobot_act_infer_ms_p50": None, "lerobot_act_skipped": f"no {LEROBOT_BUILDER.relative_to(ROOT)}"}
    r = subprocess.run([str(py), "-c", "import stereopatch_policy_server.lerobot"], capture_output=True, text=True,
                       timeout=300)
    if r.returncode != 0:
        return {"lerobot_act_infer_ms_p50": None, "lerobot_act_skipped": "stereopatch_policy_server.lerobot does not "
                f"import in {LEROBOT_VENV.name}: {(r.stderr.strip().splitlines() or ['?'])[-1]}"}
    with tempfile.TemporaryDirectory(prefix="bench-lerobot-act-") as tmp:
        env = {**os.environ, "OMP_NUM_THREADS": str(threads), "HF_HUB_OFFLINE": "1"}
        r = subprocess.run([str(py), str(LEROBOT_BUILDER), "build", "act", tmp], capture_output=True, text=True,
                           timeout=600, env=env, cwd=str(ROOT))
        if r.returncode != 0:
            return {"lerobot_act_infer_ms_p50": None,
                    "lerobot_act_skipped": f"building the tiny ACT failed: {(r.stderr.strip().splitlines() or ['?'])[-1]}"}
        try:
            p, info = _start(str(py), "stereopatch_policy_server.lerobot:load", {"checkpoint": tmp}, threads)
        except (RuntimeError, OSError) as e:
            return {"lerobot_act_infer_ms_p50": None, "lerobot_act_skipped": f"the LeRobot server failed to start: {e}"}
        try:
            with PolicyClient(info["url"]) as c:
                o = _obs(c.spec, np.random.default_rng(1))
                for _ in range(3):
                    c.infer([o])
                ts = []
                for _ in range(reps):
                    t = time.perf_counter()
                    c.infer([o])
                    ts.append((time.perf_counter() - t) * 1e3)
                out = {"lerobot_act_infer_ms_p50": _p50(ts), "lerobot_act_chunk": c.spec["chunk"]}
                if "attention" in c.capabilities:
                    ts = []
                    for _ in range(max(3, reps // 3)):
                        t = time.perf_counter()
                        cap = c.capture(o)
                        ts.append((time.perf_counter() - t) * 1e3)
                    out["lerobot_act_capture_ms_p50"] = _p50(ts)
                    out["lerobot_act_attention_layers"] = len(cap["layers"])
                return out
        except P.ProtocolError as e:
            return {"lerobot_act_infer_ms_p50": None, "lerobot_act_skipped": f"the LeRobot server: {e}"}
        finally:
            _stop(p)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions (CI)")
    ap.add_argument("--policy", default=str(ROOT / "sample_data" / "policies" / "stereopatch_act"))
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads on both sides (default 1)")
    args = ap.parse_args(argv)
    reps, swap_reps, cap_reps = (30, 3, 10) if args.quick else (200, 10, 50)
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    import torch

    torch.set_num_threads(args.threads)
    from stereopatch.remote.serve_native import adapter as native_adapter

    out: dict = {"bench": "remote_policy", "quick": args.quick, "policy": os.path.relpath(args.policy, ROOT),
                 "threads": args.threads, "cpus": os.cpu_count(), "python": platform.python_version(),
                 "torch": torch.__version__, "load_avg_1m_at_start": round(os.getloadavg()[0], 2)}
    local = native_adapter(args.policy, threads=args.threads)
    p, info = _start(sys.executable, "stereopatch.remote.serve_native:adapter",
                     {"checkpoint": args.policy, "threads": args.threads}, args.threads)
    try:
        with PolicyClient(info["url"]) as c:
            rng = np.random.default_rng(0)
            o = _obs(c.spec, rng)
            checked = P.check_observation(o, c.spec)
            for _ in range(5):  # warm both
                c.infer([o])
                local.infer_batch([checked])
            rt, loc, srv = [], [], []
            for _ in range(reps):
                t = time.perf_counter()
                r = c.request(P.infer(0, [o]))
                rt.append((time.perf_counter() - t) * 1e3)
                srv.append(r["server_ms"])
                t = time.perf_counter()
                a_local, _ = local.infer_batch([checked])
                loc.append((time.perf_counter() - t) * 1e3)
            out["remote_ms_p50"], out["in_process_ms_p50"] = _p50(rt), _p50(loc)
            out["remote_overhead_ms_p50"] = round(out["remote_ms_p50"] - out["in_process_ms_p50"], 3)
            out["transport_ms_p50"] = _p50(np.asarray(rt) - np.asarray(srv))
            out["remote_equals_local_max_abs_diff"] = float(np.abs(r["actions"] - a_local).max())
            floor = []
            for _ in range(reps):  # the same wake-ups without inference: what the machine's load costs
                t = time.perf_counter()
                c.reset()
                floor.append((time.perf_counter() - t) * 1e3)
            out["protocol_floor_ms_p50"] = _p50(floor)

            batch = [_obs(c.spec, rng) for _ in range(16)]
            looped, batched = [], []
            for _ in range(swap_reps):
                t = time.perf_counter()
                for b in batch:
                    c.infer([b])
                looped.append((time.perf_counter() - t) * 1e3)
                t = time.perf_counter()
                c.infer(batch)
                batched.append((time.perf_counter() - t) * 1e3)
            out["swap_looped_16_ms_p50"], out["swap_batched_16_ms_p50"] = _p50(looped), _p50(batched)
            out["swap_batch_speedup"] = round(_p50(looped) / _p50(batched), 2)

            if "attention" in c.capabilities:
                c.capture(o)
                ts = []
                for _ in range(cap_reps):
                    t = time.perf_counter()
                    cap = c.capture(o)
                    ts.append((time.perf_counter() - t) * 1e3)
                out["attention_capture_ms_p50"] = _p50(ts)
                out["attention_layers"] = [list(la["weights"].shape) for la in cap["layers"]]
            else:
                out["attention_capture_ms_p50"] = None
    finally:
        _stop(p)
    out.update(_lerobot(max(10, reps // 3), args.threads))
    out["load_avg_1m_at_end"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
