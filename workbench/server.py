"""``workbench serve``: the API + landing page (FastAPI on uvicorn) and the viser viewer, one process.

Binds 127.0.0.1 unless ``--host`` says otherwise; a non-loopback bind needs ``--token`` (it refuses
to start without one), and then the viewer is reachable only through the API's token-checked proxy
(``/viewer/``) while viser itself stays on 127.0.0.1. Startup is quick: policies are described, not
loaded; the first policy loads in the background (progress shows in the viewer).
"""

from __future__ import annotations

import json
import socket
import sys
import threading
from pathlib import Path
from typing import Annotated, Optional
from urllib.parse import quote

import tyro

from .netutil import is_loopback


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


def serve(policy: tuple[str, ...] = (), episodes: tuple[str, ...] = (), host: str = "127.0.0.1", port: int = 8000,
          viewer_port: int = 8080, token: Optional[str] = None, data_root: tuple[str, ...] = (),
          recordings: Optional[str] = None, threads: int = 1, warm: bool = True, quiet: bool = False,
          allow_bridge: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = (),
          study: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()) -> int:
    """Start the browser workbench: HTTP API + landing page, and the 3-D viewer.

    Args:
        policy: policy checkpoint folders (default: every folder in sample_data/policies).
        episodes: episode folders or folders of them (default: every folder in sample_data/episodes).
        host: address to bind; anything but loopback requires --token.
        port: port of the API and landing page (0: any free port).
        viewer_port: port of the viser viewer (0: any free port; viser moves on when it is busy).
        token: shared secret every request and the viewer connection must carry (required off loopback).
        data_root: folders that paths given in the UI/API must stay inside (default: sample_data and the folders given above).
        recordings: folder for exported .rrd recordings (default: a temporary folder).
        threads: torch CPU threads for inference (1 keeps a small machine responsive).
        warm: load the first policy in the background right after startup.
        quiet: less logging from uvicorn.
        allow_bridge: ``HOST:PORT`` of a robot bridge rollouts may connect to (repeatable). Without it
            only loopback bridges are allowed; with it, only the listed ones.
        study: a study folder (``stereopatch study run --out DIR``) for the Studies panel and
            /api/studies (repeatable; default: every study under sample_data/studies).
    """
    if not is_loopback(host) and not token:
        print(f"workbench serve: refusing to bind {host!r} without --token: a non-loopback address exposes the "
              "workbench to the network; pass --token SECRET (or bind 127.0.0.1)", file=sys.stderr)
        return 2
    if token is not None and (len(token) < 8 or any(c.isspace() for c in token)):
        print("workbench serve: --token must be at least 8 characters without spaces", file=sys.stderr)
        return 2
    from .rollout.targets import set_default as allow_bridges

    try:
        allow_bridges(allow_bridge)
    except ValueError as e:
        print(f"workbench serve: {e}", file=sys.stderr)
        return 2
    import torch
    import uvicorn

    from . import __version__
    from .api import ApiConfig, create_app
    from .errors import SessionError
    from .record import RerunWebViewer
    from .session import Session, default_episode_dirs, default_policy_dirs
    from .viewer.app import ViewerApp, client_index_html

    torch.set_num_threads(max(1, int(threads)))
    pols = list(policy) if policy else [str(p) for p in default_policy_dirs()]
    eps = list(episodes) if episodes else [str(p) for p in default_episode_dirs()]
    session = Session(pols, eps, data_roots=[Path(r) for r in data_root] if data_root else None,
                      recordings_dir=recordings)
    try:
        api_sock = _bind(host, port)
    except OSError as e:
        print(f"workbench serve: cannot bind {host}:{port}: {e}", file=sys.stderr)
        return 2
    api_port = api_sock.getsockname()[1]
    uh = _url_host(host)
    api_url = f"http://{uh}:{api_port}"
    q = f"?token={quote(token)}" if token else ""
    # off loopback viser stays on 127.0.0.1 and the browser goes through the API's proxy
    viewer = ViewerApp(session, host="127.0.0.1" if token or is_loopback(host) else host, port=viewer_port,
                       links=lambda: {"api": api_url, "query": q})
    if token:
        ws = f"ws://{uh}:{api_port}/viewer/ws{q}"
        viewer_url = f"{api_url}/viewer/{q}&websocket={quote(ws, safe='')}"
    else:
        viewer_url = f"http://{uh}:{viewer.port}/"
    from .studies import StudyLibrary, default_study_dirs

    try:
        viewer.studies = StudyLibrary(list(study) if study else default_study_dirs())
    except SessionError as e:
        print(f"workbench serve: --study: {e}", file=sys.stderr)
        return 2
    rerun_viewer = RerunWebViewer()
    app = create_app(session, ApiConfig(token=token, viewer_url=viewer_url, viewer_port=viewer.port,
                                        viewer_html=client_index_html, rerun_viewer=rerun_viewer,
                                        version=__version__, extras={"on_change": viewer.refresh_all,
                                                                            "studies": viewer.studies}))
    info = {"event": "ready", "url": f"{api_url}/{q}", "api": api_url, "docs": f"{api_url}/docs{q}",
            "viewer": viewer_url, "api_port": api_port, "viewer_port": viewer.port,
            "policies": session.policy_names(), "episodes": len(session.episode_ids()),
            "token_required": bool(token)}
    print(f"StereoPatch Workbench {__version__}")
    print(f"  landing page + API  {api_url}/{q}")
    print(f"  API docs            {api_url}/docs{q}")
    print(f"  3-D viewer          {viewer_url}")
    print(f"  policies: {', '.join(session.policy_names()) or 'none'}; episodes: {len(session.episode_ids())}")
    for m in session.messages:
        print(f"  note: {m}")
    if not session.policy_names() or not session.episode_ids():
        print("  (nothing to show yet: pass --policy DIR / --episodes DIR, or generate sample_data)")
    print("WORKBENCH " + json.dumps(info), flush=True)
    if warm and session.loadable_policy_names():
        def warm_up() -> None:
            try:
                session.policy(session.loadable_policy_names()[0])
            except Exception as e:  # noqa: BLE001 - shown as a note; the UI reports it too
                session.messages.append(str(e))

        threading.Thread(target=warm_up, daemon=True, name="warm-policy").start()
    config = uvicorn.Config(app, log_level="warning" if quiet else "info", access_log=not quiet, ws="websockets-sansio",
                            lifespan="off")
    server = uvicorn.Server(config)
    try:
        server.run(sockets=[api_sock])
    except KeyboardInterrupt:
        pass
    finally:
        from .rollout.service import close_service

        close_service(session)  # a live rollout stops (and its recording closes) before we exit
        rerun_viewer.stop()
        viewer.stop()
    return 0
