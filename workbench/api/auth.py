"""The API's gate, as pure ASGI middleware: access checks, a cap on request bodies, the token cookie.

:class:`Guard` wraps the FastAPI app (pure ASGI, so it sees websockets too):

1. the :class:`~workbench.access.AccessPolicy` decides on Host, Origin and token (HTTP and
   websocket; a refused websocket handshake gets HTTP 403);
2. request bodies are read here, before the app sees them, counting the bytes as they arrive: over
   ``max_body`` bytes the answer is 413 at once, with a ``Content-Length`` or without one
   (``Transfer-Encoding: chunked``), so memory stays bounded by the cap; a body that takes longer
   than ``body_timeout`` seconds to arrive gets 408;
3. a page opened with a valid ``?token=`` gets the token as an HttpOnly, SameSite=Strict cookie and
   is redirected to the same address without it (out of the address bar, history and referrers);
4. every answer says ``Referrer-Policy: no-referrer``, ``X-Content-Type-Options: nosniff`` and
   ``X-Frame-Options: DENY``;
5. a 405 (a method the path does not have, ``OPTIONS`` among them) lists in ``Allow`` every method of
   every route on that path (the router alone names the first route's: ``GET`` where a path also
   has a ``POST`` route).
"""

from __future__ import annotations

import asyncio
import json
import re
from typing import Any, Callable
from urllib.parse import parse_qsl, urlencode

from starlette.routing import Match

from ..access import TOKEN_COOKIE, AccessPolicy, header_map
from .models import RECORDING_ID

MAX_BODY = 1 << 20  # bytes; requests are small JSON objects

RECORDING_PATH = re.compile(r"^/api/recordings/(" + RECORDING_ID.strip("^$") + r")\.rrd$")
PAGES = frozenset({"/", "/docs", "/viewer/"})  # HTML pages: a ?token= there is turned into the cookie
SECURITY_HEADERS = [(b"referrer-policy", b"no-referrer"), (b"x-content-type-options", b"nosniff"),
                    (b"x-frame-options", b"DENY")]
# the status codes this middleware itself may answer (documented on every operation)
CODES = {400: "bad Host header or Content-Length", 401: "the token is missing or wrong",
         403: "cross-origin or cross-site request", 408: "the request body did not arrive in time",
         413: "request body over the size limit"}


async def respond(send: Callable, status: int, body: dict, headers: list[tuple[bytes, bytes]] = ()) -> None:
    data = json.dumps(body).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(data)).encode()),
                            *SECURITY_HEADERS, *headers]})
    await send({"type": "http.response.body", "body": data})


METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS")


def allowed_methods(scope: dict) -> list[str]:
    """The methods some route of the app (``scope["app"]``) answers on the request's path: those for
    which a route matches fully (asked through each route's ``matches``, included routers alike)."""
    routes = getattr(getattr(scope.get("app"), "router", None), "routes", [])
    return [m for m in METHODS if any(r.matches({**scope, "method": m})[0] == Match.FULL for r in routes)]


class Guard:
    """See the module docstring."""

    def __init__(self, app: Any, access: AccessPolicy, max_body: int = MAX_BODY, body_timeout: float = 30.0):
        self.app, self.access, self.max_body, self.body_timeout = app, access, int(max_body), float(body_timeout)

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        kind = scope["type"]
        if kind not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        headers = header_map((k.decode("latin-1"), v.decode("latin-1")) for k, v in scope.get("headers", []))
        query = scope.get("query_string", b"").decode("latin-1")
        path = scope.get("path", "")
        m = RECORDING_PATH.match(path) if kind == "http" and scope.get("method") in ("GET", "HEAD") else None
        denied = self.access.check(headers, query, websocket=kind == "websocket", recording=m.group(1) if m else None)
        if denied is not None:
            if kind == "websocket":
                await receive()  # websocket.connect; closing before accepting answers the handshake with 403
                return await send({"type": "websocket.close", "code": 4403, "reason": denied.detail[:120]})
            return await respond(send, denied.status, {"detail": denied.detail})
        if kind == "websocket":
            return await self.app(scope, receive, send)

        body = await self._read_body(headers, receive, send)
        if body is None:
            return  # answered (413, 408, 400) or the client went away
        if self._redirect_token(scope, headers, query):
            keep = urlencode([(k, v) for k, v in parse_qsl(query, keep_blank_values=True) if k != "token"])
            where = path + (f"?{keep}" if keep else "")
            return await respond(send, 303, {"detail": f"see {where}"},
                                 [(b"location", where.encode("latin-1")), self._cookie()])
        extra = list(SECURITY_HEADERS)
        if self.access.token is not None and "token" in dict(parse_qsl(query)) and \
                self.access.token_ok(headers, query):
            extra.append(self._cookie())

        sent_body = False

        async def replay() -> dict:
            nonlocal sent_body
            if not sent_body:
                sent_body = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        async def send_with_headers(msg: dict) -> None:
            if msg["type"] == "http.response.start":
                msg = dict(msg)
                msg["headers"] = list(msg.get("headers", [])) + extra
                allow = allowed_methods(scope) if msg.get("status") == 405 else None
                if allow:
                    msg["headers"] = [(k, v) for k, v in msg["headers"] if k.lower() != b"allow"] + \
                        [(b"allow", ", ".join(allow).encode())]
            await send(msg)

        return await self.app(scope, replay, send_with_headers)

    def _cookie(self) -> tuple[bytes, bytes]:
        return (b"set-cookie", f"{TOKEN_COOKIE}={self.access.token}; HttpOnly; SameSite=Strict; Path=/".encode())

    def _redirect_token(self, scope: dict, headers: dict[str, str], query: str) -> bool:
        """A page opened with the right ``?token=``: set the cookie and drop the token from the URL."""
        if self.access.token is None or scope.get("method") != "GET" or scope.get("path") not in PAGES:
            return False
        return "token" in dict(parse_qsl(query)) and self.access.token_ok({}, query)

    async def _read_body(self, headers: dict[str, str], receive: Callable, send: Callable) -> bytes | None:
        cl = headers.get("content-length")
        if cl is not None:
            try:
                n = int(cl)
                if n < 0:
                    raise ValueError(cl)
            except ValueError:
                await respond(send, 400, {"detail": f"bad Content-Length {cl!r}"})
                return None
            if n > self.max_body:
                await respond(send, 413, {"detail": f"request body over {self.max_body} bytes"})
                return None
        chunks: list[bytes] = []
        size = 0
        loop = asyncio.get_running_loop()
        end = loop.time() + self.body_timeout
        while True:
            try:
                msg = await asyncio.wait_for(receive(), max(0.0, end - loop.time()))
            except asyncio.TimeoutError:
                await respond(send, 408, {"detail": f"the request body did not arrive within {self.body_timeout:g} s"})
                return None
            if msg["type"] == "http.disconnect":
                return None
            part = msg.get("body", b"")
            size += len(part)
            if size > self.max_body:  # chunked (or lying) bodies: stop reading, answer now
                await respond(send, 413, {"detail": f"request body over {self.max_body} bytes"})
                return None
            if part:
                chunks.append(part)
            if not msg.get("more_body", False):
                return b"".join(chunks)
