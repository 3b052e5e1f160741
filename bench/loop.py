"""Benchmark of the 25 Hz loop (issue 3). Prints figures; not a timed test.

Run: .venv/bin/python bench/loop.py [--seconds 60]
Targets: headless ≥ 20,000 ticks/s for one session; real-time lateness p99 < 2 ms at 25 Hz
on an idle machine; `lisc pilot --subjects 16` < 60 s.
"""
from __future__ import annotations

import argparse
import asyncio
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.scheduler import FixedRateScheduler, MonotonicClock
from controllers import PAPER_PARAMS, published_controller_set
from controllers.loop import ClosedLoop
from controllers.plant import Plant
from controllers.references import TrackConfig, make_track
from controllers.runtime import make_controller
from study.simulation.virtual_subject import SubjectTraits, VirtualSubject


def headless(cond, with_subject):
    cs = published_controller_set()
    track = make_track(TrackConfig(kind="step", duration=400.0))
    loop = ClosedLoop(track, make_controller(cond, cs), Plant.make())
    vs = VirtualSubject(SubjectTraits(), cond, cs, PAPER_PARAMS)
    t0 = time.perf_counter()
    if with_subject:
        while not loop.done:
            loop.tick(vs.act(loop.x, loop.u_a))
    else:
        ax = (0.3, -0.2)
        while not loop.done:
            loop.tick(ax)
    return track.n_ticks / (time.perf_counter() - t0)


def pct(a):
    a = np.asarray(a) * 1e3
    return f"p50 {np.percentile(a, 50):6.3f}  p99 {np.percentile(a, 99):6.3f}  max {a.max():7.3f} ms"


def make_session(seconds, cs, track):
    loop = ClosedLoop(track, make_controller("LISC", cs), Plant.make())
    vs = VirtualSubject(SubjectTraits(), "LISC", cs, PAPER_PARAMS)
    return loop, vs


async def session(seconds, lat_out, missed_out, loop, vs, t0):
    # Set-up (LQR, expm) happens before any scheduler starts: building 100 sessions takes
    # ~0.1 s, which would otherwise stall the sessions already running.
    s = FixedRateScheduler(0.04, MonotonicClock())
    s.start(t0)
    n = int(seconds / 0.04)
    for _ in range(n):
        info = await s.wait_async()
        loop.tick(vs.act(loop.x, loop.u_a), lateness=info.lateness)
        lat_out.append(info.lateness)
    missed_out.append(s.missed)


async def many(n_sessions, seconds):
    lat, missed = [], []
    cs = published_controller_set()
    track = make_track(TrackConfig(kind="step", duration=seconds + 1))
    built = [make_session(seconds, cs, track) for _ in range(n_sessions)]
    base = time.perf_counter() + 0.1
    # Subjects start at unrelated moments: spread the sessions' phases over one period.
    await asyncio.gather(*(session(seconds, lat, missed, lp, vs, base + i * 0.04 / n_sessions)
                           for i, (lp, vs) in enumerate(built)))
    return lat, sum(missed)


GC_PAUSES = []


def _gc_cb(phase, info, _t=[0.0]):
    if phase == "start":
        _t[0] = time.perf_counter()
    else:
        GC_PAUSES.append((info["generation"], time.perf_counter() - _t[0]))


def main():
    import gc
    gc.callbacks.append(_gc_cb)
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--sessions", default="1,10,50,100")
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
          f"{platform.python_version()}; load average {os.getloadavg()[0]:.2f}")
    for cond in ("NC", "FISC", "LISC"):
        print(f"headless {cond:4}: {headless(cond, False):9.0f} ticks/s bare loop, "
              f"{headless(cond, True):9.0f} ticks/s with a virtual subject   target ≥ 20,000")
    s = FixedRateScheduler(0.04, MonotonicClock())
    s.start()
    lat = [s.wait().lateness for _ in range(int(args.seconds / 0.04))]
    print(f"real time, blocking scheduler, 1 loop, {args.seconds:.0f} s: {pct(lat)}; missed "
          f"{s.missed}   target p99 < 2 ms")
    for n in [int(v) for v in args.sessions.split(",")]:
        GC_PAUSES.clear()
        lat, missed = asyncio.run(many(n, args.seconds))
        worst_gc = max((p for _, p in GC_PAUSES), default=0.0)
        print(f"real time, asyncio, {n:3d} sessions in one process, {args.seconds:.0f} s: "
              f"{pct(lat)}; missed {missed}; {len(GC_PAUSES)} GC runs, longest "
              f"{worst_gc * 1e3:.1f} ms")
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "app.cli", "pilot", "--subjects", "16", "--json"],
                   check=True, capture_output=True)
    print(f"`lisc pilot --subjects 16`: {time.perf_counter() - t0:.1f} s wall   target < 60 s")


if __name__ == "__main__":
    main()
