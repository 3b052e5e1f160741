"""The fixed-rate scheduler: drift, lateness, the miss policy, and real-time vs headless."""
import time

import numpy as np
import pytest

from app.scheduler import FixedRateScheduler, MonotonicClock, VirtualClock
from controllers import PAPER_PARAMS, published_controller_set
from controllers.loop import COLUMNS, ClosedLoop
from controllers.plant import Plant
from controllers.references import TrackConfig, make_track
from controllers.runtime import make_controller
from study.virtual_subject import SubjectTraits, VirtualSubject


class JumpClock(VirtualClock):
    """A virtual clock whose sleeps can overshoot (a stalled process)."""

    def __init__(self):
        super().__init__()
        self.stall = {}

    def sleep_until(self, t):
        super().sleep_until(t)
        self.t += self.stall.pop(round(t, 6), 0.0)


def test_virtual_clock_deadlines_exact():
    s = FixedRateScheduler(0.04, VirtualClock())
    s.start(0.0)
    infos = [s.wait() for _ in range(1000)]
    assert infos[-1].deadline == pytest.approx(999 * 0.04, abs=1e-9)
    assert all(i.lateness == pytest.approx(0, abs=1e-9) for i in infos)
    assert s.missed == 0


def test_catch_up_then_re_anchor():
    clock = JumpClock()
    s = FixedRateScheduler(0.04, clock, max_catchup=3)
    s.start(0.0)
    for _ in range(10):
        s.wait()
    clock.stall[round(10 * 0.04, 6)] = 0.1  # 2.5 periods late: caught up, counted missed
    i = s.wait()
    assert i.missed and i.skipped == 0 and i.lateness == pytest.approx(0.1)
    i = s.wait()  # the next deadline has already passed: runs at once
    assert i.lateness == pytest.approx(0.06)
    clock.stall[round(s.t0 + s.k * 0.04, 6)] = 1.0  # a 1 s stall: re-anchor
    i = s.wait()
    assert i.skipped == 25 and i.missed
    assert s.skipped == 25
    nxt = s.wait()
    assert nxt.lateness == pytest.approx(0.0, abs=1e-9)  # back on schedule after re-anchor


def test_pause_resume_is_not_a_miss():
    clock = VirtualClock()
    s = FixedRateScheduler(0.04, clock)
    s.start(0.0)
    s.wait()
    s.pause()
    clock.t += 5.0
    s.resume()
    i = s.wait()
    assert not i.missed and i.lateness == pytest.approx(0.0, abs=1e-9)


@pytest.mark.slow
def test_real_time_drift_over_30_s():
    """30 s at 25 Hz on the monotonic clock: no drift, lateness recorded (generous bound)."""
    s = FixedRateScheduler(0.04, MonotonicClock())
    s.start()
    t0 = s.t0
    late = []
    for _ in range(750):
        late.append(s.wait().lateness)
    # The last deadline is exactly t0 + 749·dt: drift is only the last tick's lateness.
    end = time.perf_counter()
    assert abs((t0 + 749 * 0.04) - (end - late[-1])) < 1e-3 + 1e-6
    assert late[-1] < 1e-3 or np.median(late) < 2e-3
    assert np.median(late) < 5e-3 and s.skipped == 0


def _drive(clock, n, traits, replay=None):
    cs = published_controller_set()
    track = make_track(TrackConfig(kind="step", duration=n * 0.04))
    loop = ClosedLoop(track, make_controller("LISC", cs), Plant.make())
    vs = VirtualSubject(traits, "LISC", cs, PAPER_PARAMS)
    s = FixedRateScheduler(0.04, clock)
    s.start()
    axes_log = []
    while not loop.done:
        info = s.wait()
        axes = vs.act(loop.x, loop.u_a) if replay is None else replay[info.k]
        axes_log.append(axes)
        loop.tick(axes, lateness=info.lateness)
    return loop.samples, axes_log


def test_real_time_and_headless_give_identical_samples():
    """5 s live (monotonic clock) vs a headless replay of the recorded inputs."""
    traits = SubjectTraits(seed=4)
    live, axes = _drive(MonotonicClock(), 125, traits)
    headless, _ = _drive(VirtualClock(), 125, traits, replay=axes)
    keep = [i for i, n in enumerate(COLUMNS) if n != "lateness"]
    np.testing.assert_array_equal(live[:, keep], headless[:, keep])
    assert live[:, COLUMNS.index("lateness")].max() > 0  # lateness was really recorded


def test_tick_stats_histogram_and_percentiles():
    from app.scheduler import TickInfo, TickStats
    s = TickStats()
    lates = [0.00005] * 90 + [0.00215] * 9 + [0.250]  # 90 at 0.05 ms, 9 at 2.15 ms, a stall
    for k, late in enumerate(lates):
        s.record(TickInfo(k, 0.0, late, late > 0.04, 3 if late > 0.12 else 0))
    snap = s.snapshot()
    assert (snap["ticks"], snap["missed"], snap["skipped"]) == (100, 1, 3)
    assert snap["max_lateness_s"] == 0.250
    h = snap["hist"]
    assert TickStats.percentile(h, 0.50) == pytest.approx(0.0001)   # upper edge of bin 0
    assert TickStats.percentile(h, 0.99) == pytest.approx(0.0022)   # bin 21
    assert TickStats.percentile(h, 1.00) == pytest.approx(0.1001)   # the overflow bin
    # a window is the difference of two snapshots
    s.record(TickInfo(100, 0.0, 0.03015, False, 0))
    later = s.snapshot()["hist"]
    diff = {k: v - h.get(k, 0) for k, v in later.items() if v - h.get(k, 0)}
    assert diff == {301: 1}
