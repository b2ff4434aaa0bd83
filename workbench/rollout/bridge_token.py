"""The robot bridge's token: where ``workbench bridge`` writes the one it generates, how a client
finds it (docs/rollout.md, "Security").

``workbench bridge`` requires a token unless ``--no-token`` is given on loopback. Without
``--token`` / ``--token-file`` / ``$WORKBENCH_BRIDGE_TOKEN`` it generates one and writes it to
:func:`default_token_path` for its port (``$XDG_RUNTIME_DIR/workbench/bridge-PORT.token``, else
``~/.cache/workbench/bridge-PORT.token``; the folder 0700, the file 0600), prints that path (never
the token) and removes the file when it stops. A client (:func:`client_token`) takes, in this
order: the token it is given, a token file it is given, ``$WORKBENCH_BRIDGE_TOKEN``, and for a
loopback bridge the default file of that port, if it exists.
"""

from __future__ import annotations

import os
import secrets
import stat
from pathlib import Path
from urllib.parse import urlsplit

from ..access import check_token_text
from ..netutil import is_loopback

TOKEN_ENV = "WORKBENCH_BRIDGE_TOKEN"


def token_dir() -> Path:
    """The folder generated bridge tokens go to: ``$XDG_RUNTIME_DIR/workbench`` (a per-user folder
    of the session) when that is set, else ``~/.cache/workbench``."""
    run = os.environ.get("XDG_RUNTIME_DIR")
    if run and os.path.isdir(run):
        return Path(run) / "workbench"
    return Path.home() / ".cache" / "workbench"


def default_token_path(port: int) -> Path:
    """Where the bridge on ``port`` writes the token it generated."""
    return token_dir() / f"bridge-{int(port)}.token"


def new_token() -> str:
    return secrets.token_urlsafe(24)


def write_token_file(path: Path, token: str) -> Path:
    """Write ``token`` to ``path`` (one line) as a 0600 file, its folder created 0700 if missing;
    the file is replaced atomically, so that it never exists with other rights or half written."""
    path = Path(path).expanduser()
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.fchmod(fd, 0o600)  # whatever the umask
        os.write(fd, (token + "\n").encode())
        os.fsync(fd)
    finally:
        os.close(fd)
    try:
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def read_token_file(path: str | os.PathLike[str], *, private: bool = False) -> str:
    """The token in ``path`` (one line, 8+ characters without spaces). ``private``: refuse a file
    that other users may read (what the bridge does with its own token file). Raises ValueError
    saying what is wrong."""
    p = Path(path).expanduser()
    try:
        text = p.read_text(encoding="utf-8")
        mode = p.stat().st_mode
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"cannot read the token file {str(p)!r}: {e}") from None
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if len(lines) != 1:
        raise ValueError(f"the token file {str(p)!r} must hold the token on one line (found {len(lines)} lines)")
    if private and mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ValueError(f"the token file {str(p)!r} is open to other users (mode {stat.S_IMODE(mode):04o}); "
                         f"chmod 600 it")
    try:
        return check_token_text(lines[0])
    except ValueError as e:
        raise ValueError(f"the token file {str(p)!r}: {e}") from None


def client_token(url: str, token: str | None = None, token_file: str | None = None) -> str | None:
    """The token a client presents to the bridge at ``url`` (see the module docstring), or None."""
    if token:
        return token
    if token_file:
        return read_token_file(token_file)
    env = os.environ.get(TOKEN_ENV, "").strip()
    if env:
        return env
    try:
        u = urlsplit(url)
        host, port = u.hostname, u.port
    except ValueError:
        return None
    if host and port and is_loopback(host):
        p = default_token_path(port)
        if p.is_file():
            return read_token_file(p)
    return None
