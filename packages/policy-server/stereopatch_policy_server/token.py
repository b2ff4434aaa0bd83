"""The policy server's token: where the server writes the one it generates, how a client finds it.

``stereopatch-policy-server`` requires a token unless ``--no-token`` is given on loopback. Without
``--token-file`` or ``$STEREOPATCH_POLICY_TOKEN`` it generates one and writes it to
:func:`default_token_path` for its port (``$XDG_RUNTIME_DIR/workbench/policy-PORT.token``, else
``~/.cache/workbench/policy-PORT.token``; the folder 0700, the file 0600, written atomically),
prints that path (never the token) and removes the file when it stops. A client
(:func:`client_token`) takes, in this order: the token it is given, a token file it is given,
``$STEREOPATCH_POLICY_TOKEN``, and for a loopback server the default file of that port, if it exists.
"""

from __future__ import annotations

import ipaddress
import os
import secrets
import stat
from pathlib import Path
from urllib.parse import urlsplit

TOKEN_ENV = "STEREOPATCH_POLICY_TOKEN"


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def token_dir() -> Path:
    run = os.environ.get("XDG_RUNTIME_DIR")
    if run and os.path.isdir(run):
        return Path(run) / "workbench"
    return Path.home() / ".cache" / "workbench"


def default_token_path(port: int) -> Path:
    """Where the server on ``port`` writes the token it generated."""
    return token_dir() / f"policy-{int(port)}.token"


def new_token() -> str:
    return secrets.token_urlsafe(24)


def check_token_text(token: str) -> str:
    """The token itself, or ValueError (8+ characters, no spaces)."""
    if not isinstance(token, str) or len(token) < 8 or any(c.isspace() for c in token):
        raise ValueError("the token must be at least 8 characters without spaces")
    return token


def write_token_file(path: str | os.PathLike[str], token: str) -> Path:
    """Write ``token`` (one line) to ``path`` as a 0600 file (its folder created 0700), atomically."""
    path = Path(path).expanduser()
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.fchmod(fd, 0o600)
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
    """The token in ``path``; ``private`` refuses a file other users may read. ValueError says why."""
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
        raise ValueError(f"the token file {str(p)!r} is open to other users (mode {stat.S_IMODE(mode):04o}); chmod 600 it")
    try:
        return check_token_text(lines[0])
    except ValueError as e:
        raise ValueError(f"the token file {str(p)!r}: {e}") from None


def client_token(url: str, token: str | None = None, token_file: str | None = None) -> str | None:
    """The token a client presents to the server at ``url`` (see the module docstring), or None."""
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
