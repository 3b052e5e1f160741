"""The garbage collector's policy for a server that ticks live runs at 25 Hz.

CPython 3.11's full collection walks every tracked object not frozen, with every thread of
the process stopped. ``lisc serve`` freezes its start-up heap (:func:`app.cli.serve.
tune_process`), but each connected session adds its own long-lived objects (about 250 for a
subject socket, about 900 with the 3D view: the sockets', the tasks', viser's client and
scene), so the full collections that came while sessions connected took 20 ms at 300
sessions and 112 ms at 100 with the 3D view (docs/benchmarks.md), stopping every live run.

While a run is live, :class:`SurvivorFreezer` moves what has survived into the permanent
generation once a second (``gc.freeze()``, a constant-time list splice). A full collection
then walks only what is younger than a second. Frozen objects are still freed by reference
counting when they die; only reference cycles need the collector, and the cycles among
frozen objects wait until no run is live. Then the freezer unfreezes, collects once (the
pause holds up no run) and freezes the survivors again. Should a busy server never be idle
while the frozen heap grows past ``max_frozen`` objects, it collects anyway, and says so.
"""
from __future__ import annotations

import asyncio
import gc
import logging
from typing import Callable

__all__ = ["SurvivorFreezer"]

log = logging.getLogger("lisc")


class SurvivorFreezer:
    """Freezes the survivors every ``period_s`` while ``live()`` is true; collects the
    frozen heap's cycles when it is false (once per quiet spell)."""

    CHECK_EVERY = 60     # periods between two looks at the frozen heap's size

    def __init__(self, live: Callable[[], bool], *, period_s: float = 1.0,
                 max_frozen: int = 1_000_000):
        self._live = live
        self.period_s = period_s
        self.max_frozen = max_frozen
        self._unswept = False       # frozen since the last sweep
        self._live_periods = 0
        self.freezes = 0
        self.sweeps = 0
        self.swept = 0              # unreachable objects the sweeps found

    def step(self) -> None:
        """One period: freeze the survivors, or sweep the frozen heap."""
        live = self._live()
        if live:
            self._live_periods += 1
        # gc.get_freeze_count() walks the frozen heap (1.7 ms for 400,000 objects): once
        # a minute, not every period
        full = live and self._live_periods % self.CHECK_EVERY == 0 \
            and gc.get_freeze_count() >= self.max_frozen
        if live and not full:
            gc.freeze()
            self.freezes += 1
            self._unswept = True
        elif self._unswept:
            if full:
                log.warning("over %d objects frozen: collecting them while runs are live",
                            self.max_frozen)
            self.sweep()

    def sweep(self) -> int:
        """Unfreeze, collect everything, freeze the survivors: the unreachable objects
        found."""
        gc.unfreeze()
        found = gc.collect()
        gc.freeze()
        self._unswept = False
        self.sweeps += 1
        self.swept += found
        return found

    async def run(self) -> None:
        while True:
            await asyncio.sleep(self.period_s)
            self.step()
