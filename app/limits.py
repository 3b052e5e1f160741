"""ASGI middleware that bounds what one HTTP request may cost before any route sees it: the
body's size (checked as it streams in, before anything parses it) and the time to send it.

A 200 MB body to an unauthenticated route was read and parsed on the event loop (peak
memory 205 → 821 MB, every run skipped 17 ticks). Now a body over ``max_body`` bytes gets 413
as soon as its Content-Length says so, or as soon as the streamed bytes pass the limit; a
body that trickles in slower than ``body_timeout`` seconds in all gets 408 (slowloris).
WebSocket frames have their own limits (uvicorn's ``ws_max_size``)."""
from __future__ import annotations

import asyncio
import json

__all__ = ["BodyLimit", "header_timeout_protocol"]


async def _reply(send, status: int, message: str) -> None:
    body = json.dumps({"detail": message}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"),
                            (b"content-length", str(len(body)).encode()),
                            (b"connection", b"close")]})
    await send({"type": "http.response.body", "body": body})


class BodyLimit:
    def __init__(self, app, *, max_body: int = 1 << 20, body_timeout: float = 10.0):
        self.app = app
        self.max_body = int(max_body)
        self.body_timeout = float(body_timeout)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        limit = self.max_body
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    n = int(value)
                except ValueError:
                    return await _reply(send, 400, "bad Content-Length")
                if n > limit:
                    return await _reply(send, 413, f"request body over {limit} bytes")
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.body_timeout
        seen = 0
        started = replied = complete = False

        async def refuse(status: int, message: str):
            # Answer now, then tell the app the client is gone: whatever it does with a
            # half-read body (FastAPI turns errors while reading into a 400) goes nowhere.
            nonlocal replied
            if not started and not replied:
                replied = True
                await _reply(send, status, message)
            return {"type": "http.disconnect"}

        async def guarded_receive():
            nonlocal seen, complete
            if replied:
                return {"type": "http.disconnect"}
            if complete:   # after the body: only a disconnect can come, no deadline for it
                return await receive()
            try:
                msg = await asyncio.wait_for(receive(), max(0.0, deadline - loop.time()))
            except asyncio.TimeoutError:
                return await refuse(408, f"request body not received within "
                                         f"{self.body_timeout:g} s")
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > limit:
                    return await refuse(413, f"request body over {limit} bytes")
                complete = not msg.get("more_body", False)
            else:
                complete = True
            return msg

        async def tracking_send(msg):
            nonlocal started
            if replied:
                return
            if msg["type"] == "http.response.start":
                started = True
            await send(msg)
        await self.app(scope, guarded_receive, tracking_send)


def header_timeout_protocol(seconds: float = 10.0):
    """uvicorn's HTTP protocol class, closing a connection whose request headers are not
    complete ``seconds`` after it opened or after its request began (slowloris: uvicorn
    itself waits for headers forever; its keep-alive timeout covers only the idle time after
    a response). For the httptools parser (what ``uvicorn[standard]`` installs); with h11
    the plain class is returned."""
    from uvicorn.protocols.http.auto import AutoHTTPProtocol
    base = AutoHTTPProtocol
    if not hasattr(base, "on_headers_complete"):
        return base

    class HeaderTimeoutProtocol(base):
        _hdr = None

        def connection_made(self, transport):
            super().connection_made(transport)
            self._arm()

        def on_message_begin(self):
            super().on_message_begin()
            if self._hdr is None:
                self._arm()

        def on_headers_complete(self):
            self._disarm()
            super().on_headers_complete()

        def connection_lost(self, exc):
            self._disarm()
            super().connection_lost(exc)

        def _arm(self):
            self._hdr = self.loop.call_later(seconds, self._too_slow)

        def _disarm(self):
            if self._hdr is not None:
                self._hdr.cancel()
                self._hdr = None

        def _too_slow(self):
            self._hdr = None
            if self.transport is not None and not self.transport.is_closing():
                self.transport.close()
    return HeaderTimeoutProtocol
