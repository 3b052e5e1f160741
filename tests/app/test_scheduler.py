"""The fixed-rate scheduler: drift, lateness, the miss policy; a live run against a headless
replay of its inputs."""
import time

import numpy as np
import pytest

from app.scheduler import FixedRateScheduler, MonotonicClock, VirtualClock
from controllers.loop import COLUMNS, ClosedLoop
from controllers.plant import Plant
from controllers.runtime import make_controller
from study.simulation.virtual_subject import SubjectTraits, VirtualSubject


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
@pytest.mark.e2e   # 30 s of real time: the whole suite runs it, not the fast layer
@pytest.mark.alone   # a drift figure: on cores no other test uses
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


def test_a_live_run_and_a_headless_replay_give_identical_samples(tmp_path):
    """The server's live run (the real app in-process: websocket, input gate, tick groups,
    sample writer) driven in real time by a virtual subject reading the state it is sent,
    against a headless ClosedLoop fed the inputs the server recorded: every column but the
    tick's lateness is identical. (Before issue 22's review this test drove ClosedLoop on
    both sides; the live-run code never ran.)"""
    import json

    from fastapi.testclient import TestClient

    from app.config import Settings
    from app.main import create_app
    from study import storage as st
    from study.protocol.steps import course
    token = "scheduler-token-0123456789"
    study = tmp_path / "study.toml"
    study.write_text('name = "rt"\nseed = 4\nfamiliarisation_s = 3.0\nrun_s = 1.0\n')
    app = create_app(Settings(db=str(tmp_path / "lisc.db"), study=str(study), viewer=False,
                              token=token, countdown_s=0.0, state_every=1))
    with TestClient(app) as client:
        r = client.post("/api/x/studies/1/subjects", json={"code": "RT1"},
                        headers={"Authorization": f"Bearer {token}"})
        tok = r.json()["link"].split("/")[-1]
        for step in ("consent", "instructions"):
            client.post(f"/api/s/{tok}/{step}", json={})
        state = app.state.lisc
        loaded = state.study(1)
        vs = VirtualSubject(SubjectTraits(seed=4), "NC", loaded.controllers, loaded.params)
        with client.websocket_connect(f"/ws/s/{tok}") as ws:
            ws.send_text('{"type": "start"}')
            seq, u_a = 0, 0.0
            while True:
                m = json.loads(ws.receive_text())
                if m["type"] == "step_changed":
                    break
                if m["type"] == "state" and m["phase"] in ("running", "countdown"):
                    seq += 1
                    axes = vs.act(np.array(m["x"]), u_a)
                    ws.send_text(json.dumps({"type": "input", "axes": list(axes), "seq": seq}))
        state.writer.flush()
        run = st.list_runs(store=state.store, subject_id=r.json()["id"])[0]
        live = st.get_samples(store=state.store, run_id=run.id)
        track = course("familiarisation", None, loaded.config, loaded.params.v)
        loop = ClosedLoop(track, make_controller("NC", loaded.controllers),
                          Plant.make(loaded.params))
    col = {n: i for i, n in enumerate(COLUMNS)}
    assert run.status == "complete" and len(live) == track.n_ticks == 75
    moved = live[:, col["axis_0"]] != 0
    assert moved.sum() > 30                    # the subject really steered
    for row in live:
        loop.tick((row[col["axis_0"]], row[col["axis_1"]]), stale=bool(row[col["stale"]]),
                  paused=bool(row[col["paused"]]), lateness=row[col["lateness"]],
                  view=int(row[col["view"]]))
    keep = [i for n, i in col.items() if n != "lateness"]
    np.testing.assert_array_equal(live[:, keep], loop.samples[:, keep])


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


def test_gc_watch_bins_every_collection():
    """A window's GC pauses are the difference of two histograms (the maxima include the
    server's start-up, which a window cannot subtract)."""
    import gc
    from app.scheduler import GcWatch, TickStats
    w = GcWatch()
    try:
        for g in (0, 1, 2, 2):
            gc.collect(g)
        assert w.count >= 4 and w.count_by_gen[2] >= 2
        h = w.sparse_hist()
        assert sum(h.values()) == w.count
        # the longest collection sits in the top bin (the last bin holds all past 100 ms)
        assert max(h) == min(int(w.max_s / TickStats.BIN_S), TickStats.N_BINS - 1)
        gc.collect()
        diff = {k: v - h.get(k, 0) for k, v in w.sparse_hist().items() if v - h.get(k, 0)}
        assert sum(diff.values()) >= 1
        w.reset()
        assert w.sparse_hist() == {} and w.count == 0
    finally:
        w.close()
    assert w._cb not in gc.callbacks

