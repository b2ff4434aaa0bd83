"""``workbench rollout`` (headless live rollouts) and ``workbench bridge`` (serve a robot driver)."""

from __future__ import annotations

import os
import signal
import sys
import threading
from typing import Annotated, Any, Literal

import tyro

from stereopatch.core.jsonsafe import dumps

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
            "clip_minor": st["clip_minor"], "clip_minor_by_rule": st["clip_minor_by_rule"],
            "holds": st["holds"], "overruns": st["overruns"], "estop": runner.estop_state(),
            "estop_latency_ms": st["estop_latency_ms"], "steps": st["steps"], "state": runner.state,
            "error": runner.error, "policy": policy, "env": env, "record": record, "results": res}


def rollout(policy: str, env: str = "sim:stack_extract", token: str | None = None, token_file: str | None = None,
            episodes: int = 1, seed: int = 0,
            record: str | None = None, json_out: Annotated[bool, tyro.conf.arg(name="json")] = False,
            rate: float | None = None, mode: Literal["queue", "ensemble"] | None = None,
            n_action_steps: int | None = None, inference: Literal["sync", "async"] = "sync", max_steps: int | None = None,
            deadline_ms: float | None = None, max_step_m: float = 0.03, flush_every: int = 5, threads: int = 1,
            allow_bridge: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = (),
            depth_source: str = "rendered", device: str = "auto", head_backend: str = "aten",
            render_samples: int | None = None, quiet: bool = False) -> int:
    """Live closed-loop rollouts, headless: the embedded simulator or a robot behind a bridge.

    Ctrl-C latches the e-stop (the robot is held), records it and ends the run (exit code 130).

    Args:
        policy: a policy checkpoint directory, ``ws://HOST:PORT[?token-file=PATH]`` (a policy server;
            docs/policies.md), or ``expert`` (the task's scripted expert; needs the embedded simulator or
            a bridge serving a sim: driver). A policy is first checked against the environment
            (``workbench policy check``): on a mismatch the rollout is refused (exit 2) with the list.
        env: ``sim:TASK`` (stack_extract, pick_place) or ``ws://HOST:PORT`` (a ``workbench bridge``).
        token: bridge token (default: ``--token-file``, then the WORKBENCH_BRIDGE_TOKEN environment
            variable, then for a loopback bridge the token file ``workbench bridge`` wrote for its port).
        token_file: file holding the bridge token (one line).
        episodes: number of episodes; episode i resets with seed ``seed + i``.
        seed: first reset seed.
        record: record every rollout into this folder (native episodes, readable while they run).
        json_out: print the summary as one JSON line on stdout.
        rate: control rate in Hz (default: the environment's); 0 runs as fast as possible.
        mode: chunk execution (default: the policy's: ensemble for ACT with temporal_ensemble).
        n_action_steps: reuse each predicted chunk: infer once, execute its first N actions, then infer
            again (1..the policy's chunk length; queue execution, so not with ``--mode ensemble``). With
            ``--inference async`` the next inference starts early enough for its chunk to arrive before
            the N actions are used up. Default: the policy's own execution.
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
        head_backend: aten (the default) or onednn: the policy's fusion and ACT head linear layers on oneDNN
            kernels at inference (float32 on the CPU, equal to aten within 1e-5; docs/policy.md); refused
            for the expert, a policy server and a Diffusion Policy head.
        render_samples: ``--env sim:robosuite/TASK`` only: the renderer's multisample anti-aliasing, 0
            (off) to 16; default robosuite's own (4). Give the value the policy's demonstrations were
            recorded with (behind a bridge: ``workbench bridge --render-samples``).
        quiet: no progress on stderr.
    """
    from .runner import RunConfig
    from .safety import SafetyConfig

    from stereopatch.evaluation.controllers import ExecutionError, reuse_mode

    try:
        reuse_mode(mode, n_action_steps)  # before anything connects; the chunk length once the policy is loaded
        if head_backend not in ("aten", "onednn"):  # stereopatch.core.linear.LINEAR_BACKENDS
            raise ExecutionError(f"--head-backend must be aten or onednn (got {head_backend!r})")
        try:
            env_kw = _render_samples_kw(env, render_samples, f"--render-samples is for --env sim:robosuite/TASK (got "
                                        f"--env {env!r}; behind a bridge give it to workbench bridge)")
        except ValueError as ex:
            raise ExecutionError(str(ex)) from None
    except ExecutionError as ex:
        print(f"rollout: {ex}", file=sys.stderr, flush=True)
        return 2
    dev = _check_args(policy, env, episodes, token_file, allow_bridge, threads, device)
    e = _open(env, token, token_file, depth_source, **env_kw)
    ctrl = None
    try:
        try:
            ctrl = _controller(policy, e, env, mode=mode, inference=inference, rate=rate, dev=dev,
                               n_action_steps=n_action_steps, head_backend=head_backend)
        except _Refused as ex:
            for line in ex.lines:
                print(line, file=sys.stderr, flush=True)
            return 2
        realtime = rate is None or rate > 0
        cfg = RunConfig(episodes=episodes, seed=seed, realtime=realtime, rate_hz=rate if realtime else None,
                        max_steps=max_steps)
        safety = SafetyConfig(max_step_m=max_step_m, deadline_s=None if deadline_ms is None else deadline_ms / 1e3)
        return _run(e, ctrl, cfg, safety, policy=policy, env=env, record=record, flush_every=flush_every,
                    json_out=json_out, quiet=quiet)
    finally:
        getattr(ctrl, "close", lambda: None)()
        getattr(getattr(ctrl, "policy", None), "close", lambda: None)()  # a policy server's connection
        e.close()


