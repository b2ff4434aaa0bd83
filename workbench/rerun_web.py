"""rerun's web viewer for exported recordings, served by the API itself (no rerun process stays up).

The web viewer (an HTML page, its JavaScript and a WebAssembly build) ships inside the ``rerun``
command-line binary of the rerun-sdk wheel. On the first request for it, :class:`RerunWebViewer`
starts ``rerun --serve-web --bind 127.0.0.1 --web-viewer-port W <an http URL>`` once (given an
HTTP URL, rerun only hosts the web viewer: no gRPC server, nothing loaded), copies the viewer's
files into a private temporary folder and stops the process at once (its own process group, by its
handle): one rerun process at most, for a second or two, then none. (Kept running on a *file*,
rerun 0.41 keeps one CPU core busy for as long as it lives.) The process runs with a private rerun
config that has analytics off and without the workbench token in its environment.

The API then serves those files under ``/rerun/`` with a Content-Security-Policy that lets the page
talk to its own origin only, so the viewer's own usage reporting, update check and web fonts never
leave the machine, and the page loads a recording straight from the API
(``/rerun/?url=<API>/api/recordings/<id>.rrd?key=K``: the viewer fetches without cookies, so a
token-protected server adds the recording's download key, ``AccessPolicy.recording_key``).
Everything here binds 127.0.0.1; rerun's Python ``serve_*`` functions bind 0.0.0.0 and are never used.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
import uuid
from pathlib import Path
from typing import Optional
from urllib.parse import quote

ASSETS = ("index.html", "re_viewer.js", "re_viewer_bg.wasm")  # what the page needs
OPTIONAL = ("favicon.ico", "apple-touch-icon.png")
MEDIA = {".html": "text/html; charset=utf-8", ".js": "application/javascript", ".wasm": "application/wasm",
         ".ico": "image/x-icon", ".png": "image/png"}
# the page may talk to its own origin only (wasm needs 'wasm-unsafe-eval'; the page has inline scripts/styles)
CSP = ("default-src 'self'; script-src 'self' 'unsafe-inline' 'wasm-unsafe-eval'; style-src 'self' 'unsafe-inline'; "
       "img-src 'self' data: blob:; font-src 'self' data:; connect-src 'self'; worker-src 'self' blob:; "
       "frame-ancestors 'none'; base-uri 'none'; form-action 'none'")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def rerun_cli() -> Optional[str]:
    """The ``rerun`` viewer binary the rerun-sdk wheel ships (``rerun_cli/rerun``; started directly so
    that stopping it stops the viewer, not only a Python wrapper), else ``rerun`` beside this Python
    or on PATH."""
    try:
        import rerun_cli

        binary = Path(rerun_cli.__file__).resolve().parent / "rerun"
        if binary.is_file() and os.access(binary, os.X_OK):
            return str(binary)
    except ImportError:
        pass
    here = Path(sys.executable).parent / "rerun"
    return str(here) if here.is_file() else shutil.which("rerun")


def quiet_env(home: Path) -> dict[str, str]:
    """The environment of a rerun process: this one's, with a private rerun config (analytics off)
    under ``home`` and without the workbench token."""
    cfg = home / "config" / "rerun"
    cfg.mkdir(parents=True, exist_ok=True)
    # the shape rerun itself writes (`rerun analytics disable`); a file it cannot read counts as "on"
    (cfg / "analytics.json").write_text(json.dumps({
        "analytics_id": uuid.uuid4().hex, "analytics_enabled": False, "metadata": {},
        "config_file_path": str(cfg / "analytics.json"), "data_dir_path": str(home / "data" / "rerun" / "analytics")}))
    env = {k: v for k, v in os.environ.items() if k != "WORKBENCH_TOKEN"}
    env.update({"XDG_CONFIG_HOME": str(home / "config"), "XDG_DATA_HOME": str(home / "data"),
                "XDG_CACHE_HOME": str(home / "cache"), "RERUN_ANALYTICS": "false"})
    return env


class RerunWebViewer:
    """rerun's web viewer files, copied out of the ``rerun`` binary on first use (see the module
    docstring). :meth:`asset` gives a file; :meth:`page` the viewer's address for a recording."""

    def __init__(self, start_timeout: float = 30.0):
        self.start_timeout = float(start_timeout)
        self._lock = threading.Lock()
        self._dir: Optional[tempfile.TemporaryDirectory] = None
        self._proc: Optional[subprocess.Popen] = None
        self.starts = 0  # rerun processes started so far (one per server, unless copying failed)

    @staticmethod
    def page(rrd_url: str) -> str:
        """The viewer's path on the API for the recording at ``rrd_url`` (an absolute http URL)."""
        return f"/rerun/?url={quote(rrd_url, safe='')}"

    def url(self, rrd_url: str) -> str:
        """Make sure the files are there (RuntimeError when rerun is missing or fails); the page path."""
        self.folder()
        return self.page(rrd_url)

    def asset(self, name: str) -> Optional[Path]:
        """The file ``name`` of the viewer (``index.html`` for the page), or None when it has none."""
        if name not in ASSETS + OPTIONAL:
            return None
        p = self.folder() / name
        return p if p.is_file() else None

    def folder(self) -> Path:
        with self._lock:
            if self._dir is None:
                d = tempfile.TemporaryDirectory(prefix="workbench-rerun-web-")
                try:
                    self._copy(Path(d.name))
                except BaseException:
                    d.cleanup()
                    raise
                self._dir = d
            return Path(self._dir.name) / "files"

    def _copy(self, root: Path) -> None:
        exe = rerun_cli()
        if exe is None:
            raise RuntimeError("the `rerun` command-line tool is not installed (pip install rerun-sdk)")
        out = root / "files"
        out.mkdir()
        web = _free_port()
        # an HTTP URL argument: rerun hosts the web viewer only (no gRPC server, nothing loaded)
        cmd = [exe, "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web), "http://127.0.0.1/none.rrd"]
        self._proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL, env=quiet_env(root / "home"), start_new_session=True)
        self.starts += 1
        try:
            end = time.monotonic() + self.start_timeout
            while True:
                if self._proc.poll() is not None:
                    raise RuntimeError(f"rerun's web viewer exited with status {self._proc.returncode}")
                try:
                    with socket.create_connection(("127.0.0.1", web), timeout=0.5):
                        break
                except OSError:
                    if time.monotonic() > end:
                        raise RuntimeError("rerun's web viewer did not start in time") from None
                    time.sleep(0.1)
            for name in ASSETS + OPTIONAL:
                path = "" if name == "index.html" else name
                try:
                    with urllib.request.urlopen(f"http://127.0.0.1:{web}/{path}", timeout=60) as r, \
                            open(out / name, "wb") as f:
                        shutil.copyfileobj(r, f, 1 << 20)
                except urllib.error.HTTPError as e:
                    (out / name).unlink(missing_ok=True)
                    if name in ASSETS:
                        raise RuntimeError(f"rerun's web viewer has no {name} (HTTP {e.code})") from None
        finally:
            _end(self._proc)
            self._proc = None

    @property
    def running(self) -> bool:
        """A rerun process is up (only while the files are being copied)."""
        p = self._proc
        return p is not None and p.poll() is None

    def stop(self) -> None:
        """Remove the copied files (a copy in progress stops its rerun process itself)."""
        p = self._proc
        if p is not None:
            _end(p)
        with self._lock:
            d, self._dir = self._dir, None
        if d is not None:
            d.cleanup()


def _end(proc: subprocess.Popen) -> None:
    """Stop a process started with ``start_new_session`` and its process group, by its handle."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        if proc.poll() is not None:
            return  # reaped: its pid may belong to someone else by now, signal nothing
        try:
            os.killpg(proc.pid, sig)  # the group this Popen created
        except (ProcessLookupError, PermissionError):
            pass
        try:
            proc.wait(timeout=5)
            return
        except subprocess.TimeoutExpired:
            continue
