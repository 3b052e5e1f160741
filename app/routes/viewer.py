"""viser's client, served by FastAPI from the installed viser package, and the relay of its
websocket to the viser server on 127.0.0.1 (the only port on the network is the app's).

The relay is the view's access control: a connection needs a live viewer key (issued with a
subject's run or an experimenter's replay), an ``Origin`` that is this app's own, and the key
must not be open already (a second connection is refused, not a takeover). Of what the
client sends, only the messages a view needs reach viser; everything else (a
``ShareUrlRequest`` would make viser open a public tunnel) is dropped and written to the
audit log.
"""
from __future__ import annotations

import asyncio
from pathlib import Path
from urllib.parse import urlsplit

from fastapi import APIRouter, HTTPException, WebSocket, WebSocketDisconnect
from fastapi.responses import FileResponse

router = APIRouter()

#: Client → server messages a view needs (viser 1.1.1, pinned): the camera.
ALLOWED_CLIENT_MESSAGES = frozenset({"ViewerCameraMessage"})


def _client_html() -> Path:
    import viser
    return Path(viser.__file__).resolve().parent / "client" / "build" / "index.html"


@router.get("/viewer/", include_in_schema=False)
def viewer_client():
    p = _client_html()
    if not p.is_file():
        raise HTTPException(503, "the viser client build is missing from the viser package")
    return FileResponse(p, media_type="text/html", headers={"Cache-Control": "no-store"})


def _same_origin(websocket: WebSocket) -> bool:
    origin = websocket.headers.get("origin")
    host = websocket.headers.get("host")
    return bool(origin and host) and urlsplit(origin).netloc == host


def message_type(raw: bytes) -> str | None:
    """The ``type`` of one viser client message (msgpack), or None if it has none."""
    import msgspec
    try:
        m = msgspec.msgpack.decode(raw)
    except (msgspec.DecodeError, ValueError):
        return None
    t = m.get("type") if isinstance(m, dict) else None
    return t if isinstance(t, str) else None


@router.websocket("/v/{key}")
async def viewer_socket(websocket: WebSocket, key: str):
    state = websocket.app.state.lisc
    hub = state.viewer
    if hub is None or len(key) > 64 or not _same_origin(websocket):
        await websocket.close(code=1008)     # before the upgrade: an HTTP 403
        return
    why = hub.claim(key)
    if why is not None:
        await websocket.close(code=1008, reason=why)
        return
    try:
        await _relay(state, hub, websocket, key)
    finally:
        hub.release(key)


async def _relay(state, hub, websocket: WebSocket, key: str) -> None:
    import websockets
    wanted = [p for p in websocket.scope.get("subprotocols", []) if p.startswith("viser-v")]
    try:
        upstream = await websockets.connect(
            f"ws://127.0.0.1:{hub.port}/v/{key}", subprotocols=wanted or None,
            max_size=None, compression=None, ping_interval=None, open_timeout=5)
    except (OSError, websockets.exceptions.WebSocketException, asyncio.TimeoutError):
        await websocket.close(code=1011)
        return
    await websocket.accept(subprotocol=upstream.subprotocol)
    dropped = 0

    async def down():   # viser → browser, as it comes
        async for msg in upstream:
            if isinstance(msg, bytes):
                await websocket.send_bytes(msg)
            else:
                await websocket.send_text(msg)

    async def up():     # browser → viser, filtered
        nonlocal dropped
        while True:
            msg = await websocket.receive()
            if msg["type"] == "websocket.disconnect":
                return
            raw = msg.get("bytes")
            t = message_type(raw) if raw is not None else None
            if t in ALLOWED_CLIENT_MESSAGES:
                await upstream.send(raw)
                continue
            dropped += 1
            if dropped <= 5 or dropped % 100 == 0:
                state.writer.event("viewer_message_dropped",
                                   detail={"type": t, "count": dropped})
    tasks = [asyncio.create_task(down()), asyncio.create_task(up())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    except (WebSocketDisconnect, websockets.exceptions.ConnectionClosed):
        pass
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        await upstream.close()
        try:
            await websocket.close()
        except RuntimeError:   # already closed
            pass