class _Refused(Exception):
    """The contract check refused the rollout: ``lines`` to print."""

    def __init__(self, lines: list[str]):
        super().__init__(lines[0] if lines else "refused")
        self.lines = lines


def _check_args(policy: str, env: str, episodes: int, token_file: str | None, allow_bridge: tuple[str, ...],
                threads: int, device: str) -> Any:
    """Refuse bad arguments before anything connects (SystemExit); set torch threads; the device."""
    from stereopatch.remote import is_remote

    from .targets import set_default as allow_bridges

    remote = is_remote(policy)
    dev = None  # the scripted expert and a policy server run no model here: no torch to load unless a device is named
    if (policy != "expert" and not remote) or device not in ("auto", "cpu"):
        from stereopatch.core.device import resolve_device

        dev = resolve_device(device)  # an unavailable device is refused before anything connects
    if policy != "expert" and not remote and not os.path.isdir(policy):
        raise SystemExit(f"rollout: policy {policy!r} is neither 'expert', a checkpoint directory nor ws://HOST:PORT")
    if episodes < 1:
        raise SystemExit("rollout: --episodes must be >= 1")
    if token_file is not None and not env.startswith(("ws://", "wss://")):
        raise SystemExit("rollout: --token-file is for a bridge (--env ws://HOST:PORT)")
    try:
        allow_bridges(allow_bridge)
    except ValueError as ex:
        raise SystemExit(f"rollout: {ex}") from None
    if threads > 0 and policy != "expert" and not remote:
        import torch

        torch.set_num_threads(threads)
    return dev


def _render_samples_kw(spec: str, render_samples: int | None, refusal: str) -> dict[str, int]:
    """``--render-samples`` as the keyword of a ``sim:robosuite/TASK`` environment or driver ``spec``
    (empty when not given); ValueError with ``refusal`` for any other spec, or naming the flag for a
    value outside 0..16 (``bridge`` and ``rollout`` say it in their own words and exit codes)."""
    if render_samples is None:
        return {}
    if not spec.startswith("sim:robosuite/"):
        raise ValueError(refusal)
    from stereopatch.envs.robosuite_env import MAX_RENDER_SAMPLES

    if not 0 <= render_samples <= MAX_RENDER_SAMPLES:
        raise ValueError(f"--render-samples must be 0..{MAX_RENDER_SAMPLES} (got {render_samples})")
    return {"render_samples": int(render_samples)}


def _open(env: str, token: str | None, token_file: str | None, depth_source: str, **env_kw: Any) -> Any:
    try:
        return open_env(env, token, depth_source=depth_source, **({"token_file": token_file} if token_file else {}),
                        **env_kw)
    except Exception as ex:  # the operator's own terminal: say what happened (BridgeUnreachable.detail)
        detail = getattr(ex, "detail", None)
        raise SystemExit(f"rollout: cannot open env {env!r}: {ex}{f' ({detail})' if detail else ''}") from None


def _controller(policy: str, e: Any, env: str, *, mode: Any, inference: str, rate: float | None, dev: Any,
                n_action_steps: int | None = None, head_backend: str = "aten") -> Any:
    """The controller, after the contract check (:class:`_Refused` with the mismatches, or with an
    execution option that does not fit the policy)."""
    from stereopatch.evaluation.controllers import ExecutionError

    from ..policycheck import ContractMismatch
    from .check import check_rollout
    from .controllers import make_controller

    try:
        ctrl = make_controller(policy, e, mode=mode, inference=inference, rate_hz=rate or None, device=dev,
                               n_action_steps=n_action_steps, head_backend=head_backend)
    except ExecutionError as ex:
        raise _Refused([f"rollout: {ex}"]) from None
    except Exception as ex:
        raise SystemExit(f"rollout: {ex}") from None
    if policy == "expert":
        return ctrl
    try:
        check_rollout(ctrl.policy, getattr(ctrl, "name", policy), e, env)
    except ContractMismatch as ex:
        getattr(ctrl, "close", lambda: None)()
        raise _Refused([f"rollout: mismatch: {m.line()}" for m in ex.mismatches]
                       + [f"rollout: refused: policy {policy!r} does not match {env!r} "
                          f"({len(ex.mismatches)} mismatch{'es' if len(ex.mismatches) != 1 else ''}; "
                          f"see workbench policy check)"]) from None
    return ctrl


