"""The viser viewer through the API's port (for token-protected, non-loopback serving).

    GET /viewer/      viser's client page (``ApiConfig.viewer_html``)
    WS  /viewer/ws    a byte-for-byte websocket relay to viser on 127.0.0.1 (the gate has already
                      checked Host, Origin and the token when this runs)

viser itself stays bound to 127.0.0.1 and admits the relay by the per-process secret it sends
(``AccessPolicy.proxy_secret``); off loopback the browser reaches viser only through this relay.
"""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, WebSocket
from fastapi.responses import Response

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
    if cfg.viewer_port is None:
        await ws.close(code=4404)
        return
    from websockets.asyncio.client import connect

    protos = [p.strip() for p in ws.headers.get("sec-websocket-protocol", "").split(",") if p.strip()]
    proto = next((p for p in protos if p.startswith("viser-v")), None)
    try:
        upstream = await connect(f"ws://127.0.0.1:{cfg.viewer_port}", subprotocols=[proto] if proto else None,
                                 max_size=64 << 20, compression=None,
                                 additional_headers={PROXY_HEADER: cfg.access.proxy_secret} if cfg.access else None)
    except OSError:
        await ws.close(code=1011)
        return
    await ws.accept(subprotocol=proto)

    async def down() -> None:
        async for msg in upstream:
            if isinstance(msg, bytes):
                await ws.send_bytes(msg)
            else:
                await ws.send_text(msg)

    async def up() -> None:
        while True:
            m = await ws.receive()
            if m["type"] == "websocket.disconnect":
                return
            if m.get("bytes") is not None:
                await upstream.send(m["bytes"])
            elif m.get("text") is not None:
                await upstream.send(m["text"])

    tasks = [asyncio.ensure_future(down()), asyncio.ensure_future(up())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for t in tasks:
            t.cancel()
        await upstream.close()
        try:
            await ws.close()
        except RuntimeError:  # the client already closed its side: nothing left to close
            pass
