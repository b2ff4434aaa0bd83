"""Helpers of the rollout tests: a bridge subprocess, a fake fast driver, small policies."""

from __future__ import annotations

import os
import select
import signal
import subprocess
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from stereopatch.envs.base import EnvSpec, StepInfo
from stereopatch.core.types import CameraModel, Observation

ROOT = Path(__file__).resolve().parents[2]


def wait_for(cond, timeout: float = 20.0, every: float = 0.01) -> bool:
    """Poll ``cond()`` until it is true or ``timeout`` seconds pass; returns whether it became true."""
    t = time.monotonic()
    while time.monotonic() - t < timeout:
        if cond():
            return True
        time.sleep(every)
    return False


class BridgeProcess:
    """``workbench bridge`` in a subprocess on 127.0.0.1 with a free port; stopped by its handle.

    Without ``--token``/``--token-file``/``--no-token`` the bridge generates its token: it writes
    it under a private runtime folder of this handle (``XDG_RUNTIME_DIR``), and ``token`` /
    ``token_file`` are what it printed; ``printed`` holds its stdout up to the serving line (and
    the token file's line after it)."""

    def __init__(self, *args: str, timeout: float = 60.0, log: Path | None = None, env: dict | None = None):
        self.log = log
        self._rundir = tempfile.mkdtemp(prefix="bridge-run-")
        err = open(log, "wb") if log else subprocess.DEVNULL
        base = {k: v for k, v in os.environ.items() if k != "WORKBENCH_BRIDGE_TOKEN"}  # only what the test gives
        env = {**base, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "PYTHONUNBUFFERED": "1",
               "XDG_RUNTIME_DIR": self._rundir, **(env or {})}
        self.proc = subprocess.Popen([sys.executable, "-m", "workbench.cli", "bridge", "--port", "0",
                                      "--host", "127.0.0.1", *args], cwd=ROOT, stdout=subprocess.PIPE,
                                     stderr=err, env=env)
        if log:
            err.close()
        self.printed = ""
        self.url = self._read_url(timeout)
        self.token_file: Path | None = None
        self.token: str | None = None
        for line in self.printed.splitlines():
            if line.startswith("bridge: token in "):
                self.token_file = Path(line[len("bridge: token in "):].split(" (mode")[0])
                self.token = self.token_file.read_text().strip()
        if "--token" in args:
            self.token = args[args.index("--token") + 1]

    def _read_url(self, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        buf = b""
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"bridge exited with {self.proc.returncode}: {buf!r} "
                                   f"{self.log.read_text() if self.log else ''}")
            r, _, _ = select.select([self.proc.stdout], [], [], 0.2)
            if r:
                buf += os.read(self.proc.stdout.fileno(), 4096)
                text = buf.decode(errors="replace")
                lines = text.splitlines() if text.endswith("\n") else text.splitlines()[:-1]  # whole lines only
                for line in lines:
                    if "serving" in line and "ws://" in line:
                        if "(generated" in line and not any(ln.startswith("bridge: token in ") for ln in lines):
                            break  # the token file's line follows the serving line
                        self.printed = text
                        return line.split(" on ", 1)[1].split()[0]
        self.stop()
        raise TimeoutError(f"bridge did not start within {timeout} s: {buf!r}")

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.kill()
        if self.proc.stdout:
            self.proc.stdout.close()
        shutil.rmtree(self._rundir, ignore_errors=True)

    def __enter__(self) -> "BridgeProcess":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def fake_spec(max_steps: int = 1000, hz: float = 50.0) -> EnvSpec:
    return EnvSpec(action_low=np.array([-0.3, -0.15, 0.01, 0.0], np.float32),
                   action_high=np.array([0.25, 0.15, 0.25, 1.0], np.float32),
                   action_names=("x", "y", "z", "gripper"), state_names=("x", "y", "z", "opening"),
                   control_hz=hz, camera_names=("left",), image_sizes={"left": (8, 16)},
                   workspace_low=np.array([-0.2, -0.1, 0.02], np.float32),
                   workspace_high=np.array([0.2, 0.1, 0.2], np.float32), max_steps=max_steps, task="fake")


