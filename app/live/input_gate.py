"""The subject's input as a live run's ticks read it."""
from __future__ import annotations

import math

from controllers.human_input import HeldInput

__all__ = ["InputGate"]


class InputGate:
    """The newest axes the page sent and what the ticks may make of them.

    A message with a sequence number not above the last one (reordered or repeated) is
    dropped and counted, never applied; a new socket numbers from 0 again. ``ack`` is the
    sequence number the last tick applied (the state messages echo it). The page is
    *silent* when no message arrived for ``timeout_s`` since the later of its last message
    and the moment the run (re)started ticking: the run then pauses for "input".
    """

    def __init__(self, timeout_s: float):
        self.held = HeldInput()
        self.timeout_s = float(timeout_s)
        self.dropped = 0
        self.ack: int | None = None
        self._seq: int | None = None
        self._last = -math.inf          # perf_counter of the newest message
        self._since = -math.inf         # perf_counter the run last began ticking

    def feed(self, axes, seq: int | None, now: float) -> bool:
        """A new input message at ``now``; False if it was dropped."""
        if seq is not None and self._seq is not None and seq <= self._seq:
            self.dropped += 1
            return False
        self.held.set(axes, now)
        self._last = now
        self._seq = seq
        return True

    def new_connection(self) -> None:
        self._seq = None

    def ticking_from(self, now: float) -> None:
        """The run (re)starts ticking: the page has ``timeout_s`` from now to send."""
        self._since = now

    def silent(self, now: float) -> bool:
        return now - max(self._last, self._since) > self.timeout_s

    def read(self, now: float) -> tuple:
        """``(axes, stale)`` for a tick at ``now``; its input's number becomes ``ack``."""
        self.ack = self._seq
        return self.held.read(now)
