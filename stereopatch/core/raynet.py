"""Ray on loopback: the embedded instance, connecting to a cluster, and a local test cluster.

Ray deliberately turns ``127.0.0.1`` into the machine's routable address (so that other nodes can
reach it) before it starts or joins a node, and its servers then listen on that address. A study
on one machine needs none of that, so ``loopback_only()`` keeps loopback addresses as given: the
embedded instance, and a cluster started through ``LocalCluster``, listen on 127.0.0.1 only.
Addresses that are not loopback are resolved by Ray as usual (a real cluster).

- ``init_ray(address=None)`` starts an embedded instance (``address="local"``: never attaches to
  another Ray instance found on the machine), dashboard off unless asked, its own temp folder.
- ``init_ray("HOST:PORT")`` connects to a running cluster.
- ``LocalCluster`` starts ``ray start --head --node-ip-address 127.0.0.1`` plus worker nodes
  (``ray start --address ...``) as child process groups of its own, and stops exactly those:
  it never touches another user's Ray.

Instances started here use Ray's token authentication with a fresh token kept in the
environment (``RAY_AUTH_TOKEN``); a driver in the same process (or a child of it) is authorised.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


class RayConnectError(RuntimeError):
    """``--ray-address`` names no reachable Ray cluster (or a malformed address)."""


def loopback_only() -> None:
    """Keep loopback addresses as given when Ray resolves node and bootstrap addresses."""
    import ray._private.services as services

    if getattr(services.resolve_ip_for_localhost, "_loopback_only", False):
        return
    original = services.resolve_ip_for_localhost

    def resolve(host: str) -> str:
        if host and services.is_localhost(host):
            return "127.0.0.1" if host in ("localhost", "127.0.0.1") else host
        return original(host)

    resolve._loopback_only = True  # type: ignore[attr-defined]
    services.resolve_ip_for_localhost = resolve


def local_token_env() -> dict[str, str]:
    """Token authentication for an instance started here, with the token in the environment (the
    processes it starts inherit it) rather than in ``~/.ray/auth_token``, which Ray would otherwise
    create and every other Ray user of the machine would share."""
    if os.environ.get("RAY_AUTH_MODE", "token") == "token" and not os.environ.get("RAY_AUTH_TOKEN"):
        os.environ["RAY_AUTH_MODE"] = "token"
        os.environ["RAY_AUTH_TOKEN"] = secrets.token_hex(32)
    return {k: os.environ[k] for k in ("RAY_AUTH_MODE", "RAY_AUTH_TOKEN") if k in os.environ}


def short_temp_dir(prefix: str = "spray_") -> str:
    """A fresh, short temp folder (Ray's socket paths must stay under ~100 characters)."""
    base = "/tmp" if os.path.isdir("/tmp") else tempfile.gettempdir()
    return tempfile.mkdtemp(prefix=prefix, dir=base)


def require_ray():
    try:
        import ray
    except ImportError:  # pragma: no cover - exercised only without the extra
        raise SystemExit("studies need Ray: pip install 'stereopatch-workbench[studies]'") from None
    return ray


def init_ray(address: str | None = None, *, num_cpus: int | None = None, num_gpus: int | None = None,
             dashboard: bool = False, temp_dir: str | None = None) -> dict[str, Any]:
    """Start an embedded Ray instance on 127.0.0.1 (``address=None``) or connect to ``address``.

    Returns ``{"address", "embedded", "temp_dir", "resources"}``."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # nothing leaves the machine
    if address is None:
        fresh = "ray" not in sys.modules
        local_token_env()  # before Ray reads its configuration (at import)
        if not fresh:
            from ray._raylet import Config

            Config.initialize("")  # Ray was imported earlier: let it see the token settings
    ray = require_ray()
    loopback_only()
    if ray.is_initialized():
        ray.shutdown()
    common = dict(log_to_driver=False, configure_logging=True, logging_level="warning")
    if address is None:
        temp_dir = temp_dir or short_temp_dir()
        ctx = ray.init(address="local", _node_ip_address="127.0.0.1", include_dashboard=dashboard,
                       dashboard_host="127.0.0.1", num_cpus=num_cpus, num_gpus=num_gpus, _temp_dir=temp_dir,
                       **common)
    else:
        _check_reachable(address)
        try:
            ctx = ray.init(address=address, **common)
        except (ConnectionError, ValueError, RuntimeError) as e:
            raise RayConnectError(f"cannot connect to the Ray cluster at {address!r}: "
                                  f"{str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
    return {"address": ctx.address_info.get("address") or address, "embedded": address is None,
            "temp_dir": temp_dir, "resources": dict(ray.cluster_resources())}


def _check_reachable(address: str, timeout: float = 5.0) -> None:
    """Fail fast (Ray itself retries for minutes) when ``HOST:PORT`` accepts no connection."""
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or not host:
        raise RayConnectError(f"--ray-address must be HOST:PORT of a Ray cluster's head, got {address!r}")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as e:
        raise RayConnectError(f"cannot connect to the Ray cluster at {address!r}: {e}") from None


def shutdown_ray(info: dict[str, Any] | None = None) -> None:
    ray = require_ray()
    if ray.is_initialized():
        ray.shutdown()
    if info and info.get("embedded") and info.get("temp_dir"):
        shutil.rmtree(info["temp_dir"], ignore_errors=True)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


_START = ("import sys; from stereopatch.core.raynet import loopback_only; loopback_only(); "
          "from ray.scripts.scripts import main; sys.argv = ['ray'] + sys.argv[1:]; main()")


class LocalCluster:
    """A real multi-node Ray cluster on 127.0.0.1 made of ``ray start`` processes (tests, benches).

    Each node is ``ray start ... --block`` in a process group of its own; ``stop()`` ends those
    groups (SIGTERM, then SIGKILL after a grace period), i.e. what ``ray stop`` does, restricted to
    the processes this object started."""

    def __init__(self, nodes: int = 2, cpus_per_node: int = 1, temp_dir: str | None = None):
        if nodes < 1:
            raise ValueError(f"nodes must be >= 1, got {nodes}")
        self.nodes, self.cpus = nodes, cpus_per_node
        self.temp_dir = temp_dir or short_temp_dir("spcluster_")
        self.procs: list[subprocess.Popen] = []
        self.address: str | None = None

    def _start(self, args: list[str], log: str) -> subprocess.Popen:
        env = {**os.environ, **local_token_env(), "RAY_USAGE_STATS_ENABLED": "0"}
        out = open(Path(self.temp_dir) / log, "ab")
        p = subprocess.Popen([sys.executable, "-c", _START, "start", "--block", "--disable-usage-stats",
                              "--num-cpus", str(self.cpus), *args],
                             stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                             start_new_session=True)
        out.close()
        self.procs.append(p)
        return p

    def start(self, timeout: float = 90.0) -> "LocalCluster":
        port = free_port()
        self.address = f"127.0.0.1:{port}"
        common = ["--node-ip-address", "127.0.0.1", "--temp-dir", self.temp_dir,
                  "--min-worker-port", "0", "--max-worker-port", "0"]
        self._start(["--head", "--port", str(port), "--include-dashboard", "false",
                     "--dashboard-port", str(free_port()), *common], "head.log")
        try:
            self._wait(1, timeout)
            for i in range(1, self.nodes):
                self._start(["--address", self.address, *common], f"worker{i}.log")
            self._wait(self.nodes, timeout)
        except BaseException:
            self.stop(keep_logs=True)
            raise
        return self

    def _wait(self, n: int, timeout: float) -> None:
        """Until ``n`` nodes are alive (asked of the GCS from a short-lived child process)."""
        probe = ("import sys, ray; from stereopatch.core.raynet import loopback_only; loopback_only(); "
                 "ray.init(address=sys.argv[1], log_to_driver=False, logging_level='error'); "
                 "print(sum(1 for x in ray.nodes() if x['Alive']))")
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for p in self.procs:
                if p.poll() is not None:
                    raise RuntimeError(f"a ray node exited ({p.returncode}); see {self.temp_dir}/*.log")
            try:
                r = subprocess.run([sys.executable, "-c", probe, self.address], capture_output=True, text=True,
                                   timeout=60, env={**os.environ, **local_token_env()})
                if r.returncode == 0 and int(r.stdout.strip().splitlines()[-1]) >= n:
                    return
            except (subprocess.TimeoutExpired, ValueError, IndexError):
                pass
            time.sleep(1.0)
        raise TimeoutError(f"ray cluster at {self.address}: {n} node(s) not up within {timeout:.0f} s")

    def stop(self, grace: float = 10.0, keep_logs: bool = False) -> None:
        for p in reversed(self.procs):  # workers first, the head last
            _kill_group(p, signal.SIGTERM)
        deadline = time.monotonic() + grace
        for p in self.procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        time.sleep(0.5)
        for p in self.procs:  # daemons of the group (gcs, raylet, ...) that outlived the grace period
            _kill_group(p, signal.SIGKILL)
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:  # pragma: no cover
                pass
        self.procs.clear()
        if not keep_logs:
            shutil.rmtree(self.temp_dir, ignore_errors=True)

    def __enter__(self) -> "LocalCluster":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _kill_group(p: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(p.pid, sig)  # the group this object created with start_new_session
    except (ProcessLookupError, PermissionError):
        pass
