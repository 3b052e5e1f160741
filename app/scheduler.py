"""The fixed-rate scheduler of the 25 Hz loop.

Deadlines are ``t0 + k·dt`` on a monotonic clock (never "sleep dt", which drifts). Each
tick's lateness is returned. Policy for missed deadlines (stated, never silent): a tick that
starts more than one period late counts as missed; up to ``max_catchup`` periods behind,
the loop catches up by running the late ticks back to back (simulated time stays locked to
the wall clock); further behind (a stall), it re-anchors ``t0`` so simulated time resumes
from now, and the ticks that were never run are counted as ``skipped``.

The same scheduler runs on a :class:`VirtualClock`, where waiting advances time instantly:
headless batch runs use the same loop code as live runs.
"""
from __future__ import annotations

import asyncio
import dataclasses
import gc
import math
import time

__all__ = ["MonotonicClock", "VirtualClock", "TickInfo", "FixedRateScheduler", "TickStats",
           "GcWatch"]


class MonotonicClock:
    """Wall time from ``time.perf_counter`` (monotonic, sub-µs resolution)."""

    def now(self) -> float:
        return time.perf_counter()

    def sleep_until(self, t: float) -> None:
        while True:
            rem = t - time.perf_counter()
            if rem <= 0:
                return
            time.sleep(rem)

    async def asleep_until(self, t: float) -> None:
        rem = t - time.perf_counter()
        if rem > 0:
            await asyncio.sleep(rem)


class VirtualClock:
    """Simulated time: waiting jumps to the deadline."""

    def __init__(self, t0: float = 0.0):
        self.t = float(t0)

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        self.t = max(self.t, t)

    async def asleep_until(self, t: float) -> None:
        self.t = max(self.t, t)


@dataclasses.dataclass(frozen=True, slots=True)
class TickInfo:
    k: int              # tick index
    deadline: float     # when it was due (clock time)
    lateness: float     # start − deadline (s), ≥ 0 up to clock resolution
    missed: bool        # started more than one period late
    skipped: int        # ticks dropped by a re-anchor just before this one


