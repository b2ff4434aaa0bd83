"""``workbench rollout`` (headless live rollouts) and ``workbench bridge`` (serve a robot driver)."""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
from typing import Annotated, Any, Literal

import tyro

from .envs import TOKEN_ENV, open_env


def summary(runner: Any, *, policy: str = "", env: str = "", record: str | None = None) -> dict[str, Any]:
    """The JSON summary of a run: episodes, successes, timing and safety figures, per-episode results."""
    res = [r for r in runner.results]
    st = runner.stats()
    k = sum(bool(r.get("success")) for r in res)
    return {"episodes": len(res), "successes": k, "success_rate": k / len(res) if res else 0.0,
            "control_hz_p50": st["control_hz_p50"], "control_hz_target": st["control_hz_target"],
            "jitter_ms_p50": st["jitter_ms_p50"], "jitter_ms_p99": st["jitter_ms_p99"],
            "inference_ms_p50": st["inference_ms_p50"], "inference_ms_p95": st["inference_ms_p95"],
            "env_ms_p50": st["env_ms_p50"], "interventions": st["interventions"],
            "interventions_by_kind": st["interventions_by_kind"], "interventions_by_rule": st["interventions_by_rule"],
            "holds": st["holds"], "overruns": st["overruns"],
            "estop_latency_ms": st["estop_latency_ms"], "steps": st["steps"], "state": runner.state,
            "error": runner.error, "policy": policy, "env": env, "record": record, "results": res}


def rollout(policy: str, env: str = "sim:stack_extract", token: str | None = None, episodes: int = 1, seed: int = 0,
            record: str | None = None, json_out: Annotated[bool, tyro.conf.arg(name="json")] = False,
            rate: float | None = None, mode: Literal["queue", "ensemble"] | None = None,
            inference: Literal["sync", "async"] = "sync", max_steps: int | None = None,
            deadline_ms: float | None = None, max_step_m: float = 0.03, flush_every: int = 5, threads: int = 1,
            allow_bridge: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = (),
            depth_source: str = "rendered", device: str = "auto", quiet: bool = False) -> int:
    """Live closed-loop rollouts, headless: the embedded simulator or a robot behind a bridge.

    Ctrl-C latches the e-stop (the robot is held), records it and ends the run (exit code 130).

    Args:
        policy: a policy checkpoint directory, or ``expert`` (the task's scripted expert; needs the
            embedded simulator or a bridge serving a sim: driver).
        env: ``sim:TASK`` (stack_extract, pick_place) or ``ws://HOST:PORT`` (a ``workbench bridge``).
        token: bridge token (default: the WORKBENCH_BRIDGE_TOKEN environment variable).
        episodes: number of episodes; episode i resets with seed ``seed + i``.
        seed: first reset seed.
        record: record every rollout into this folder (native episodes, readable while they run).
        json_out: print the summary as one JSON line on stdout.
        rate: control rate in Hz (default: the environment's); 0 runs as fast as possible.
        mode: chunk execution (default: the policy's: ensemble for ACT with temporal_ensemble).
        inference: ``sync``: the action for observation t is inferred from it before the next tick
            (the chunk executor's semantics, reproducible; a late one holds the robot); ``async``:
            inference runs continuously on the newest observation and each step uses the chunks
            that have arrived (robust to slow or busy CPUs, not reproducible step for step).
        max_steps: end each episode after this many steps (default: the environment's limit).
        deadline_ms: inference deadline after each observation (default: one control period).
        max_step_m: safety limit on the change of each position target per step (m).
        flush_every: recorded frames become durable at most this many steps late.
        threads: torch intra-op threads for inference (0: torch's default). One keeps a core for the
            simulator and the recorder; on a busy 2-core machine two threads made inference 5-50x slower.
        allow_bridge: ``HOST:PORT`` of a bridge ``--env`` may name (repeatable). Without it only
            loopback bridges are allowed; with it, only the listed ones.
        depth_source: depth the policy sees and the recording keeps: ``rendered`` (the
            environment's own), ``sgbm`` (OpenCV on the stereo pair) or ``onnx:PATH`` (a stereo
            network exported to ONNX; docs/interop.md).
        device: where the policy's inference runs (this side of a bridge): auto, cpu, cuda, cuda:N or mps (auto: the first GPU when torch sees one).
        quiet: no progress on stderr.
    """
    from .controllers import make_controller
    from .recorder import RolloutRecorder

    dev = None  # the scripted expert runs no model: no torch to load unless a device is named
    if policy != "expert" or device not in ("auto", "cpu"):
        from stereopatch.device import resolve_device

        dev = resolve_device(device)  # an unavailable device is refused before anything connects
    from .runner import RunConfig, Runner
    from .safety import SafetyConfig

    def say(msg: str) -> None:
        if not quiet:
            print(msg, file=sys.stderr, flush=True)

    if policy != "expert" and not os.path.isdir(policy):
        raise SystemExit(f"rollout: policy {policy!r} is neither 'expert' nor a checkpoint directory")
    if episodes < 1:
        raise SystemExit("rollout: --episodes must be >= 1")
    from .targets import set_default as allow_bridges

    try:
        allow_bridges(allow_bridge)
    except ValueError as ex:
        raise SystemExit(f"rollout: {ex}") from None
    if threads > 0 and policy != "expert":
        import torch

        torch.set_num_threads(threads)
    try:
        e = open_env(env, token, depth_source=depth_source)
    except Exception as ex:  # the operator's own terminal: say what happened (BridgeUnreachable.detail)
        detail = getattr(ex, "detail", None)
        raise SystemExit(f"rollout: cannot open env {env!r}: {ex}{f' ({detail})' if detail else ''}") from None
    recorder = None
    ctrl = None
    try:
        try:
            ctrl = make_controller(policy, e, mode=mode, inference=inference, rate_hz=rate or None, device=dev)
        except Exception as ex:
            raise SystemExit(f"rollout: {ex}") from None
        realtime = rate is None or rate > 0
        cfg = RunConfig(episodes=episodes, seed=seed, realtime=realtime, rate_hz=rate if realtime else None,
                        max_steps=max_steps)
        safety = SafetyConfig(max_step_m=max_step_m, deadline_s=None if deadline_ms is None else deadline_ms / 1e3)
        recorder = RolloutRecorder(record, flush_every=flush_every) if record else None
        runner = Runner(e, ctrl, cfg, safety=safety, recorder=recorder, env_name=env, policy_name=policy)
        interrupted = threading.Event()

        def on_sigint(signum: int, frame: Any) -> None:
            if interrupted.is_set():
                return
            interrupted.set()
            runner.estop("ctrl-c")
            say("rollout: Ctrl-C: e-stop latched, robot held; stopping")
            runner.stop("ctrl-c")

        old = signal.signal(signal.SIGINT, on_sigint)
        try:
            runner.start()
            done = 0
            while not runner.wait(0.2):
                if len(runner.results) > done:
                    for r in runner.results[done:]:
                        say(_line(r))
                    done = len(runner.results)
            for r in runner.results[done:]:
                say(_line(r))
        finally:
            signal.signal(signal.SIGINT, old)
        out = summary(runner, policy=policy, env=env, record=record)
        if recorder is not None:
            recorder.close()
            if recorder.error:
                out["recorder_error"] = recorder.error
        if json_out:
            print(json.dumps(out, allow_nan=False, default=_json_default), flush=True)
        else:
            say(f"rollout: {out['successes']}/{out['episodes']} successes, control {_f(out['control_hz_p50'])} Hz p50, "
                f"jitter {_f(out['jitter_ms_p99'])} ms p99, inference {_f(out['inference_ms_p95'])} ms p95, "
                f"{out['interventions']} interventions")
        if interrupted.is_set():
            return 130
        return 1 if runner.error else 0
    finally:
        if recorder is not None:
            recorder.close()
        getattr(ctrl, "close", lambda: None)()
        e.close()


