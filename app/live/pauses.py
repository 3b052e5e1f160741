"""Why a live run is not ticking, and for how long it has been paused."""
from __future__ import annotations

import asyncio
import time

__all__ = ["Pauses"]


class Pauses:
    """A run's pause reasons ("socket", "viewer", "input", "database", "experimenter"):
    it ticks only while there is none. Keeps the time spent paused (s, perf_counter) for
    the run's quality figures, and an event the run's task waits on until all have cleared.
    """

    def __init__(self) -> None:
        self.reasons: set[str] = set()
        self._clear = asyncio.Event()
        self._clear.set()
        self._since: float | None = None   # perf_counter when the current pause began
        self._total_s = 0.0                # completed pauses

    def __bool__(self) -> bool:
        return bool(self.reasons)

    def __contains__(self, reason: str) -> bool:
        return reason in self.reasons

    def sorted(self) -> list[str]:
        return sorted(self.reasons)

    def add(self, reason: str, *, timed: bool = True) -> bool:
        """Pause for ``reason``; True if the run was not paused before (a new pause).
        ``timed=False``: the time until it clears is not counted as paused (a run waiting
        for its view to connect before its first countdown)."""
        first = not self.reasons
        if first:
            self._clear.clear()
            if self._since is None and timed:
                self._since = time.perf_counter()
        self.reasons.add(reason)
        return first

    def discard(self, reason: str) -> bool:
        """``reason`` cleared; True if it was the last one (the run may count down)."""
        if reason not in self.reasons:
            return False
        self.reasons.discard(reason)
        if not self.reasons:
            self._clear.set()
            return True
        return False

    async def wait_clear(self) -> None:
        await self._clear.wait()

    def resumed(self, now: float) -> None:
        """The run ticks again from ``now``: the pause's time is counted."""
        if self._since is not None:
            self._total_s += now - self._since
            self._since = None

    def total_s(self, now: float | None = None) -> float:
        """Seconds paused so far, the current pause included."""
        if self._since is None:
            return self._total_s
        return self._total_s + ((time.perf_counter() if now is None else now) - self._since)