class FixedRateScheduler:
    """Yields ticks at a fixed rate; see the module docstring for the policy."""

    def __init__(self, dt: float = 0.04, clock=None, *, max_catchup: int = 3):
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt: expected a positive number, got {dt}")
        self.dt = float(dt)
        self.clock = clock if clock is not None else MonotonicClock()
        self.max_catchup = int(max_catchup)
        self.t0 = None
        self.k = 0
        self.missed = 0
        self.skipped = 0

    def start(self, t0: float | None = None) -> None:
        self.t0 = self.clock.now() if t0 is None else float(t0)
        self.k = 0

    def _after_wait(self) -> TickInfo:
        if self.t0 is None:  # paused while waiting: this tick is due now
            self.resume()
        deadline = self.t0 + self.k * self.dt
        now = self.clock.now()
        late = now - deadline
        skipped = 0
        if late > self.max_catchup * self.dt:
            skipped = int(late // self.dt)
            self.t0 += skipped * self.dt  # re-anchor: the dropped ticks never run
            self.skipped += skipped
            deadline = self.t0 + self.k * self.dt
            late = now - deadline
        missed = late > self.dt or skipped > 0
        if missed:
            self.missed += 1
        info = TickInfo(self.k, deadline, max(late, 0.0), missed, skipped)
        self.k += 1
        return info

    def wait(self) -> TickInfo:
        """Block until the next deadline; return that tick's info."""
        if self.t0 is None:
            self.start()
        self.clock.sleep_until(self.t0 + self.k * self.dt)
        return self._after_wait()

    async def wait_async(self) -> TickInfo:
        """As :meth:`wait`, awaiting instead of blocking (for the server's event loop)."""
        if self.t0 is None:
            self.start()
        await self.clock.asleep_until(self.t0 + self.k * self.dt)
        return self._after_wait()

    def pause(self) -> None:
        """Stop the clock of this run; :meth:`resume` continues from the next tick."""
        self.t0 = None

    def resume(self) -> None:
        """Re-anchor so tick k is due now (a pause is not a miss)."""
        self.t0 = self.clock.now() - self.k * self.dt


class TickStats:
    """Counts of ticks across every live run, and a histogram of their lateness.

    Bins are 0.1 ms wide up to 100 ms (a last bin holds the rest), so percentiles over any
    window are the difference of two snapshots; recording costs one list increment.
    """

    BIN_S = 1e-4
    N_BINS = 1001

    def __init__(self):
        self.ticks = 0
        self.missed = 0
        self.skipped = 0
        self.max_lateness = 0.0
        self.hist = [0] * self.N_BINS

    def record(self, info: TickInfo) -> None:
        self.add(info.lateness, info.missed, info.skipped)

    def add(self, late: float, missed: bool, skipped: int) -> None:
        """One tick's figures (what :meth:`record` takes from a :class:`TickInfo`; the tick
        groups call this without making one per run and tick)."""
        self.ticks += 1
        if missed:
            self.missed += 1
        self.skipped += skipped
        if late > self.max_lateness:
            self.max_lateness = late
        self.hist[min(int(late / self.BIN_S), self.N_BINS - 1)] += 1

    def snapshot(self) -> dict:
        """Cumulative counts; the histogram sparse as ``{bin: count}`` (bin × 0.1 ms)."""
        return {"ticks": self.ticks, "missed": self.missed, "skipped": self.skipped,
                "max_lateness_s": self.max_lateness, "bin_s": self.BIN_S,
                "hist": {i: c for i, c in enumerate(self.hist) if c}}

    @staticmethod
    def percentile(hist: dict, q: float, bin_s: float = BIN_S) -> float | None:
        """The q-quantile (0..1) of a sparse histogram, at the upper edge of its bin, in s."""
        total = sum(hist.values())
        if total == 0:
            return None
        need, acc = q * total, 0
        for i in sorted(hist, key=int):
            acc += hist[i]
            if acc >= need:
                return (int(i) + 1) * bin_s
        return None


class GcWatch:
    """Time spent in the garbage collector (its pauses stop every loop of the process).

    Each collection's wall time, from the ``start`` to the ``stop`` callback, goes into a
    histogram with :class:`TickStats`' bins, so the pauses of any window are the
    difference of two snapshots (the maxima are since start-up or the last :meth:`reset`,
    which a window cannot subtract). The callbacks are Python code, and the interpreter
    may switch threads as one begins: a collection can read longer than it held the GIL,
    never shorter.
    """

    def __init__(self):
        self.count = 0
        self.total_s = 0.0
        self.max_s = 0.0
        self._t = None
        self.max_by_gen = [0.0, 0.0, 0.0]
        self.count_by_gen = [0, 0, 0]
        self.hist = [0] * TickStats.N_BINS
        gc.callbacks.append(self._cb)

    def _cb(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._t = time.perf_counter()
        elif self._t is not None:
            d = time.perf_counter() - self._t
            self.count += 1
            self.total_s += d
            self.max_s = max(self.max_s, d)
            g = info.get("generation", 2)
            self.count_by_gen[g] += 1
            self.max_by_gen[g] = max(self.max_by_gen[g], d)
            self.hist[min(int(d / TickStats.BIN_S), TickStats.N_BINS - 1)] += 1

    def reset(self) -> None:
        self.count, self.total_s, self.max_s = 0, 0.0, 0.0
        self.max_by_gen, self.count_by_gen = [0.0, 0.0, 0.0], [0, 0, 0]
        self.hist = [0] * TickStats.N_BINS

    def sparse_hist(self) -> dict:
        """The pauses' histogram as ``{bin: count}`` (bin × :attr:`TickStats.BIN_S`)."""
        return {i: c for i, c in enumerate(self.hist) if c}

    def close(self) -> None:
        if self._cb in gc.callbacks:
            gc.callbacks.remove(self._cb)
