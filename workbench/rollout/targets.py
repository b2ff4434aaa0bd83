"""Which robot bridges this process may connect to: the operator's ``--allow-bridge`` list.

A rollout target ``ws://HOST:PORT`` comes from whoever starts a rollout (the HTTP API, the
viewer's Rollout tab, the ``workbench rollout`` command line). Before any connection is made it is
checked here:

- it must be ``ws://HOST:PORT`` or ``wss://HOST:PORT``, at most followed by a single ``/``: no user
  information, no other path, no query or fragment (a bridge needs none, and so nothing a user
  types ends up in the request line another service on that port would read);
- with no ``--allow-bridge`` (the default) HOST must be a loopback address (127.0.0.0/8, ``::1``)
  or ``localhost``, any port. Names are not resolved and shorthand forms (``127.1``, ``0``,
  decimal or hex addresses) are refused, so nothing off this machine is reachable;
- with ``--allow-bridge HOST:PORT`` (repeatable) exactly the listed pairs are allowed and nothing
  else, loopback included. Hosts compare case-insensitively, IP addresses in canonical form
  (``[0:0::1]`` is ``[::1]``); a listed name is matched as written, not resolved.

A refused target raises :class:`TargetRefused` (the API answers 403) without touching the network.
A failure to reach an allowed one reads the same whatever the cause
(``bridge_client.BridgeUnreachable``), so the API cannot be used to probe ports.

``workbench serve`` and ``workbench rollout`` install their list with :func:`set_default` at
start-up (one list per process); :func:`check` (called where environments are opened) uses it.
"""

from __future__ import annotations

import ipaddress
import re
import threading
from dataclasses import dataclass
from typing import Iterable
from urllib.parse import urlsplit

from ..netutil import is_loopback

_NAME = re.compile(r"^[a-z0-9]([a-z0-9-]{0,62})(\.[a-z0-9]([a-z0-9-]{0,62}))*$")
_FORM = "expected ws://HOST:PORT (or wss://), with nothing after the port but an optional '/'"


class TargetRefused(ValueError):
    """A rollout target this process will not connect to (the message says why)."""


def _host(host: str) -> str:
    """Canonical HOST (lower case; IP addresses in their compressed form); ValueError if it is
    neither an IP address nor a DNS name."""
    h = host.strip().lower()
    try:
        return str(ipaddress.ip_address(h))
    except ValueError:
        pass
    if not _NAME.match(h) or len(h) > 253:
        raise ValueError(f"{host!r} is not an IP address or host name")
    return h


def _port(text: str) -> int:
    if not text.isdigit() or not 1 <= int(text) <= 65535:
        raise ValueError(f"the port must be a number in 1..65535, got {text!r}")
    return int(text)


@dataclass(frozen=True)
class AllowList:
    """The bridges allowed: ``pairs`` of (canonical host, port); empty means loopback hosts only."""

    pairs: frozenset[tuple[str, int]] = frozenset()

    @classmethod
    def parse(cls, specs: Iterable[str]) -> "AllowList":
        """``HOST:PORT`` strings (IPv6 in brackets: ``[::1]:8765``); ValueError for a bad one."""
        pairs = set()
        for spec in specs:
            s = str(spec).strip()
            host, sep, port = s.rpartition(":")
            if host.startswith("[") and host.endswith("]"):
                host = host[1:-1]
                if ":" not in host:
                    host = "?"  # brackets are for IPv6 only
            elif ":" in host:
                host = "?"  # a bare IPv6 address is ambiguous with the port
            if not sep or not host or not port:
                raise ValueError(f"--allow-bridge {s!r}: expected HOST:PORT (IPv6 as [ADDRESS]:PORT)")
            try:
                pairs.add((_host(host), _port(port)))
            except ValueError as e:
                raise ValueError(f"--allow-bridge {s!r}: expected HOST:PORT ({e})") from None
        return cls(frozenset(pairs))

    def describe(self) -> str:
        if not self.pairs:
            return "loopback bridges only (no --allow-bridge given)"
        return f"{len(self.pairs)} bridge(s) listed with --allow-bridge"

    def check(self, url: str) -> tuple[str, int]:
        """(host, port) of an allowed ``ws://HOST:PORT`` target; TargetRefused otherwise."""
        if not isinstance(url, str) or any(c.isspace() or ord(c) < 32 for c in url):
            raise TargetRefused(f"env {url!r}: {_FORM}")
        try:
            u = urlsplit(url)
            port = u.port
        except ValueError:
            raise TargetRefused(f"env {url!r}: the port must be a number in 1..65535") from None
        if u.scheme not in ("ws", "wss") or not u.hostname:
            raise TargetRefused(f"env {url!r}: {_FORM}")
        if u.username is not None or u.password is not None or "@" in u.netloc:
            raise TargetRefused(f"env {url!r}: no user information in a bridge URL; {_FORM}")
        if u.path not in ("", "/") or u.query or u.fragment or url.endswith(("?", "#")):
            raise TargetRefused(f"env {url!r}: a bridge URL has no path, query or fragment; {_FORM}")
        if port is None or not 1 <= port <= 65535:
            raise TargetRefused(f"env {url!r}: give the port (1..65535); {_FORM}")
        try:
            host = _host(u.hostname)
        except ValueError as e:
            raise TargetRefused(f"env {url!r}: {e}") from None
        if self.pairs:
            if (host, port) not in self.pairs:
                raise TargetRefused(f"bridge {u.hostname}:{port} is not allowed: it is not in this server's "
                                    "--allow-bridge list")
        elif not is_loopback(host):
            raise TargetRefused(f"bridge {u.hostname}:{port} is not allowed: without --allow-bridge only "
                                "loopback bridges (127.0.0.1, ::1, localhost) are; the operator can allow others "
                                "with --allow-bridge HOST:PORT")
        return host, port


_default = AllowList()
_lock = threading.Lock()


def set_default(allow: AllowList | Iterable[str] | None) -> AllowList:
    """Install this process's allow list (``None`` or empty: loopback only); returns it."""
    global _default
    a = allow if isinstance(allow, AllowList) else AllowList.parse(allow or ())
    with _lock:
        _default = a
    return a


def get_default() -> AllowList:
    return _default


def check(url: str, allow: AllowList | None = None) -> tuple[str, int]:
    """Check ``url`` against ``allow`` (default: this process's list); TargetRefused if refused."""
    return (allow if allow is not None else _default).check(url)
