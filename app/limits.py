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

__all__ = ["BodyLimit", "guarded_protocol", "ConnectionBook", "raise_open_file_limit"]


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


class ConnectionBook:
    """The open HTTP connections of one server, by client address, oldest first.

    A client that opens connections past ``per_client`` (or the server past ``total``, set
    below the open-file limit) makes the server close the oldest *idle* one of that client
    (or of all): one that has no request under way (before its first request, between
    keep-alive requests, or trickling its headers). 1,100 idle connections used to exhaust
    the 1,024 file descriptors and fail every new request for 25 s (issue 22 §8); now they
    push out only each other, and a new connection with a real request behind it (the
    experimenter's dashboard) is served. A subject's websocket leaves the book when it
    upgrades: it is never closed to make room.
    """

    def __init__(self, per_client: int = 256, total: int = 4096):
        import collections
        self.per_client, self.total = int(per_client), int(total)
        self._all: "collections.OrderedDict" = collections.OrderedDict()
        self._by: dict = {}
        self.evicted = 0

    def add(self, conn, addr: str, open_now: int = 0) -> bool:
        """Book ``conn``; False if it must be closed itself (nothing idle to make room).
        ``open_now``: the server's open connections of every kind, websockets included."""
        import collections
        self._all[conn] = addr
        mine = self._by.setdefault(addr, collections.OrderedDict())
        mine[conn] = None
        ok = True
        if len(mine) > self.per_client:
            ok = self._evict(mine, conn)
        if ok and max(len(self._all), open_now) > self.total:
            ok = self._evict(self._all, conn)
        return ok

    def _evict(self, pool, newcomer) -> bool:
        for c in pool:
            if c is not newcomer and not c.busy:
                self.evicted += 1
                self.remove(c)
                c.evict()
                return True
        return False

    def remove(self, conn) -> None:
        addr = self._all.pop(conn, None)
        if addr is not None:
            mine = self._by.get(addr)
            if mine is not None:
                mine.pop(conn, None)
                if not mine:
                    del self._by[addr]

    def __len__(self) -> int:
        return len(self._all)


_431 = b"HTTP/1.1 431 Request Header Fields Too Large\r\n"


def guarded_protocol(*, header_timeout: float = 10.0, max_header: int = 64 * 1024,
                     book: ConnectionBook | None = None, extra_headers=()):
    """uvicorn's HTTP protocol class (httptools, what ``uvicorn[standard]`` installs) with
    three guards no ASGI middleware can give, since they act before a request exists:

    * a connection whose request headers are not complete ``header_timeout`` seconds after
      it opened or after its request began is closed (slowloris: uvicorn waits for headers
      forever; its keep-alive timeout covers only the idle time after a response);
    * a request line plus headers over ``max_header`` bytes gets 431 and the connection is
      closed, without parsing or buffering more (one 50 MB header was parsed on the event
      loop for 4.2 s; eight at once took the server from 165 to 468 MB: issue 22 §9);
    * the :class:`ConnectionBook` (issue 22 §8).

    With the h11 parser the plain class is returned (h11 bounds its headers itself)."""
    from uvicorn.protocols.http.auto import AutoHTTPProtocol
    base = AutoHTTPProtocol
    if not hasattr(base, "on_headers_complete"):
        return base
    reply_headers = b"".join(name + b": " + value + b"\r\n" for name, value in extra_headers)

    class GuardedProtocol(base):
        _hdr = None
        busy = False         # a request is under way (its headers are in)
        _in_headers = True   # reading a request line and headers
        _hdr_bytes = 0
        _tail = b""

        def connection_made(self, transport):
            super().connection_made(transport)
            self._arm()
            if book is not None:
                peer = transport.get_extra_info("peername")
                addr = peer[0] if isinstance(peer, tuple) and peer else str(peer)
                if not book.add(self, addr, len(self.connections)):
                    self.evict()

        def data_received(self, data):
            if self._in_headers:
                room = max_header - self._hdr_bytes
                if len(data) > room:
                    # the headers must end within the limit (the body may follow in the
                    # same read); "\r\n\r\n" may straddle two reads
                    seen = self._tail + data[:room + 4]
                    if b"\r\n\r\n" not in seen:
                        return self._too_large()
                self._hdr_bytes += len(data)
                self._tail = data[-3:]
            super().data_received(data)

        def on_message_begin(self):
            super().on_message_begin()
            if self._hdr is None:
                self._arm()

        def on_headers_complete(self):
            self._disarm()
            self._in_headers = False
            self.busy = True
            super().on_headers_complete()

        def on_message_complete(self):
            # the request is read to its end: what follows is the next one's headers (not
            # when the response is done: a refused body may still be arriving then)
            super().on_message_complete()
            self._in_headers, self._hdr_bytes, self._tail = True, 0, b""

        def on_response_complete(self):
            super().on_response_complete()
            self.busy = False

        def handle_websocket_upgrade(self):
            self._disarm()
            if book is not None:
                book.remove(self)
            super().handle_websocket_upgrade()

        def connection_lost(self, exc):
            self._disarm()
            if book is not None:
                book.remove(self)
            super().connection_lost(exc)

        def evict(self):
            self._disarm()
            if self.transport is not None and not self.transport.is_closing():
                self.transport.close()

        def _too_large(self):
            self._disarm()
            self._in_headers = False
            body = json.dumps({"detail": f"request line and headers over {max_header} "
                                         "bytes"}).encode()
            if self.transport is not None and not self.transport.is_closing():
                self.transport.write(
                    _431 + b"content-type: application/json\r\n" + reply_headers +
                    b"content-length: " + str(len(body)).encode() + b"\r\n"
                    b"connection: close\r\n\r\n" + body)
                self.transport.close()

        def _arm(self):
            self._hdr = self.loop.call_later(header_timeout, self._too_slow)

        def _disarm(self):
            if self._hdr is not None:
                self._hdr.cancel()
                self._hdr = None

        def _too_slow(self):
            self._hdr = None
            if self.transport is not None and not self.transport.is_closing():
                self.transport.close()
    return GuardedProtocol


def raise_open_file_limit() -> tuple[int, int]:
    """Raise this process's soft limit on open files to its hard limit (many systems start
    programs at 1,024 with a hard limit far above): ``(before, after)``."""
    import resource
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = hard if hard != resource.RLIM_INFINITY else max(soft, 1 << 20)
    if want > soft:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))
        except (ValueError, OSError):
            return soft, soft
        return soft, want
    return soft, soft
