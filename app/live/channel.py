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
