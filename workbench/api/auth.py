"""The API's gate: the shared-secret token and the request-size cap, as pure ASGI middleware.

With a token configured every HTTP request and websocket needs it: header
``Authorization: Bearer T`` or ``X-Workbench-Token: T``, query ``?token=T``, or the cookie set when a
page was opened with ``?token=T`` (so the page's own assets load). Bodies over ``MAX_BODY`` bytes
get 413 before any route runs.
"""

from __future__ import annotations

import hmac
import json
from typing import Any, Callable
from urllib.parse import parse_qs

TOKEN_COOKIE = "workbench_token"
MAX_BODY = 1 << 20  # bytes; requests are small JSON objects


def _token_of(headers: dict[str, str], query: str, cookies: str) -> str | None:
    auth = headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        return auth[7:].strip()
    if headers.get("x-workbench-token"):
        return headers["x-workbench-token"]
    q = parse_qs(query).get("token")
    if q:
        return q[0]
    for part in cookies.split(";"):
        k, _, v = part.strip().partition("=")
        if k == TOKEN_COOKIE:
            return v
    return None


class TokenGuard:
    """Pure ASGI middleware: every HTTP request and websocket needs the token; a page opened with
    ``?token=`` gets it as an HttpOnly cookie so its own assets load. Also caps request bodies."""

    def __init__(self, app: Any, token: str | None):
        self.app, self.token = app, token

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        if scope["type"] == "http":
            try:
                if int(headers.get("content-length", "0") or 0) > MAX_BODY:
                    return await _plain(send, 413, {"detail": f"request body over {MAX_BODY} bytes"})
            except ValueError:
                return await _plain(send, 400, {"detail": "bad Content-Length"})
        if self.token is None:
            return await self.app(scope, receive, send)
        query = scope.get("query_string", b"").decode("latin-1")
        got = _token_of(headers, query, headers.get("cookie", ""))
        if got is None or not hmac.compare_digest(got.encode(), self.token.encode()):
            if scope["type"] == "websocket":
                await receive()  # websocket.connect
                return await send({"type": "websocket.close", "code": 4401})
            return await _plain(send, 401, {"detail": "this workbench needs its token: header 'Authorization: Bearer "
                                                      "TOKEN' or 'X-Workbench-Token', or '?token=TOKEN'"})
        if scope["type"] == "http" and "token=" in query:
            async def send_cookie(msg: dict) -> None:
                if msg["type"] == "http.response.start":
                    msg = dict(msg)
                    msg["headers"] = list(msg.get("headers", [])) + [
                        (b"set-cookie", f"{TOKEN_COOKIE}={self.token}; HttpOnly; SameSite=Strict; Path=/".encode())]
                await send(msg)

            return await self.app(scope, receive, send_cookie)
        return await self.app(scope, receive, send)


async def _plain(send: Callable, status: int, body: dict) -> None:
    data = json.dumps(body).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(data)).encode())]})
    await send({"type": "http.response.body", "body": data})
