"""Start and stop a real ``workbench serve`` subprocess (127.0.0.1, ephemeral ports), by its handle."""

from __future__ import annotations

import json
import os
import select
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path


class Served:
    """A running ``workbench serve``; ``info`` is its ready line (urls, ports)."""

    def __init__(self, args: list[str], timeout: float = 90.0, cwd: str | None = None,
                 env: dict[str, str] | None = None, quiet: bool = True):
        exe = Path(sys.executable).parent / "workbench"
        # a fresh recordings root per server unless given (--recordings or env), as a new temporary one was
        self._recordings = None if "--recordings" in args else tempfile.mkdtemp(prefix="served-recordings-")
        rec = {"WORKBENCH_RECORDINGS": self._recordings} if self._recordings else {}
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **rec, **(env or {})}
        self.proc = subprocess.Popen([str(exe), "serve", "--port", "0", "--viewer-port", "0", *(["--quiet"] if quiet else []), *args],
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=cwd)
        self.lines: list[str] = []
        self.info: dict | None = None
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            line = self.proc.stdout.readline()
            if not line:
                if self.proc.poll() is not None:
                    break
                continue
            self.lines.append(line)
            if line.startswith("WORKBENCH "):
                self.info = json.loads(line[len("WORKBENCH "):])
                break
        if self.info is None:
            self.stop()
            raise RuntimeError("workbench serve did not start:\n" + "".join(self.lines))
        # keep draining the output so the server never blocks on a full pipe
        self._drain = threading.Thread(target=self._read, daemon=True)
        self._drain.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line)

    @property
    def api(self) -> str:
        return self.info["api"]

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        if self._recordings:
            shutil.rmtree(self._recordings, ignore_errors=True)

    def __enter__(self) -> "Served":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def chunked_upload(port: int, total: int, chunk: int = 1 << 16) -> tuple[int, bytes]:
    """Send a chunked body of ``total`` bytes as long as the server reads it; stop at its first
    answer. Returns (bytes sent, the answer's first bytes)."""
    s = socket.create_connection(("127.0.0.1", port), timeout=30)
    s.sendall(b"POST /api/diagnostics/saliency HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
              b"Transfer-Encoding: chunked\r\n\r\n")
    piece = f"{chunk:x}\r\n".encode() + b" " * chunk + b"\r\n"
    sent, answer = 0, b""
    try:
        end = time.monotonic() + 120
        while sent < total and time.monotonic() < end:
            r, w, _ = select.select([s], [s], [], 5)
            if r:
                answer = s.recv(4096)
                break
            if w:
                try:
                    s.sendall(piece)
                except OSError:
                    break
                sent += chunk
        if not answer:
            if sent >= total:
                s.sendall(b"0\r\n\r\n")
            s.settimeout(60)
            try:
                answer = s.recv(4096)
            except OSError:
                pass
    finally:
        s.close()
    return sent, answer
