"""The host-speed probe the load benchmark prints beside its levels (bench/host_speed.py)."""
import time

import numpy as np
import pytest

from bench import host_speed as hs


def test_slow_share_counts_samples_past_the_threshold():
    # 1.5 x the fastest is not yet slow; just past it is
    assert hs.slow_share([1.0, 1.5, 1.51, 3.0], 1.0) == pytest.approx(0.5)
    assert hs.slow_share([2.0, 2.0], 2.0) == 0.0
    assert np.isnan(hs.slow_share([], 1.0))


def test_phases_are_the_runs_of_slow_and_fast_samples():
    t = np.arange(10) * 0.5                          # a sample every 0.5 s
    s = [1, 1, 3, 3, 3, 1, 1, 1, 3, 3]               # fast, slow, fast, slow
    got = hs.phases(t, s, 1.0)
    assert [slow for slow, _ in got] == [False, True, False, True]
    # each phase lasts until the next one's first sample; the last, to its own last sample
    assert [d for _, d in got] == pytest.approx([1.0, 1.5, 1.5, 0.5])
    d = hs.describe(t, s)
    assert d["phase_changes"] == 3 and d["slow_share"] == pytest.approx(0.5)
    assert d["longest_slow_s"] == pytest.approx(1.5) and d["fastest_ms"] == pytest.approx(1e3)


def test_the_probe_thread_samples_and_a_window_selects_by_time():
    p = hs.SpeedProbe(every=0.02)
    p.start()
    time.sleep(0.5)
    p.stop()
    p.join(2)
    assert not p.is_alive()
    assert len(p.samples) >= 5 and all(s > 0 for _, s in p.samples)
    t_mid = p.samples[len(p.samples) // 2][0]
    later = p.window(t_mid, time.time())
    assert 0 < later.size < len(p.samples)
    assert p.fastest() == min(s for _, s in p.samples)
