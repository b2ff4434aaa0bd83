"""``workbench serve``: the API + landing page (FastAPI on uvicorn) and the viser viewer, one process.

Binds 127.0.0.1 unless ``--host`` says otherwise; a non-loopback bind needs a token (it refuses to
start without one). The token comes from ``--token-file PATH`` or the ``WORKBENCH_TOKEN``
environment variable (``--token T`` works but shows it to every local user in the process list);
it never appears in a printed URL, a link or the access log. With a token the viewer is reached
through the API's token-checked proxy (``/viewer/``); viser itself stays on 127.0.0.1 and admits
only the proxy or a client with the token. Both servers check Host (DNS rebinding) and Origin
(``workbench/access.py``).

SIGTERM and SIGINT both end the server cleanly: a live rollout stops, rerun's web viewer and viser
stop, nothing started by the server is left running. Startup is quick: policies are described,
not loaded; the first policy loads in the background (progress shows in the viewer).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import stat
import sys
import threading
import warnings
from pathlib import Path
from typing import Annotated, Any, Callable, Optional

import tyro

from .access import TOKEN_ENV, check_token_text, redact
from .netutil import is_loopback


GRACE_S = 5  # seconds that running requests get to finish after SIGTERM / SIGINT


class _Stop(Exception):
    """SIGTERM or SIGINT arrived: leave the serving loop and clean up."""


def _bind(host: str, port: int) -> socket.socket:
    fam = socket.AF_INET6 if ":" in host else socket.AF_INET
    s = socket.socket(fam, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind((host, port))
    s.listen(128)
    return s


def _url_host(host: str) -> str:
    if host in ("0.0.0.0", "::"):
        return "127.0.0.1"
    return f"[{host}]" if ":" in host else host


def read_token(token: Optional[str], token_file: Optional[str]) -> tuple[Optional[str], list[str]]:
    """The token (``--token``, ``--token-file`` or ``$WORKBENCH_TOKEN``, in that order) and warnings;
    ValueError for a bad one. The environment variable is removed so child processes never see it."""
    notes: list[str] = []
    if token is not None and token_file is not None:
        raise ValueError("give --token or --token-file, not both")
    env = os.environ.pop(TOKEN_ENV, None)
    if token is not None:
        notes.append("--token puts the token on the command line, where every local user can read it; "
                     f"use --token-file PATH or the {TOKEN_ENV} environment variable")
    elif token_file is not None:
        p = Path(token_file).expanduser()
        try:
            text = p.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise ValueError(f"cannot read the token file {str(p)!r}: {e}") from None
        lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
        if len(lines) != 1:
            raise ValueError(f"the token file {str(p)!r} must hold the token on one line (found {len(lines)} lines)")
        token = lines[0]
        if os.name == "posix" and p.stat().st_mode & (stat.S_IRWXG | stat.S_IRWXO):
            notes.append(f"the token file {str(p)!r} is readable by other users (chmod 600 it)")
    elif env:
        token = env.strip()
    if token is not None:
        try:
            check_token_text(token)
        except ValueError as e:
            raise ValueError(str(e)) from None
    return token, notes


class _RedactTokens(logging.Filter):
    """Replaces ``token=`` / ``key=`` values in log records (uvicorn's access log prints query strings)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str):
            record.msg = redact(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(redact(a) if isinstance(a, str) else a for a in record.args)
        return True


class MemoryKeeper:
    """Gives memory back while the server runs (a daemon thread, ``memory-keeper``).

    A closed viewer tab leaves its whole GUI (pictures, point clouds, plots, every handle) in
    reference cycles that only Python's full garbage collection frees, and a long-running process
    with many long-lived objects runs that rarely: closed tabs piled up by the hundred MB. So after a
    tab closes (``poke``; ``settle_s`` later, when its render thread has ended) and every ``period_s``
    seconds, the keeper runs a full collection and, on glibc, ``malloc_trim(0)``, which returns the
    free pages of every malloc arena to the system. ``runs`` counts the passes, ``last_ms`` is the
    duration of the last one (it holds the GIL for that long; ``serve`` freezes what exists at
    start-up, so a pass scans only what came later: about 50 ms on a 2-core VM)."""

    def __init__(self, period_s: float = 60.0, settle_s: float = 2.0):
        self.period_s, self.settle_s = float(period_s), float(settle_s)
        self.runs, self.last_ms = 0, 0.0
        self._poke = threading.Event()
        self._stop = threading.Event()
        self._trim = _malloc_trim()
        self._thread = threading.Thread(target=self._loop, daemon=True, name="memory-keeper")

    def start(self) -> "MemoryKeeper":
        self._thread.start()
        return self

    def poke(self, *_: Any) -> None:
        self._poke.set()

    def stop(self) -> None:
        self._stop.set()
        self._poke.set()
        self._thread.join(5)

    def collect(self) -> None:
        import gc
        import time

        t0 = time.perf_counter()
        gc.collect()
        if self._trim is not None:
            self._trim(0)
        self.last_ms = (time.perf_counter() - t0) * 1e3
        self.runs += 1

    def _loop(self) -> None:
        while not self._stop.is_set():
            poked = self._poke.wait(self.period_s)
            if self._stop.is_set():
                return
            if poked:
                self._poke.clear()
                if self._stop.wait(self.settle_s):
                    return
                self._poke.clear()  # tabs that closed meanwhile are collected by this pass too
            self.collect()


MALLOC_ARENAS = 2  # glibc malloc arenas for the whole process (its default: 8 per core)


def limit_malloc_arenas(n: int = MALLOC_ARENAS) -> bool:
    """Cap glibc's malloc arenas at ``n`` (``mallopt(M_ARENA_MAX)``) unless ``$MALLOC_ARENA_MAX``
    says otherwise. Every thread that allocates (uvicorn's workers, viser's pool, one render thread
    per tab) otherwise gets an arena of its own, and each keeps the pages it once used: under 8
    clients the cap saves about 50 MB of resident memory (docs/app.md, "Memory"). True when set."""
    if os.environ.get("MALLOC_ARENA_MAX") or not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        return bool(libc.mallopt(-8, int(n)))  # M_ARENA_MAX
    except (OSError, AttributeError):
        return False


def _malloc_trim() -> Optional[Callable[[int], int]]:
    """glibc's ``malloc_trim`` (None elsewhere: musl, macOS, Windows)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):
        return None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return trim


def _on_signal(signum: int, _frame: Any) -> None:
    raise _Stop(signal.Signals(signum).name)


def serve(policy: tuple[str, ...] = (), episodes: tuple[str, ...] = (), host: str = "127.0.0.1", port: int = 8000,
          viewer_port: int = 8080, token_file: Optional[str] = None, token: Optional[str] = None,
          allow_host: tuple[str, ...] = (), data_root: tuple[str, ...] = (), recordings: Optional[str] = None,
          threads: int = 1, warm: bool = True, quiet: bool = False,
          allow_bridge: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = (),
          study: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = (),
          depth_source: str = "rendered", device: str = "cpu", cache_mb: int = 1024,
          head_precision: str = "float32", head_backend: str = "auto") -> int:
    """Start the browser workbench: HTTP API + landing page, and the 3-D viewer.

    Args:
        policy: policy checkpoint folders (default: every folder in sample_data/policies).
        episodes: episode folders or folders of them (default: every folder in sample_data/episodes).
        host: address to bind; anything but loopback requires a token.
        port: port of the API and landing page (0: any free port).
        viewer_port: port of the viser viewer (0: any free port; viser moves on when it is busy).
        token_file: file holding the shared secret (one line, 8+ characters) every request and the viewer must
            carry; or set the WORKBENCH_TOKEN environment variable. Required off loopback.
        token: the shared secret itself (visible to every local user in the process list: prefer --token-file).
        allow_host: host names (besides IP addresses and localhost) that browsers may use to reach this server;
            any other Host header is refused (protection against DNS rebinding).
        data_root: folders that paths given in the UI/API must stay inside (default: sample_data and the folders given above).
        recordings: the recordings root: live rollouts record their episodes here and .rrd exports go here;
            what earlier runs recorded there is listed at start (default: $WORKBENCH_RECORDINGS, else
            ~/.local/share/stereopatch-workbench/recordings, honouring $XDG_DATA_HOME; never sample_data).
        threads: torch CPU threads for inference (1 keeps a small machine responsive).
        warm: load the first policy in the background right after startup.
        quiet: less logging from uvicorn.
        allow_bridge: ``HOST:PORT`` of a robot bridge rollouts may connect to (repeatable). Without it
            only loopback bridges are allowed; with it, only the listed ones.
        study: a study folder (``stereopatch study run --out DIR``) for the Studies panel and
            /api/studies (repeatable; default: every study under sample_data/studies).
        depth_source: depth of live rollouts started in the workbench: rendered (the environment's),
            sgbm, or onnx:PATH (a stereo network exported to ONNX; docs/interop.md).
        device: where the loaded policies run: auto, cpu, cuda, cuda:N or mps (refused at once when this
            machine does not have it); on CUDA the frozen ViT encoders run in bfloat16 autocast.
        cache_mb: memory for every cache together, in MB (at least 16): frame analyses 1/2, observations
            1/4, encoder features 3/16, other results (timelines, swaps, profiles, probes) 1/16. /api/health
            reports each cache and the process's resident memory (docs/app.md, "Memory").
        head_precision: float32 (the default) or bfloat16: an opt-in that runs the loaded policies' heads
            in bfloat16 autocast for the viewer's frames and plain inference (faster on CPUs with AVX-512
            BF16; actions within a bounded error, attention maps and saliency float32; docs/fidelity.md).
        head_backend: auto (the default), aten or onednn: the linear kernels of the loaded policies' fusion
            and ACT head at inference. onednn runs them on oneDNN (float32 on the CPU; equal to aten within
            1e-5, faster per frame change; docs/fidelity.md); auto picks onednn for ACT policies on a CPU
            device where oneDNN works (checked once at start) and aten otherwise (Diffusion Policies, GPUs);
            /api/health reports what each loaded policy runs. A Diffusion Policy named with --policy is
            refused under onednn (its head has only aten); one of the default set keeps its aten head.
            workbench rollout and stereopatch eval keep aten unless told.
    """
    try:
        token, notes = read_token(token, token_file)
    except ValueError as e:
        print(f"workbench serve: {e}", file=sys.stderr)
        return 2
    for n in notes:
        print(f"workbench serve: warning: {n}", file=sys.stderr)
    if int(cache_mb) < 16:
        print(f"workbench serve: --cache-mb must be at least 16 (got {cache_mb})", file=sys.stderr)
        return 2
    if head_precision not in ("float32", "bfloat16"):  # stereopatch.model.policy.HEAD_PRECISIONS
        print(f"workbench serve: --head-precision must be float32 or bfloat16 (got {head_precision!r})",
              file=sys.stderr)
        return 2
    if _backend_refused(policy, head_backend):
        return 2
    from .rollout.targets import set_default as allow_bridges

    try:
        allow_bridges(allow_bridge)
    except ValueError as e:
        print(f"workbench serve: {e}", file=sys.stderr)
        return 2
    if not is_loopback(host) and not token:
        print(f"workbench serve: refusing to bind {host!r} without a token: a non-loopback address exposes the "
              f"workbench to the network; pass --token-file PATH (or set {TOKEN_ENV}), or bind 127.0.0.1",
              file=sys.stderr)
        return 2
    from .session import open_recordings_root

    try:
        recordings = str(open_recordings_root(recordings))
    except ValueError as e:
        print(f"workbench serve: --recordings: {e}", file=sys.stderr)
        return 2
    limit_malloc_arenas()  # before torch and any thread start
    # the device last: resolving it imports torch (seconds), the refusals above answer at once
    from stereopatch.core.device import DeviceError, resolve_device

    try:
        dev = resolve_device(device)
    except DeviceError as e:
        print(f"workbench serve: {e}", file=sys.stderr)
        return 2
    previous = {s: signal.signal(s, _on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    stops: list[Callable[[], None]] = []  # clean-up, run in reverse order
    try:
        return _run(policy, episodes, host, port, viewer_port, token, allow_host, data_root, recordings, threads,
                    warm, quiet, study, stops, depth_source, str(dev), int(cache_mb), head_precision, head_backend)
    except (_Stop, KeyboardInterrupt):
        return 0
    finally:
        for s in previous:  # a second signal must not cut the clean-up short (it is bounded in time)
            signal.signal(s, signal.SIG_IGN)
        for stop in reversed(stops):
            try:
                stop()
            except Exception as e:  # noqa: BLE001 - report and go on with the rest
                print(f"workbench serve: clean-up: {type(e).__name__}: {e}", file=sys.stderr)
        for s, h in previous.items():
            signal.signal(s, h)


def _backend_refused(policy: tuple[str, ...], backend: str) -> bool:
    """Print why ``--head-backend`` cannot serve these policies (True), or warn about the default set's
    Diffusion Policies, whose heads keep aten under ``onednn`` (False; ``auto`` warns about nothing)."""
    from .session import default_policy_dirs

    from .backends import HEAD_BACKENDS

    if backend not in HEAD_BACKENDS:
        print(f"workbench serve: --head-backend must be auto, aten or onednn (got {backend!r})", file=sys.stderr)
        return True
    if backend != "onednn":  # auto keeps a Diffusion Policy's head (and fusion) on aten, silently
        return False
    from stereopatch.checkpoint.store import read_meta
    from stereopatch.model.policy import head_backend_refusal

    for p in policy or default_policy_dirs():
        try:
            why = head_backend_refusal(read_meta(p)[2].head, backend)
        except (OSError, ValueError):
            continue  # listed with its problem by the session, as without the option
        if why and policy:
            print(f"workbench serve: --head-backend {backend}: policy {str(p)!r}: {why}", file=sys.stderr)
            return True
        if why:
            print(f"workbench serve: warning: --head-backend {backend}: {Path(p).name} keeps its aten head ({why}); "
                  "its fusion runs onednn", file=sys.stderr)
    return False


def _print_ready(info: dict[str, Any], session: Any, recorded: list[dict[str, Any]], backend_line: str) -> None:
    """The startup output: where everything is, what is loaded, then the ready line (``WORKBENCH {json}``)."""
    from . import __version__

    api_url = info["api"]
    print(f"StereoPatch Workbench {__version__}")
    print(f"  landing page + API  {api_url}/")
    print(f"  API docs            {api_url}/docs")
    print(f"  3-D viewer          {info['viewer']}")
    if info["token_required"]:
        print(f"  token required: open {api_url}/?token=<TOKEN> once in the browser (it is kept in a cookie), "
              "or send 'Authorization: Bearer <TOKEN>'")
    print(f"  policies: {', '.join(session.policy_names()) or 'none'}; episodes: {len(session.episode_ids())}")
    print(f"  head backend        {backend_line}")
    bad = sum(1 for r in recorded if r.get("error"))
    print(f"  recordings          {info['recordings']} ({len(recorded)} recorded episodes listed"
          + (f", {bad} of them damaged)" if bad else ")"))
    for m in session.messages:
        print(f"  note: {m}")
    if not session.policy_names() or not session.episode_ids():
        print("  (nothing to show yet: pass --policy DIR / --episodes DIR, or generate sample_data)")
    print("WORKBENCH " + json.dumps(info), flush=True)


def _run(policy: tuple[str, ...], episodes: tuple[str, ...], host: str, port: int, viewer_port: int,
         token: Optional[str], allow_host: tuple[str, ...], data_root: tuple[str, ...], recordings: Optional[str],
         threads: int, warm: bool, quiet: bool, study: tuple[str, ...], stops: list[Callable[[], None]],
         depth_source: str = "rendered", device: str = "cpu", cache_mb: int = 1024,
         head_precision: str = "float32", head_backend: str = "auto") -> int:
    import torch
    import uvicorn

    from . import __version__
    from .access import AccessPolicy
    from .api import ApiConfig, create_app
    from .backends import describe_head_backend, resolve_head_backend
    from .errors import SessionError
    from .rerun_web import RerunWebViewer
    from .session import Session, default_episode_dirs, default_policy_dirs
    from .viewer.app import ViewerApp, client_index_html

    torch.set_num_threads(max(1, int(threads)))
    # a tab that closes while its panels are still being drawn makes viser warn once per queued
    # message ("Queued a ... on a closed connection"): expected, harmless, and not worth a log line
    warnings.filterwarnings("ignore", message=r"Queued a \w+ on a closed connection", category=UserWarning)
    pols = list(policy) if policy else [str(p) for p in default_policy_dirs()]
    eps = list(episodes) if episodes else [str(p) for p in default_episode_dirs()]
    if depth_source != "rendered":  # fail now, not at the first rollout
        from stereopatch.data.depth import make_depth_source

        try:
            make_depth_source(depth_source)
        except (KeyError, ValueError, OSError, ImportError) as e:
            print(f"workbench serve: --depth-source {depth_source}: {e}", file=sys.stderr)
            return 2
    session = Session(pols, eps, data_roots=[Path(r) for r in data_root] if data_root else None,
                      recordings_dir=recordings, device=device, cache_mb=cache_mb, head_precision=head_precision,
                      head_backend=head_backend)

    def close_rollout() -> None:
        from .rollout.service import close_service

        close_service(session)  # a live rollout stops (and its recording closes) before we exit

    stops.append(close_rollout)
    from .rollout.service import service_for

    rollouts = service_for(session)  # registers and lists what earlier runs recorded under --recordings
    rollouts.depth_source = depth_source
    try:
        api_sock = _bind(host, port)
    except OSError as e:
        print(f"workbench serve: cannot bind {host}:{port}: {e}", file=sys.stderr)
        return 2
    stops.append(api_sock.close)
    api_port = api_sock.getsockname()[1]
    uh = _url_host(host)
    api_url = f"http://{uh}:{api_port}"
    access = AccessPolicy.for_server(token, host, allow_host)
    rerun_viewer = RerunWebViewer()
    stops.append(rerun_viewer.stop)
    # viser always binds 127.0.0.1; off loopback the browser goes through the API's proxy
    viewer = ViewerApp(session, host="127.0.0.1", port=viewer_port, links=lambda: {"api": api_url}, access=access)
    stops.append(viewer.stop)
    keeper = MemoryKeeper().start()
    stops.append(keeper.stop)
    viewer.server.on_client_disconnect(keeper.poke)  # a closed tab: collect its GUI (MemoryKeeper)
    if token:
        viewer_url = f"{api_url}/viewer/?websocket=ws://{uh}:{api_port}/viewer/ws"
    else:
        viewer_url = f"http://{uh}:{viewer.port}/"
    from .studies import StudyLibrary, default_study_dirs

    try:
        viewer.studies = StudyLibrary(list(study) if study else default_study_dirs())
    except SessionError as e:
        print(f"workbench serve: --study: {e}", file=sys.stderr)
        return 2
    app = create_app(session, ApiConfig(access=access, viewer_url=viewer_url, viewer_port=viewer.port,
                                        viewer_html=client_index_html, rerun_viewer=rerun_viewer,
                                        version=__version__, extras={"on_change": viewer.refresh_all,
                                                                     "studies": viewer.studies}))
    info = {"event": "ready", "url": f"{api_url}/", "api": api_url, "docs": f"{api_url}/docs",
            "viewer": viewer_url, "api_port": api_port, "viewer_port": viewer.port, "pid": os.getpid(),
            "policies": session.policy_names(), "episodes": len(session.episode_ids()),
            "token_required": bool(token), "recordings": recordings, "recorded": len(rollouts.recordings),
            "head_backend": {"requested": head_backend, "act": resolve_head_backend(head_backend, "act", device)}}
    _print_ready(info, session, rollouts.recordings, describe_head_backend(head_backend, device))
    if warm and session.loadable_policy_names():
        def warm_up() -> None:
            try:
                session.policy(session.loadable_policy_names()[0])
            except Exception as e:  # noqa: BLE001 - shown as a note; the UI reports it too
                session.messages.append(str(e))

        threading.Thread(target=warm_up, daemon=True, name="warm-policy").start()
    # on a signal, requests still running get GRACE_S seconds to finish before the clean-up
    config = uvicorn.Config(app, log_level="warning" if quiet else "info", access_log=not quiet, ws="websockets-sansio",
                            lifespan="off", timeout_graceful_shutdown=GRACE_S)
    for name in ("uvicorn.access", "uvicorn.error"):
        logging.getLogger(name).addFilter(_RedactTokens())
    # uvicorn handles SIGTERM/SIGINT while it runs (graceful shutdown), then restores our handler and
    # raises the signal again: _on_signal turns that into _Stop, and serve() cleans up
    # what exists now lives as long as the server: moved out of the collector's sight, a full
    # collection (MemoryKeeper) scans only what came later (here ~50 ms instead of ~300 ms)
    import gc

    gc.collect()
    gc.freeze()
    uvicorn.Server(config).run(sockets=[api_sock])
    return 0
