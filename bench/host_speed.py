"""The host's speed as one thread sees it, over time (issue 23). Prints figures.

The load benchmarks compare sessions that pass a 5 ms p99 at fixed levels; they assume the
machine runs at one speed. On the 2-core Firecracker VM these figures come from, it does
not: a fixed piece of pure-Python work takes either about 1.6 ms or about 3 ms, in phases
of 0.1 s to over 10 s, with nothing else running. A 20 s window is then a draw of how much
of it ran slow. This script times that work every ``--every`` s and prints the spread and
the phases; ``bench/load.py`` runs the same probe beside its levels and prints each
window's slow share.

The work is timed in the thread's CPU time (``time.thread_time``), so waiting for a core
under the bench's own load is left out; on this VM, idle, CPU time and wall time of the
probe agree to 0.2 ms, so the host's slowness shows in both. A sample is *slow* when it
took more than ``SLOW`` × the fastest sample of the run.

Run: .venv/bin/python bench/host_speed.py [--duration 60] [--every 0.1]
"""
from __future__ import annotations

import argparse
import threading
import time

import numpy as np

#: the probe's work: about 1.6 ms of one thread on this VM in its fast phase
UNIT = 100_000
#: a sample this many times the run's fastest is slow
SLOW = 1.5

__all__ = ["UNIT", "SLOW", "probe", "SpeedProbe", "slow_share", "phases", "describe"]


def probe() -> float:
    """CPU seconds of this thread for a fixed piece of pure-Python work."""
    t = time.thread_time()
    sum(range(UNIT))
    return time.thread_time() - t


class SpeedProbe(threading.Thread):
    """Runs :func:`probe` every ``every`` s in a daemon thread; keeps (wall time, seconds).

    At the default 0.25 s it costs about 1 % of one core."""

    def __init__(self, every: float = 0.25):
        super().__init__(daemon=True, name="host-speed-probe")
        self.every = float(every)
        self.samples: list[tuple[float, float]] = []
        self._halt = threading.Event()

    def run(self) -> None:
        while not self._halt.wait(self.every):
            self.samples.append((time.time(), probe()))

    def stop(self) -> None:
        self._halt.set()

    def fastest(self) -> float | None:
        return min((s for _, s in self.samples), default=None)

    def window(self, t0: float, t1: float) -> np.ndarray:
        """The samples taken between wall times t0 and t1, in s."""
        return np.array([s for t, s in list(self.samples) if t0 <= t <= t1])


def slow_share(samples, fastest: float) -> float:
    """The fraction of ``samples`` slower than ``SLOW`` × ``fastest`` (nan when empty)."""
    x = np.asarray(samples, dtype=float)
    return float(np.mean(x > SLOW * fastest)) if x.size else float("nan")


def phases(times, samples, fastest: float) -> list[tuple[bool, float]]:
    """Runs of consecutive slow or fast samples: (slow, seconds from its first sample to
    the next phase's first sample), in order."""
    t = np.asarray(times, dtype=float)
    slow = np.asarray(samples, dtype=float) > SLOW * fastest
    if not t.size:
        return []
    edges = np.flatnonzero(np.diff(slow.astype(np.int8))) + 1
    starts = np.concatenate([[0], edges])
    ends = np.concatenate([edges, [t.size - 1]])
    return [(bool(slow[a]), float(t[b] - t[a])) for a, b in zip(starts, ends)]


def describe(times, samples) -> dict:
    """The figures this script prints, as a dict."""
    x = np.asarray(samples, dtype=float)
    fast = float(x.min())
    ph = phases(times, x, fast)
    slow_ph = [d for s, d in ph if s]
    fast_ph = [d for s, d in ph if not s]
    return {
        "samples": int(x.size), "fastest_ms": 1e3 * fast,
        "p10_ms": 1e3 * float(np.percentile(x, 10)), "p50_ms": 1e3 * float(np.median(x)),
        "p90_ms": 1e3 * float(np.percentile(x, 90)), "slowest_ms": 1e3 * float(x.max()),
        "slow_share": slow_share(x, fast), "phase_changes": max(0, len(ph) - 1),
        "longest_slow_s": max(slow_ph, default=0.0), "longest_fast_s": max(fast_ph, default=0.0),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="s")
    ap.add_argument("--every", type=float, default=0.1, help="s between samples")
    a = ap.parse_args()
    for name in ("duration", "every"):
        if not getattr(a, name) > 0:
            ap.error(f"--{name}: expected a positive number of seconds")
    p = SpeedProbe(a.every)
    p.start()
    time.sleep(a.duration)
    p.stop()
    p.join()
    t, s = zip(*p.samples) if p.samples else ((), ())
    if len(s) < 2:
        ap.error("--duration: too short for two samples")
    d = describe(t, s)
    print(f"# {d['samples']} samples of {UNIT:,} additions, one every {a.every:g} s, "
          f"{a.duration:g} s")
    print(f"fastest {d['fastest_ms']:.2f} ms  p10 {d['p10_ms']:.2f}  p50 {d['p50_ms']:.2f}  "
          f"p90 {d['p90_ms']:.2f}  slowest {d['slowest_ms']:.2f} ms")
    print(f"slow (> {SLOW:g} × fastest): {100 * d['slow_share']:.0f} % of samples, "
          f"{d['phase_changes']} phase changes; longest slow phase {d['longest_slow_s']:.1f} s, "
          f"longest fast phase {d['longest_fast_s']:.1f} s")


if __name__ == "__main__":
    main()