def _run(e: Any, ctrl: Any, cfg: Any, safety: Any, *, policy: str, env: str, record: str | None, flush_every: int,
         json_out: bool, quiet: bool) -> int:
    """Run the episodes, print progress and the summary; Ctrl-C latches the e-stop (130)."""
    from .recorder import RolloutRecorder
    from .runner import Runner

    def say(msg: str) -> None:
        if not quiet:
            print(msg, file=sys.stderr, flush=True)

    recorder = RolloutRecorder(record, flush_every=flush_every) if record else None
    try:
        runner = Runner(e, ctrl, cfg, safety=safety, recorder=recorder, env_name=env, policy_name=policy)
        interrupted = threading.Event()

        def on_sigint(signum: int, frame: Any) -> None:
            if interrupted.is_set():
                return
            interrupted.set()
            runner.estop("cli", "Ctrl-C")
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
        ex = getattr(ctrl, "executor", ctrl)  # the execution the run used (--mode / --n-action-steps)
        out.update(mode=getattr(ctrl, "mode", None),
                   n_action_steps=getattr(ex, "n_action_steps", None) if getattr(ctrl, "mode", None) == "queue" else None)
        if recorder is not None:
            recorder.close()
            if recorder.error:
                out["recorder_error"] = recorder.error
        if json_out:
            print(dumps(out, what="rollout summary"), flush=True)
        else:
            say(f"rollout: {out['successes']}/{out['episodes']} successes, control {_f(out['control_hz_p50'])} Hz p50, "
                f"jitter {_f(out['jitter_ms_p99'])} ms p99, inference {_f(out['inference_ms_p95'])} ms p95, "
                f"{out['interventions']} interventions, {out['clip_minor']} minor clips")
            if out["estop"]["latched"]:
                say(f"rollout: {out['estop']['text']}")
        if interrupted.is_set():
            return 130
        return 1 if runner.error else 0
    finally:
        if recorder is not None:
            recorder.close()


def _f(x: Any) -> str:
    return "-" if x is None else f"{x:.1f}"


def _line(r: dict[str, Any]) -> str:
    verdict = "success" if r.get("success") else (r.get("failure") or r.get("stopped") or r.get("error") or r.get("outcome") or "failed")
    rules = r.get("interventions_by_rule") or {}
    why = f"; interventions: {', '.join(f'{k} {v}' for k, v in rules.items())}" if rules else ""
    where = f" -> {os.path.basename(r['path'])}" if r.get("path") else ""
    return f"episode {r['episode']} (seed {r['seed']}): {verdict} after {r.get('steps', 0)} steps{why}{where}"


