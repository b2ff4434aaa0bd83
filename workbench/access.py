"""Who may talk to the workbench: one policy for the API server and the viewer's websocket.

:class:`AccessPolicy` decides on a request from its headers and query string alone (no web
framework here; ``workbench/api/auth.py`` applies it to the API, ``workbench/viewer/app.py`` to
viser's websocket):

- **Host** (DNS rebinding): the ``Host`` header must be an IP address or one of the allowed names
  (``localhost`` and the names given with ``serve --allow-host``). A page on ``evil.example`` whose
  name was re-pointed at 127.0.0.1 sends ``Host: evil.example`` and is refused.
- **Origin** (other web pages): a request that carries an ``Origin`` must come from the very origin
  it is sent to (scheme, host and port). ``Origin: null`` (sandboxed frames, files) is refused, and
  so is any non-navigation request a browser marks ``Sec-Fetch-Site: cross-site``.
- **Token** (with ``--token-file`` / ``WORKBENCH_TOKEN``): header ``Authorization: Bearer T`` or
  ``X-Workbench-Token: T``, the ``workbench_token`` cookie, or ``?token=T`` (accepted, but kept out
  of the access log). The API's viewer proxy proves itself to viser with a per-process secret
  instead. A recording download may carry ``?key=K`` instead of the token, where K is an HMAC of the
  recording id under another per-process secret: rerun's web viewer fetches recordings without
  cookies, and K opens that one file only.
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import re
import secrets
from dataclasses import dataclass, field
from typing import Iterable, Mapping, Optional
from urllib.parse import parse_qs, urlsplit

TOKEN_COOKIE = "workbench_token"
TOKEN_ENV = "WORKBENCH_TOKEN"
PROXY_HEADER = "x-workbench-proxy"
LOOPBACK_NAMES = frozenset({"localhost"})
# token=/key= values, also percent-encoded inside another parameter (``?url=...%3Fkey%3DK``)
_TOKEN_IN_TEXT = re.compile(r"((?:^|[?&\s]|%3[Ff]|%26)(?:token|key)(?:=|%3[Dd]))(?:(?!%26)[^&\s\"'])*")


@dataclass(frozen=True)
class Denied:
    """Why a request is refused: HTTP ``status`` and a message that says what to do."""

    status: int
    detail: str


def redact(text: str) -> str:
    """``text`` with the values of ``token=`` and ``key=`` query parameters replaced by ``***``."""
    return _TOKEN_IN_TEXT.sub(r"\1***", text)


def header_map(pairs: Iterable[tuple[str, str]]) -> dict[str, str]:
    """Header (name, value) pairs as a dict with lower-case names; a repeated header's values are
    joined (``, ``; cookies ``; ``), so that two ``Host`` or ``Origin`` headers read as malformed."""
    out: dict[str, str] = {}
    for k, v in pairs:
        k = k.lower()
        out[k] = f"{out[k]}{'; ' if k == 'cookie' else ', '}{v}" if k in out else v
    return out


def split_host(value: str) -> tuple[str, Optional[int]]:
    """``(host, port)`` of a Host header value (``name``, ``name:port``, ``1.2.3.4:port``,
    ``[v6]:port``); the host lower-cased without a trailing dot. Raises ValueError when malformed."""
    v = value.strip()
    if not v:
        raise ValueError("empty host")
    if v.startswith("["):
        end = v.find("]")
        if end < 0:
            raise ValueError(f"malformed host {value!r}")
        host, rest = v[1:end], v[end + 1:]
        if rest and not rest.startswith(":"):
            raise ValueError(f"malformed host {value!r}")
        port_s = rest[1:] if rest else ""
    elif v.count(":") > 1:
        raise ValueError(f"malformed host {value!r} (an IPv6 address needs brackets)")
    else:
        host, _, port_s = v.partition(":")
    if port_s:
        if not port_s.isdigit() or not 0 < int(port_s) < 65536:
            raise ValueError(f"malformed port in host {value!r}")
    host = host.lower().rstrip(".")
    if not host or any(c in host for c in "/\\@ ?#,"):
        raise ValueError(f"malformed host {value!r}")
    return host, int(port_s) if port_s else None


def is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
        return True
    except ValueError:
        return False


def token_of(headers: Mapping[str, str], query: str) -> Optional[str]:
    """The token a request carries (header, then query, then cookie), or None."""
    auth = headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        return auth[7:].strip()
    if headers.get("x-workbench-token"):
        return headers["x-workbench-token"]
    q = parse_qs(query).get("token")
    if q:
        return q[0]
    for part in headers.get("cookie", "").split(";"):  # by hand: other sites' odd cookies on the host stay harmless
        k, _, v = part.strip().partition("=")
        if k == TOKEN_COOKIE:
            return v.strip('"')
    return None


def check_token_text(token: str) -> str:
    """The token itself, or ValueError saying what is wrong with it (8+ characters, no spaces)."""
    if len(token) < 8 or any(c.isspace() for c in token):
        raise ValueError("the token must be at least 8 characters without spaces")
    return token


def _same(a: str, b: Optional[str]) -> bool:
    return b is not None and hmac.compare_digest(a.encode(), b.encode())


@dataclass
class AccessPolicy:
    """The checks above. ``token`` None: no token; ``allowed_hosts`` None: no Host check (an app
    built in-process, e.g. by tests; ``workbench serve`` always sets it)."""

    token: Optional[str] = None
    allowed_hosts: Optional[frozenset[str]] = None
    proxy_secret: str = field(default_factory=lambda: secrets.token_urlsafe(32), repr=False)
    key_secret: bytes = field(default_factory=lambda: secrets.token_bytes(32), repr=False)

    @classmethod
    def for_server(cls, token: Optional[str], bind_host: str, allow_hosts: Iterable[str] = (),
                   **kw) -> "AccessPolicy":
        """The policy ``workbench serve`` uses: IP literals, ``localhost``, the bind name (when it is
        a name) and ``allow_hosts``."""
        names = set(LOOPBACK_NAMES)
        for h in [bind_host, *allow_hosts]:
            h = h.strip().lower().rstrip(".")
            if h and not is_ip(h) and h not in ("0.0.0.0", "::"):
                names.add(h)
        return cls(token=token, allowed_hosts=frozenset(names), **kw)

    # -- single checks ---------------------------------------------------------------------------

    def host_problem(self, host: Optional[str]) -> Optional[Denied]:
        if self.allowed_hosts is None or host is None:  # no Host header: not a browser (HTTP/1.0)
            return None
        try:
            name, _ = split_host(host)
        except ValueError as e:
            return Denied(400, f"bad Host header: {e}")
        if is_ip(name) or name in self.allowed_hosts:
            return None
        return Denied(400, f"Host {host!r} is not served here (protection against DNS rebinding); use an IP "
                           f"address or one of {sorted(self.allowed_hosts)}, or start the server with "
                           f"--allow-host {name}")

    def origin_problem(self, origin: Optional[str], host: Optional[str]) -> Optional[Denied]:
        if origin is None:
            return None
        if origin.strip().lower() == "null":
            return Denied(403, "requests from pages without an origin (sandboxed frames, local files) are refused")
        u = urlsplit(origin.strip())
        try:
            o_host, o_port = u.hostname, u.port
        except ValueError:
            return Denied(403, f"malformed Origin {origin!r}")
        if u.scheme not in ("http", "https") or not o_host:
            return Denied(403, f"malformed Origin {origin!r}")
        default = 443 if u.scheme == "https" else 80
        if host is not None:
            try:
                h_host, h_port = split_host(host)
            except ValueError as e:
                return Denied(400, f"bad Host header: {e}")
            if o_host.lower().rstrip(".") == h_host and (o_port or default) == (h_port or default):
                return None
        return Denied(403, f"cross-origin request from {origin} refused: open the workbench's own pages instead")

    def token_ok(self, headers: Mapping[str, str], query: str) -> bool:
        return self.token is None or _same(self.token, token_of(headers, query))

    def recording_key(self, rid: str) -> str:
        """The ``?key=`` that opens the download of recording ``rid`` (and nothing else) without the token."""
        return hmac.new(self.key_secret, rid.encode(), hashlib.sha256).hexdigest()[:32]

    # -- whole requests --------------------------------------------------------------------------

    def check(self, headers: Mapping[str, str], query: str, *, websocket: bool = False,
              recording: Optional[str] = None) -> Optional[Denied]:
        """The first problem of a request, or None when it may pass. ``headers``: lower-case names;
        ``recording``: the id when the request downloads a recording (then ``?key=`` may stand in for
        the token)."""
        host = headers.get("host")
        d = self.host_problem(host)
        if d is None:
            d = self.origin_problem(headers.get("origin"), host)
        if d is None and not websocket and headers.get("sec-fetch-site") == "cross-site" \
                and headers.get("sec-fetch-mode") != "navigate":
            d = Denied(403, "cross-site request refused: open the workbench's own pages instead")
        if d is not None:
            return d
        if self.token_ok(headers, query):
            return None
        if recording is not None and _same(self.recording_key(recording), (parse_qs(query).get("key") or [None])[0]):
            return None
        return Denied(401, "this workbench needs its token: header 'Authorization: Bearer TOKEN' or "
                           "'X-Workbench-Token: TOKEN', or open a page once with '?token=TOKEN' (kept in a cookie)")

    def check_viewer(self, headers: Mapping[str, str], query: str) -> Optional[Denied]:
        """A websocket connection straight to viser: Host and Origin as above; with a token, the token
        or the API proxy's secret."""
        if _same(self.proxy_secret, headers.get(PROXY_HEADER)):
            return self.host_problem(headers.get("host"))
        return self.check(headers, query, websocket=True)