def _f(x: Any) -> str:
    return "-" if x is None else f"{x:.1f}"


def _line(r: dict[str, Any]) -> str:
    verdict = "success" if r.get("success") else (r.get("failure") or r.get("stopped") or r.get("error") or r.get("outcome") or "failed")
    rules = r.get("interventions_by_rule") or {}
    why = f"; interventions: {', '.join(f'{k} {v}' for k, v in rules.items())}" if rules else ""
    where = f" -> {os.path.basename(r['path'])}" if r.get("path") else ""
    return f"episode {r['episode']} (seed {r['seed']}): {verdict} after {r.get('steps', 0)} steps{why}{where}"


def _json_default(x: Any) -> Any:
    if hasattr(x, "tolist"):
        return x.tolist()
    return str(x)


def bridge(driver: str = "sim:stack_extract", port: int = 8765, host: str = "127.0.0.1", token: str | None = None,
           deadman_ms: float = 500.0, max_frame_kb: int = 1024, max_clients: int = 8, quiet: bool = False) -> int:
    """Serve a robot driver over the robot bridge (WebSocket + msgpack; docs/rollout.md).

    Prints ``bridge: serving DRIVER on ws://HOST:PORT`` once it listens (``--port 0`` picks a free
    port). Ctrl-C / SIGTERM stop the robot and the server.

    Args:
        driver: ``sim:TASK`` (the built-in simulator) or ``package.module:Factory`` (a RobotDriver class).
        port: TCP port (0: any free port).
        host: interface to bind; anything but loopback requires a token.
        token: clients must present it (default: the WORKBENCH_BRIDGE_TOKEN environment variable).
        deadman_ms: stop the robot when the controlling client has been quiet this long.
        max_frame_kb: largest frame a client may send.
        max_clients: connections at once (one controls, the others observe).
        quiet: log only warnings.
    """
    import logging

    from .bridge import BridgeServer, is_loopback
    from .drivers import make_driver

    logging.basicConfig(level=logging.WARNING if quiet else logging.INFO, format="%(name)s: %(message)s")
    logging.getLogger("websockets").setLevel(logging.WARNING)  # one line per connection is ours
    token = token or os.environ.get(TOKEN_ENV) or None
    if not is_loopback(host) and not token:
        raise SystemExit(f"bridge: binding {host!r} exposes the robot to the network; pass --token "
                         f"(or set {TOKEN_ENV})")
    try:
        drv = make_driver(driver)
    except (ValueError, KeyError) as e:
        raise SystemExit(f"bridge: {e}") from None
    server = BridgeServer(drv, host=host, port=port, token=token, deadman_s=deadman_ms / 1e3,
                          max_frame_bytes=int(max_frame_kb) * 1024, max_clients=max_clients)
    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        server.start()
        print(f"bridge: serving {server.driver_name} on {server.url} (dead-man {deadman_ms:.0f} ms, "
              f"token {'required' if token else 'off'})", flush=True)
        while not stop.wait(0.2):
            pass
    finally:
        server.close()
        close = getattr(drv, "close", None)
        if close is not None:
            close()
    return 0
