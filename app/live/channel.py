"""The subject's one open socket, as the live run and the tick groups see it."""
from __future__ import annotations

import asyncio

import orjson

__all__ = ["SubjectChannel"]


class SubjectChannel:
    """The one open socket of a subject; outgoing messages go through a small queue."""

    def __init__(self, websocket, maxsize: int = 8):
        self.ws = websocket
        self.queue: asyncio.Queue = asyncio.Queue(maxsize=maxsize)
        self.task: asyncio.Task | None = None
        self.dropped = 0
        #: a newer connection of the same page took this one's place
        self.replaced = False
        #: loop time of the last message received from the page (its reader sets it)
        self.last_rx = asyncio.get_running_loop().time()
        self._heard = asyncio.Event()

    def heard(self) -> None:
        """The page sent something: it is alive."""
        self.last_rx = asyncio.get_running_loop().time()
        self._heard.set()

    async def alive(self, timeout: float) -> bool:
        """Whether the page behind this socket answers a probe within ``timeout`` s (its
        socket worker replies to ``{"type": "probe"}`` at once, whatever the page does).
        A socket whose network path died without FIN or RST still looks open; only an
        answer tells it apart from a live second tab."""
        self._heard.clear()
        self.send({"type": "probe"})
        try:
            await asyncio.wait_for(self._heard.wait(), timeout)
            return True
        except asyncio.TimeoutError:
            return False

    def send(self, msg: dict) -> None:
        if self.queue.full():
            try:
                self.queue.get_nowait()  # drop the oldest: only the newest state matters
                self.dropped += 1
            except asyncio.QueueEmpty:
                pass
        self.queue.put_nowait(msg)

    async def send_now(self, msg: dict) -> None:
        """Send at once from the caller's task (the tick groups): no queue, no task wake.
        Falls back to the queue while earlier messages are still queued, to keep order. A
        closed socket is not an error here; its reader sees the disconnect."""
        if not self.queue.empty():
            self.send(msg)
            return
        try:
            await self.ws.send_text(orjson.dumps(msg).decode())
        except Exception:
            pass

    async def pump(self) -> None:
        while True:
            msg = await self.queue.get()
            await self.ws.send_text(orjson.dumps(msg).decode())
