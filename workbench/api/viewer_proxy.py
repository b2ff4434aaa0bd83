"""The viser viewer through the API's port (for token-protected, non-loopback serving).

    GET /viewer/      viser's client page (``ApiConfig.viewer_html``)
    WS  /viewer/ws    a byte-for-byte websocket relay to viser on 127.0.0.1 (the gate has already
                      checked Host, Origin and the token when this runs)

viser itself stays bound to 127.0.0.1 and admits the relay by the per-process secret it sends
(``AccessPolicy.proxy_secret``); off loopback the browser reaches viser only through this relay.
"""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from fastapi.responses import Response
from starlette.websockets import WebSocketState

from ..access import PROXY_HEADER
from ..errors import NotFound
from .deps import ConfigDep

router = APIRouter(include_in_schema=False)


@router.get("/viewer/")
def viewer_page(cfg: ConfigDep) -> Response:
    if cfg.viewer_html is None:
        raise NotFound("no viewer in this server")
    return Response(cfg.viewer_html(), media_type="text/html")


@router.websocket("/viewer/ws")
async def viewer_ws(ws: WebSocket, cfg: ConfigDep) -> None:
    """Relay one browser tab to viser and back until either side goes away.

    Either side may vanish at any moment (a closed tab, a dropped network, a reset connection, viser
    stopping): that ends the relay quietly. The other side is closed, both pumps are awaited so that
    no task is left with an unread exception, and nothing reaches the server log as an error."""
    if cfg.viewer_port is None:
        await _close(ws, 4404)
        return
    from websockets.asyncio.client import connect
    from websockets.exceptions import ConnectionClosed, InvalidHandshake

    protos = [p.strip() for p in ws.headers.get("sec-websocket-protocol", "").split(",") if p.strip()]
    proto = next((p for p in protos if p.startswith("viser-v")), None)
    try:
        upstream = await connect(f"ws://127.0.0.1:{cfg.viewer_port}", subprotocols=[proto] if proto else None,
                                 max_size=64 << 20, compression=None,
                                 additional_headers={PROXY_HEADER: cfg.access.proxy_secret} if cfg.access else None)
    except (OSError, InvalidHandshake, asyncio.TimeoutError):
        await _close(ws, 1011)
        return
    gone = (WebSocketDisconnect, ConnectionClosed, OSError, RuntimeError)  # RuntimeError: used after close
    try:
        await ws.accept(subprotocol=proto)
    except gone:  # the browser left while viser was being reached
        await upstream.close()
        return

    async def down() -> None:
        try:
            async for msg in upstream:
                if isinstance(msg, bytes):
                    await ws.send_bytes(msg)
                else:
                    await ws.send_text(msg)
        except gone:
            pass

    async def up() -> None:
        try:
            while True:
                m = await ws.receive()
                if m["type"] == "websocket.disconnect":
                    return
                if m.get("bytes") is not None:
                    await upstream.send(m["bytes"])
                elif m.get("text") is not None:
                    await upstream.send(m["text"])
        except gone:
            pass

    tasks = [asyncio.ensure_future(down()), asyncio.ensure_future(up())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)  # nothing left unread
        try:
            await upstream.close()
        except gone:
            pass
        await _close(ws)


async def _close(ws: WebSocket, code: int = 1000) -> None:
    """Close the browser's side unless it is closed already (a vanished client: nothing to do)."""
    if ws.application_state == WebSocketState.DISCONNECTED or ws.client_state == WebSocketState.DISCONNECTED:
        return
    try:
        await ws.close(code=code)
    except (WebSocketDisconnect, OSError, RuntimeError):
        pass