def bridge(driver: str = "sim:stack_extract", port: int = 8765, host: str = "127.0.0.1", token: str | None = None,
           token_file: str | None = None, no_token: bool = False,
           allow_host: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = (),
           deadman_ms: float = 500.0, max_frame_kb: int = 1024, max_clients: int = 8,
           render_samples: int | None = None, quiet: bool = False) -> int:
    """Serve a robot driver over the robot bridge (WebSocket + msgpack; docs/rollout.md).

    A token is required by default: without ``--token`` / ``--token-file`` /
    ``$WORKBENCH_BRIDGE_TOKEN`` one is generated and written to a 0600 file whose path is printed
    after the serving line (``bridge: token in PATH``; clients on this machine read it from there by
    themselves), removed when the bridge stops. The WebSocket upgrade is refused to web pages (an
    ``Origin`` that is not the bridge's own, ``Origin: null``) and to foreign ``Host`` names (DNS
    rebinding).

    Prints ``bridge: serving DRIVER on ws://HOST:PORT`` once it listens (``--port 0`` picks a free
    port). Ctrl-C / SIGTERM stop the robot and the server.

    Args:
        driver: ``sim:TASK`` (the built-in simulator) or ``package.module:Factory`` (a RobotDriver class).
        port: TCP port (0: any free port).
        host: interface to bind; anything but loopback requires a token.
        token: the token itself (visible to every local user in the process list: prefer --token-file).
        token_file: file holding the token (one line, 8+ characters, mode 0600); when it does not exist a
            new token is generated and written there (kept when the bridge stops).
        no_token: serve without a token (loopback only): any local process may then drive the robot.
        allow_host: a name besides IP addresses and ``localhost`` that clients may reach the bridge by
            (the ``Host`` header; repeatable).
        deadman_ms: stop the robot when the controlling client has been quiet this long.
        max_frame_kb: largest frame a client may send.
        max_clients: connections at once (one controls, the others observe).
        render_samples: ``sim:robosuite/TASK`` only: the renderer's multisample anti-aliasing, 0 (off,
            about 2x faster steps here) to 16; default robosuite's own (4). Serve a policy the value its
            demonstrations were recorded with (``stereopatch collect --render-samples``, a study's
            ``[env]``); the driver's spec reports it (``extras["render_samples"]``).
        quiet: log only warnings.
    """
    import logging

    from .bridge import BridgeServer, is_loopback
    from .bridge_token import default_token_path, new_token, read_token_file, write_token_file
    from .driver_spec import make_driver

    logging.basicConfig(level=logging.WARNING if quiet else logging.INFO, format="%(name)s: %(message)s")
    logging.getLogger("websockets").setLevel(logging.WARNING)  # one line per connection is ours
    if sum(x is not None for x in (token, token_file)) + bool(no_token) > 1:
        raise SystemExit("bridge: give at most one of --token, --token-file and --no-token")
    env_token = os.environ.get(TOKEN_ENV, "").strip() or None
    if no_token:
        if not is_loopback(host):
            raise SystemExit(f"bridge: --no-token is only allowed on loopback; binding {host!r} exposes the robot "
                             f"to the network (drop --no-token: a token is generated)")
        if env_token:
            raise SystemExit(f"bridge: --no-token but {TOKEN_ENV} is set; unset one of them")
    source, written_to = "--token", None
    ephemeral = None  # the token file this process generated for its port (removed at exit)
    if token is not None:
        print("bridge: --token puts the token on the command line, where every local user can read it; "
              f"prefer --token-file PATH or {TOKEN_ENV}", file=sys.stderr, flush=True)
    elif token_file is not None:
        path = os.path.expanduser(token_file)
        source = f"from {path}"
        try:
            if os.path.exists(path):
                token = read_token_file(path, private=True)
            else:
                token = new_token()
                written_to = write_token_file(path, token)
                source = f"generated into {path}"
        except (ValueError, OSError) as e:
            raise SystemExit(f"bridge: {e}") from None
    elif env_token:
        token, source = env_token, f"from {TOKEN_ENV}"
    elif not no_token:
        token, source = new_token(), "generated"
    try:
        driver_kw = _render_samples_kw(driver, render_samples, f"--render-samples is for sim:robosuite/TASK drivers "
                                       f"(got --driver {driver!r})")
    except ValueError as e:
        raise SystemExit(f"bridge: {e}") from None
    try:
        drv = make_driver(driver, **driver_kw)
    except (ValueError, KeyError) as e:
        raise SystemExit(f"bridge: {e}") from None
    try:
        server = BridgeServer(drv, host=host, port=port, token=token, deadman_s=deadman_ms / 1e3,
                              max_frame_bytes=int(max_frame_kb) * 1024, max_clients=max_clients,
                              allow_hosts=allow_host)
    except ValueError as e:
        getattr(drv, "close", lambda: None)()
        raise SystemExit(str(e) if str(e).startswith("bridge:") else f"bridge: {e}") from None
    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        server.start()
        if source == "generated":  # the port is known now (also with --port 0)
            try:
                ephemeral = written_to = write_token_file(default_token_path(server.port), token)
            except OSError as e:
                raise SystemExit(f"bridge: cannot write the token file: {e}") from None
        how = "off (--no-token: any local process may drive the robot)" if token is None else f"required ({source})"
        # the serving line first (scripts read the URL from it), then where the token is
        print(f"bridge: serving {server.driver_name} on {server.url} (dead-man {deadman_ms:.0f} ms, "
              f"token {how})", flush=True)
        if written_to is not None:
            print(f"bridge: token in {written_to} (mode 0600; local clients read it from there, elsewhere pass "
                  f"--token-file or set {TOKEN_ENV})", flush=True)
        while not stop.wait(0.2):
            pass
    finally:
        server.close()
        if ephemeral is not None:
            try:
                os.unlink(ephemeral)
            except OSError as e:
                print(f"bridge: could not remove {ephemeral}: {e}", file=sys.stderr, flush=True)
        close = getattr(drv, "close", None)
        if close is not None:
            close()
    return 0