def fake_camera() -> CameraModel:
    K = np.array([[10.0, 0, 7.5], [0, 10.0, 3.5], [0, 0, 1]])
    return CameraModel(K=K, T_world_from_cam=np.eye(4), width=16, height=8)


class FakeDriver:
    """A robot without rendering: the state follows the commanded target at once."""

    name = "fake"

    def __init__(self, max_steps: int = 1000, step_s: float = 0.0):
        self._spec = fake_spec(max_steps)
        self.state = np.array([0.0, 0.0, 0.1, 0.09], np.float32)
        self.step_s = step_s
        self.stops: list[float] = []
        self.step_ends: list[float] = []  # when each send_action returned (time.monotonic)
        self.actions: list[np.ndarray] = []

    @property
    def spec(self) -> EnvSpec:
        return self._spec

    def cameras(self) -> dict[str, CameraModel]:
        return {"left": fake_camera()}

    def _obs(self) -> Observation:
        v = int(len(self.actions) % 256)
        return Observation(rgb=np.full((8, 16, 3), v, np.uint8), depth=np.full((8, 16), 1.0, np.float32),
                           wrist=np.zeros((4, 4, 3), np.uint8), state=self.state.copy(), camera=fake_camera(),
                           timestamp=len(self.actions) * 0.02)

    def reset(self, seed=None, options=None):
        self.actions.clear()
        self.state = np.array([0.0, 0.0, 0.1, 0.09], np.float32)
        return self._obs(), StepInfo(step=0)

    def send_action(self, action):
        if self.step_s:
            time.sleep(self.step_s)
        self.actions.append(np.array(action))
        self.state[:3] = action[:3]
        self.step_ends.append(time.monotonic())
        return None

    def get_observation(self):
        return self._obs()

    def stop(self) -> None:
        self.stops.append(time.monotonic())

    def close(self) -> None:
        pass


class FakeEnv:
    """An in-process Env without rendering (runner tests); ``observe`` makes it a 'moving world'."""

    def __init__(self, max_steps: int = 40, hz: float = 50.0, moving: bool = False):
        self.drv = FakeDriver(max_steps)
        self._spec = fake_spec(max_steps, hz)
        self.info = StepInfo()
        self.holds: list[float] = []
        self.steps = 0
        if moving:
            self.observe = self.drv.get_observation  # type: ignore[method-assign]

    @property
    def spec(self) -> EnvSpec:
        return self._spec

    def reset(self, seed=None, options=None):
        self.steps = 0
        obs, self.info = self.drv.reset(seed, options)
        return obs

    def step(self, action):
        self.drv.send_action(np.asarray(action, np.float32))
        self.steps += 1
        self.info = StepInfo(step=self.steps, done=self.steps >= self._spec.max_steps,
                             failure="timeout" if self.steps >= self._spec.max_steps else None)
        return self.drv.get_observation(), self.info

    def hold(self) -> None:
        self.holds.append(time.perf_counter())

    def close(self) -> None:
        pass


class ScriptController:
    """Returns ``fn(step, obs)``; sleeps ``delay_s`` per call (a slow model)."""

    chunk_shape = None
    name = "script"

    def __init__(self, fn, delay_s: float = 0.0):
        self.fn, self.delay_s, self.t = fn, delay_s, 0
        self.last = None

    def reset(self, seed=None):
        self.t = 0

    def act(self, obs):
        if self.delay_s:
            time.sleep(self.delay_s)
        a = np.asarray(self.fn(self.t, obs), np.float32)
        self.t += 1
        return a


def save_compact_policy(path: Path, seed: int = 0) -> Path:
    """An untrained compact-preset StereoPatch-ACT policy saved as a checkpoint directory."""
    from stereopatch.checkpoint.store import save_policy
    from stereopatch.core.config import get_preset
    from stereopatch.core.normalize import NormStats
    from stereopatch.model.policy import build_policy

    rng = np.random.default_rng(seed)
    lo, hi = np.array([-0.1, -0.1, 0.05, 0.0]), np.array([0.1, 0.1, 0.2, 1.0])
    stats = NormStats.from_arrays(rng.uniform(lo, hi, (256, 4)), rng.uniform(lo, hi, (256, 4)))
    p = build_policy(get_preset("compact"), stats, seed=seed).eval()
    return save_policy(p, path)


