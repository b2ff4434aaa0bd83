"""Helpers of the remote-policy tests: start and stop a real policy server subprocess, checkpoints
that do not fit the sample data, episode frames."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PKG = ROOT / "packages" / "policy-server"
ACT = str(ROOT / "sample_data" / "policies" / "stereopatch_act")
PICK_EPISODES = str(ROOT / "sample_data" / "episodes" / "pick_place")
PICK_EPISODE = str(ROOT / "sample_data" / "episodes" / "pick_place" / "episode_000000")

try:  # the server package is installed into the venv by scripts/setup.sh; else use the source tree
    import stereopatch_policy_server  # noqa: F401
except ImportError:
    sys.path.insert(0, str(PKG))


def env() -> dict[str, str]:
    e = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    e["PYTHONPATH"] = os.pathsep.join([str(PKG), str(ROOT), *filter(None, [e.get("PYTHONPATH")])])
    return e


@dataclass
class Server:
    proc: subprocess.Popen
    url: str
    info: dict
    port: int

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)

    def kill(self) -> None:
        """Kill -9: the server goes away without closing its connections."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


def start_server(checkpoint: str, *args: str, port: int = 0, token: bool = False, timeout_s: float = 120.0,
                 adapter: str = "stereopatch.remote.serve_native:adapter", kwargs: dict | None = None) -> Server:
    """``python -m stereopatch_policy_server ADAPTER --kwargs {...}`` on 127.0.0.1 (``--no-token``
    unless ``token``), waiting for its JSON line."""
    kw = {"checkpoint": checkpoint, **(kwargs or {})}
    cmd = [sys.executable, "-m", "stereopatch_policy_server", adapter, "--kwargs", json.dumps(kw),
           "--port", str(port), "--threads", "1", *([] if token else ["--no-token"]), *args]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env(), cwd=ROOT)
    line: list[str] = []
    reader = threading.Thread(target=lambda: line.append(proc.stdout.readline()), daemon=True)
    reader.start()
    reader.join(timeout_s)
    if not line or not line[0].strip():
        proc.kill()
        err = proc.stderr.read() if proc.poll() is not None else ""
        raise RuntimeError(f"policy server did not start: {err[-2000:]}")
    info = json.loads(line[0])
    return Server(proc, info["url"], info, int(info["url"].rsplit(":", 1)[1]))


def frames(n: int = 3, start: int = 5, step: int = 10):
    from stereopatch.data.episode import open_episode

    ep = open_episode(PICK_EPISODE)
    return [ep.observation(t) for t in range(start, start + n * step, step)]


def save_misfit_policy(out: Path, wrist: tuple[int, int] = (48, 48)) -> str:
    """The sample ACT policy's config with another wrist image size, freshly built and saved: a
    checkpoint that does not match the sample episodes or the simulator."""
    import dataclasses

    from stereopatch.checkpoint.store import load_policy, save_policy
    from stereopatch.model.policy import build_policy

    pol = load_policy(ACT)
    cfg = pol.cfg
    cfg = dataclasses.replace(cfg, name="misfit", wrist=dataclasses.replace(cfg.wrist, image_size=wrist))
    save_policy(build_policy(cfg, pol.normalizer.stats, seed=0), out, training_state=False)
    return str(out)


def run_cli(*args: str, timeout_s: float = 300.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env(), cwd=ROOT,
                          timeout=timeout_s)


def wait_for(pred, timeout_s: float = 30.0, every_s: float = 0.05) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(every_s)
    return bool(pred())


def nan_adapter(checkpoint: str = ACT, nan_from: int = 2):
    """The sample checkpoint served natively, except that from its ``nan_from``-th inference on it
    returns NaN actions (a policy that blows up mid-rollout)."""
    from stereopatch.checkpoint.store import load_policy
    from stereopatch.remote.serve_native import NativeAdapter

    class NanAdapter(NativeAdapter):
        calls = 0

        def infer_batch(self, observations, seed=None):
            a, an = super().infer_batch(observations, seed)
            type(self).calls += 1
            if type(self).calls >= nan_from:
                a = a.copy()
                a[:, :, 0] = float("nan")
            return a, an

    return NanAdapter(load_policy(checkpoint), "nan_act")


def start_bridge(driver: str = "sim:pick_place", timeout_s: float = 120.0) -> tuple[subprocess.Popen, str]:
    """``workbench bridge --driver DRIVER --no-token`` on 127.0.0.1 (a free port): the process and its URL."""
    proc = subprocess.Popen([sys.executable, "-m", "workbench.cli", "bridge", "--driver", driver, "--port", "0",
                             "--host", "127.0.0.1", "--no-token", "--quiet"], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, env={**env(), "PYTHONUNBUFFERED": "1"}, cwd=ROOT)
    got: list[str] = []

    def read() -> None:
        for line in proc.stdout:
            if "serving" in line and "ws://" in line:
                got.append(line.split(" on ", 1)[1].split()[0])
                return

    t = threading.Thread(target=read, daemon=True)
    t.start()
    t.join(timeout_s)
    if not got:
        proc.kill()
        raise RuntimeError("the bridge did not start")
    return proc, got[0]
