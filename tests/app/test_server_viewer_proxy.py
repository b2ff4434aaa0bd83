"""The viewer relay (``/viewer/ws``) of a real ``workbench serve`` when browsers vanish: a tab that
closes mid-stream, a connection reset, a client gone before the handshake is done. None of them may
put a traceback ("Exception in ASGI application") in the server log, and the relay keeps serving."""

from __future__ import annotations

import asyncio
import socket
import struct
import time

import httpx
import msgspec
import pytest
import viser
from servers import Served
from websockets.asyncio.client import connect

pytestmark = pytest.mark.slow
TOKEN = "tok-proxy-disconnect"
CAMERA = {"type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0), "position": (0.6, -0.8, 0.7),
          "fov": 0.75, "near": 0.01, "far": 100.0, "image_height": 720, "image_width": 1280,
          "look_at": (0.0, 0.0, 0.0), "up_direction": (0.0, 0.0, 1.0)}


async def _visit(url: str, how: str, messages: int = 3) -> int:
    """Open the relay like a browser tab, read ``messages`` messages, then leave by ``how``."""
    ws = await connect(url, subprotocols=[f"viser-v{viser.__version__}"], max_size=256 << 20, compression=None,
                       additional_headers={"Cookie": f"workbench_token={TOKEN}"}, open_timeout=30)
    await ws.send(msgspec.msgpack.encode(CAMERA))
    got = 0
    while got < messages:
        await asyncio.wait_for(ws.recv(), 30)
        got += 1
    sock = ws.transport.get_extra_info("socket")
    if how == "reset":  # RST instead of FIN
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        ws.transport.abort()
    elif how == "abort":  # the TCP connection drops without a close frame
        ws.transport.abort()
    else:
        await ws.close()
    return got


async def _half_open(port: int) -> None:
    """Send the upgrade request and vanish before the answer (the relay is still reaching viser)."""
    r, w = await asyncio.open_connection("127.0.0.1", port)
    w.write((f"GET /viewer/ws HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
             f"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
             f"Sec-WebSocket-Protocol: viser-v{viser.__version__}\r\nCookie: workbench_token={TOKEN}\r\n\r\n").encode())
    await w.drain()
    w.transport.abort()


async def _many(url: str) -> list[int]:
    """Several tabs at once, leaving in every way while viser is still sending them the GUI."""
    hows = ["abort", "reset", "close", "abort", "reset", "abort"]
    return list(await asyncio.gather(*(_visit(url, h, messages=2 + i) for i, h in enumerate(hows))))


def test_vanishing_viewer_clients_leave_no_traceback(app_data):
    args = ["--policy", str(app_data["policies"] / "tiny_sp"), "--episodes", str(app_data["stack"]), "--no-warm",
            "--token", TOKEN]
    with Served(args, quiet=False) as s:
        url = s.api.replace("http://", "ws://") + "/viewer/ws"
        for how in ("abort", "reset", "close"):
            assert asyncio.run(_visit(url, how)) == 3
        assert asyncio.run(_many(url)) == [2, 3, 4, 5, 6, 7]
        for _ in range(3):
            asyncio.run(_half_open(s.info["api_port"]))
        time.sleep(2.0)  # let the relays notice and finish
        # still serving: a fresh tab gets its GUI, the API answers
        assert asyncio.run(_visit(url, "close", messages=5)) == 5
        h = httpx.get(s.api + "/api/health", headers={"Authorization": f"Bearer {TOKEN}"}, timeout=20)
        assert h.status_code == 200
        time.sleep(1.0)
        assert s.proc.poll() is None
    log = "".join(s.lines)
    assert log.count('"WebSocket /viewer/ws" [accepted]') >= 10, log[-3000:]
    for bad in ("Exception in ASGI application", "Traceback", "Task exception was never retrieved",
                "ERROR", "on a closed connection"):
        assert bad not in log, f"{bad!r} in the server log:\n{log[-6000:]}"
