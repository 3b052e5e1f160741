"""The 25 Hz tick groups: every running run of the process, ticked by a few shared tasks."""
from __future__ import annotations

import asyncio
import math
import time
from typing import Callable

from ..scheduler import FixedRateScheduler
from .ports import Tickable

__all__ = ["TickGroups", "DRAIN_TURNS"]

#: Loop turns a late tick group yields before it ticks (socket → websocket reader → the
#: subject's receive loop is three turns).
DRAIN_TURNS = 4


class TickGroups:
    """Every running run of the process, ticked by a few shared 25 Hz tasks.

    One task per run waking 25 times a second costs a timer, a future and a coroutine
    resume per tick; with hundreds of subjects that overhead, not the 10 µs loop step,
    filled the event loop. Runs are spread over ``n_groups`` phase groups whose deadlines
    are ``dt / n_groups`` apart; a group ticks all its runs back to back at its deadline
    (each run's lateness is measured at its own step) and only then publishes their views
    and states. Each group keeps the scheduler's policy: catch up ≤ 3 periods, then
    re-anchor and count the skipped ticks.
    """

    def __init__(self, channel_for: Callable, on_failure: Callable, dt: float = 0.04,
                 n_groups: int = 8):
        self._channel_for = channel_for     # subject id -> their SubjectChannel or None
        self._on_failure = on_failure       # (run, exception): a run that raised
        self.dt = float(dt)
        self.n = int(n_groups)
        self.members: list[dict] = [{} for _ in range(self.n)]
        self._group_of: dict[int, int] = {}    # id(run) -> its group (runs hold nothing of it)
        self.tasks: list = [None] * self.n
        self._wake = [None] * self.n
        self._t0 = time.perf_counter()

    def add(self, lr: Tickable) -> None:
        self.remove(lr)
        g = min(range(self.n), key=lambda i: len(self.members[i]))
        self.members[g][id(lr)] = lr
        self._group_of[id(lr)] = g
        if self.tasks[g] is None or self.tasks[g].done():
            self._wake[g] = asyncio.Event()
            self.tasks[g] = asyncio.get_running_loop().create_task(self._run(g))
        self._wake[g].set()

    def remove(self, lr: Tickable) -> None:
        g = self._group_of.pop(id(lr), None)
        if g is not None:
            self.members[g].pop(id(lr), None)

    def _anchor(self, g: int) -> float:
        """The next deadline of group g on its fixed phase."""
        phase = self._t0 + g * self.dt / self.n
        now = time.perf_counter()
        return phase + math.ceil((now - phase) / self.dt) * self.dt

    async def _run(self, g: int) -> None:
        members, wake = self.members[g], self._wake[g]
        sched = FixedRateScheduler(self.dt)
        sched.start(self._anchor(g))
        last = time.perf_counter()
        while True:
            if not members:
                wake.clear()
                await wake.wait()
                sched.start(self._anchor(g))
            info = await sched.wait_async()
            now = time.perf_counter()
            stalled = now - last > 2 * self.dt    # (after a long stall the scheduler
            last = now                            # re-anchors: the deadline reads "now")
            if stalled:
                # The loop was stalled past a tick: what the pages sent meanwhile is waiting
                # unread in their sockets. A few loop turns let the readers take it before
                # the ticks judge the input's age; otherwise a stall on the server reads as
                # silent pages (stale samples, and an input pause with its countdown).
                for _ in range(DRAIN_TURNS):
                    await asyncio.sleep(0)
            ticked = []
            for lr in list(members.values()):
                if not lr.ticking or self._group_of.get(id(lr)) != g:
                    continue
                try:
                    if lr.tick(info.deadline, info.missed, info.skipped):
                        ticked.append(lr)
                except Exception as exc:  # one run's failure must not stop the others
                    self.remove(lr)
                    self._on_failure(lr, exc)
            out = []
            for lr in ticked:
                try:
                    msg = lr.publish()
                except Exception as exc:
                    self.remove(lr)
                    self._on_failure(lr, exc)
                    continue
                if msg is not None:
                    out.append((lr.subject_id, msg))
            for sid, msg in out:
                ch = self._channel_for(sid)
                if ch is not None:
                    await ch.send_now(msg)

    def cancel(self) -> None:
        for t in self.tasks:
            if t is not None:
                t.cancel()
