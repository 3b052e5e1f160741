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

The frozen heap's size is not read while runs are live. ``gc.get_freeze_count()`` walks
the whole permanent generation with the GIL held: 9–16 ms for the 193,000 objects of the
server's start-up heap on the 2-core VM (docs/benchmarks.md), a stall of every run each
time it was called (every window of ``bench/load.py``, and once a minute here). The freezer
keeps an upper bound instead, :attr:`SurvivorFreezer.frozen_at_most`: the last count plus
what each freeze moved since (the tracked objects not yet frozen, ``len(gc.get_objects())``,
a list of the last second's survivors). It counts again only when that bound reaches
``max_frozen``, and after each sweep.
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

    def __init__(self, live: Callable[[], bool], *, period_s: float = 1.0,
                 max_frozen: int = 1_000_000):
        self._live = live
        self.period_s = period_s
        self.max_frozen = max_frozen
        self._unswept = False       # frozen since the last sweep
        self.freezes = 0
        self.sweeps = 0
        self.swept = 0              # unreachable objects the sweeps found
        self.counts = 0             # walks of the frozen heap (gc.get_freeze_count)
        #: at most this many objects are frozen: the last count plus what each freeze
        #: moved since (frozen objects that died are not subtracted)
        self.frozen_at_most = 0
        self._swept_heap()          # at start-up (collected before it was frozen)

    def _count(self) -> int:
        """The frozen heap's exact size (a walk of all of it, the GIL held)."""
        self.frozen_at_most = gc.get_freeze_count()
        self.counts += 1
        return self.frozen_at_most

    def _swept_heap(self) -> None:
        """Count a heap with no cycles left in it (at start-up, after a sweep). Past
        ``max_frozen`` it is all live objects: the bound becomes twice its size, or the
        next period would count and sweep again, and every period after it."""
        if self._count() >= self.max_frozen:
            bound = 2 * self.frozen_at_most
            log.warning("%d objects frozen after a collection, over the bound of %d: the "
                        "bound is now %d", self.frozen_at_most, self.max_frozen, bound)
            self.max_frozen = bound

    def step(self) -> None:
        """One period: freeze the survivors, or sweep the frozen heap."""
        live = self._live()
        full = False
        if live and self.frozen_at_most >= self.max_frozen:
            full = self._count() >= self.max_frozen     # the bound says it may be: count
        if live and not full:
            moved = len(gc.get_objects())   # every tracked object not yet frozen
            gc.freeze()
            self.frozen_at_most += moved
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
        self._swept_heap()          # beside the full collection, the walk is small
        self._unswept = False
        self.sweeps += 1
        self.swept += found
        return found

    async def run(self) -> None:
        while True:
            await asyncio.sleep(self.period_s)
            self.step()