class FakePolicy:
    """A Policy stand-in whose chunk predicted at step s is ``[(s + i) * 0.001, 0, 0.1, 0]`` for
    i in 0..chunk-1 (the step is read from FakeDriver's timestamp), after ``delay_s``: an aligned
    executor must execute ``t * 0.001`` at step t whichever chunk it uses."""

    def __init__(self, delay_s: float = 0.0, chunk: int = 10, ensemble: bool = True):
        from types import SimpleNamespace

        self.cfg = SimpleNamespace(temporal_ensemble=0.01 if ensemble else None, n_action_steps=5)
        self.chunk, self.action_dim, self.state_dim, self.n_obs_steps = chunk, 4, 4, 1
        self.delay_s = delay_s
        self.calls = 0

    def reset(self) -> None:
        pass

    def sample_noise(self, *a, **k):
        return None

    def infer(self, obs, **kw):
        from stereopatch.core.types import PolicyOutput

        time.sleep(self.delay_s)
        self.calls += 1
        o = obs[0] if isinstance(obs, list) else obs
        s = int(round(o.timestamp / 0.02))
        a = np.array([[(s + i) * 0.001, 0.0, 0.1, 0.0] for i in range(self.chunk)], np.float32)
        return PolicyOutput(actions=a[None] if isinstance(obs, list) else a,
                            timing={"total": self.delay_s * 1e3})


class RawBridge:
    """A bare WebSocket client of the bridge (frames by hand, every receive with a timeout)."""

    def __init__(self, url: str, token: str | None = None, role: str = "control"):
        from websockets.sync.client import connect

        self.ws = connect(url, compression=None, open_timeout=5, close_timeout=1, max_size=None, proxy=None)
        self.welcome = self.call_raw({"type": "hello", "protocol": 1, "token": token or "", "role": role,
                                      "client": "test"})

    def send(self, msg: dict) -> None:
        from workbench.rollout.codec import pack

        self.ws.send(pack(msg))

    def recv(self, timeout: float = 10.0) -> dict:
        from workbench.rollout.codec import unpack

        return unpack(self.ws.recv(timeout=timeout))

    def call_raw(self, msg: dict, timeout: float = 10.0) -> dict:
        self.send(msg)
        return self.recv(timeout)

    def replies(self, ids: set, timeout: float = 20.0) -> dict:
        """Read frames until each id in ``ids`` has its answer; {id: reply} (events are skipped)."""
        out: dict = {}
        end = time.monotonic() + timeout
        while set(out) != set(ids):
            m = self.recv(max(0.01, end - time.monotonic()))
            if m["type"] != "event":
                assert m.get("id") in ids and m.get("id") not in out, m
                out[m["id"]] = m
        return out

    def frames_until(self, id_: int, timeout: float = 20.0) -> list[dict]:
        """Every frame (events skipped) up to and including the answer to ``id_``, in arrival order."""
        out: list[dict] = []
        end = time.monotonic() + timeout
        while not out or out[-1].get("id") != id_:
            m = self.recv(max(0.01, end - time.monotonic()))
            if m["type"] != "event":
                out.append(m)
        return out

    def call(self, msg: dict, timeout: float = 20.0) -> dict:
        self.send(msg)
        return self.replies({msg["id"]}, timeout)[msg["id"]]

    def close_code(self, timeout: float = 10.0) -> int | None:
        """Wait for the server to close; its close code."""
        from websockets.exceptions import ConnectionClosed

        try:
            while True:
                self.ws.recv(timeout=timeout)
        except ConnectionClosed as e:
            return e.rcvd.code if e.rcvd is not None else None

    def close(self) -> None:
        self.ws.close()

    def __enter__(self) -> "RawBridge":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
