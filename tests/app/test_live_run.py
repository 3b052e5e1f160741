"""The live run in-process (the server's own SessionManager on a real store and writer, no
HTTP): the end of a run, the input-silence pause, the input sequence, the run's quality
figures. Deterministic: the tick groups run on a virtual clock where they need to."""
import asyncio
import json

import numpy as np
import pytest

from app.config import Settings
from app import live as sess
import app.live.ticks  # noqa: F401  (sess.ticks: the module the test patches)
from app.scheduler import FixedRateScheduler, VirtualClock
from study import storage as st
from tests.studies import subject_ready_to_drive
from study.storage.writer import SampleWriter


class FakeSocket:
    def __init__(self):
        self.sent = []

    async def send_text(self, text):
        self.sent.append(json.loads(text))


@pytest.fixture
def env(tmp_path):
    db = str(tmp_path / "live.db")
    store = st.open_store(db)

    def make(**cfg):
        return subject_ready_to_drive(store, **cfg)
    writer = SampleWriter(db, flush_interval=0.05, lock=store.lock,
                          on_moved=store.reopen)
    yield store, writer, make
    writer.close()
    store.close()


async def _start(store, writer, study, subj, *, settings=Settings(viewer=False, countdown_s=0)):
    m = sess.SessionManager(store, writer, settings, None)
    m.bind(asyncio.get_running_loop())
    ws = FakeSocket()
    ch = sess.SubjectChannel(ws)
    assert await m.attach(subj.id, ch)
    ch.task = asyncio.get_running_loop().create_task(ch.pump())
    run, step = study.protocol.start_run(subj.id)
    lr = m.start(st.get_subject(store=store, subject_id=subj.id), run, step, study)
    return m, lr, ws


def test_catch_up_ticks_never_tick_a_finished_run(env, monkeypatch):
    """Catch-up ticks run back to back without yielding (here: a virtual clock, where every
    deadline is already due). The tick that fills the last sample must end the run; on the
    old code the next catch-up tick hit the finished loop ('the run is over') and the
    complete run was stored as interrupted."""
    store, writer, make = env
    study, subj = make(familiarisation_s=0.4, run_s=0.4)
    monkeypatch.setattr(sess.ticks, "FixedRateScheduler",
                        lambda dt: FixedRateScheduler(dt, VirtualClock()))
    failures = []
    monkeypatch.setattr(sess.SessionManager, "run_failed",
                        lambda self, lr, exc: failures.append(exc))

    async def go():
        m, lr, _ = await _start(store, writer, study, subj)
        lr.feed((0.2, 0.0))
        await asyncio.wait_for(lr.task, 10)
        return m, lr
    m, lr = asyncio.run(go())
    assert failures == []
    run = st.list_runs(store=store, subject_id=subj.id)[0]
    assert (run.status, run.n_samples) == ("complete", 10)
    assert st.get_subject(store=store, subject_id=subj.id).step == 3  # advanced once
    done = [e for e in st.list_events(store=store, subject_id=subj.id)
            if e.kind == "run_done"]
    assert len(done) == 1 and done[0].detail["run_id"] == run.id


@pytest.mark.parametrize("status", ["interrupted", "aborted"])
def test_a_run_with_all_its_samples_is_complete_whatever_ends_it(env, status):
    """An abort, a crash report or the shutdown that races the last tick: the run has every
    sample, so it is complete (and the subject advanced), never interrupted."""
    store, writer, make = env
    study, subj = make(familiarisation_s=0.4, run_s=0.4)

    async def go():
        m, lr, _ = await _start(store, writer, study, subj)
        lr.feed((0.0, 0.0))
        while not lr.loop.done:
            lr.feed((0.0, 0.0))
            await asyncio.sleep(0.005)
        await m.finish(lr, status, "too late")   # before the run's own task got to it
        await asyncio.sleep(0.1)
        return lr
    asyncio.run(go())
    run = st.list_runs(store=store, subject_id=subj.id)[0]
    assert run.status == "complete" and run.n_samples == 10
    assert st.get_subject(store=store, subject_id=subj.id).step == 3


def test_silent_input_pauses_the_run_and_input_resumes_it(env):
    store, writer, make = env
    study, subj = make(familiarisation_s=3.0, run_s=3.0, input_timeout_s=0.3)

    async def go():
        m, lr, ws = await _start(store, writer, study, subj)
        for _ in range(20):                      # 0.4 s of input at 50 Hz
            lr.feed((0.5, 0.0))
            await asyncio.sleep(0.02)
        k_stall = lr.loop.k
        await asyncio.sleep(0.8)                 # the page freezes
        paused = (lr.phase, lr.pauses.sorted(), lr.loop.k)
        while not lr.loop.done:                  # and comes back
            lr.feed((0.5, 0.0))
            await asyncio.sleep(0.02)
        await asyncio.wait_for(lr.task, 10)
        return k_stall, paused, ws
    k_stall, paused, ws = asyncio.run(go())
    assert paused[0] == "paused" and paused[1] == ["input"]
    # the run stopped ticking within the timeout: ≤ 0.3 s of silence + one tick
    assert paused[2] - k_stall <= int(0.3 / 0.04) + 2
    assert any(m.get("paused_for") == ["input"] for m in ws.sent if m["type"] == "state")
    run = st.list_runs(store=store, subject_id=subj.id)[0]
    ev = [e for e in st.list_events(store=store, subject_id=subj.id)]
    reasons = [e.detail["reason"] for e in ev if e.kind == "run_paused"]
    assert reasons == ["input"] and any(e.kind == "run_resumed" for e in ev)
    # stale ticks: between 0.2 s (stale) and 0.3 s (pause) of silence
    assert 1 <= run.stale_samples <= 4
    assert 0.35 <= run.paused_s <= 1.0     # 0.8 s of silence less the 0.3 s timeout
    assert run.missed_ticks is not None and run.dropped_inputs == 0


def test_older_or_repeated_seq_is_dropped_and_counted(env):
    store, writer, make = env
    study, subj = make(familiarisation_s=1.0, run_s=1.0)

    async def go():
        m, lr, _ = await _start(store, writer, study, subj)
        lr.feed((0.5, 0.0), seq=10)
        lr.feed((-0.9, 0.9), seq=9)     # older: dropped
        lr.feed((-0.9, 0.9), seq=10)    # repeated: dropped
        held = lr.input.held.axes
        seq = 11
        while not lr.loop.done:
            lr.feed((0.5, 0.0), seq=seq)
            seq += 1
            await asyncio.sleep(0.02)
        lr.new_connection()             # a new socket numbers from 0 again
        lr.feed((0.1, 0.0), seq=0)
        after = lr.input.held.axes
        await asyncio.wait_for(lr.task, 10)
        return held, after
    held, after = asyncio.run(go())
    assert held == (0.5, 0.0) and after == (0.1, 0.0)
    run = [r for r in st.list_runs(store=store, subject_id=subj.id)][0]
    assert run.dropped_inputs == 2
    axes = st.get_samples(store=store, run_id=run.id)[:, 12]
    assert not (axes == -0.9).any()


def test_too_much_stale_input_makes_a_trial_run_invalid_and_repeated(env):
    store, writer, make = env
    study, subj = make(familiarisation_s=0.4, run_s=2.0, input_timeout_s=0.45,
                       max_stale_fraction=0.02)

    async def go():
        m, lr, _ = await _start(store, writer, study, subj)   # familiarisation
        while not lr.task.done():
            lr.feed((0.0, 0.0))
            await asyncio.sleep(0.02)
        run, step = study.protocol.start_run(subj.id)       # the first trial run
        lr = m.start(st.get_subject(store=store, subject_id=subj.id), run, step, study)
        n = 0
        while not lr.task.done():
            n += 1
            if n % 20 < 15:          # 0.1 s gaps: with 0.04 s ticks, some read stale
                lr.feed((0.3, 0.0))
            else:
                await asyncio.sleep(0.04)
            await asyncio.sleep(0.02)
        return lr
    asyncio.run(go())
    trial = [r for r in st.list_runs(store=store, subject_id=subj.id) if r.kind == "trial"]
    assert len(trial) == 1 and trial[0].status == "invalid"
    assert trial[0].stale_samples > 0.02 * trial[0].n_samples
    assert "stale input" in trial[0].reason
    # repeated like an interrupted run: the subject is still at that run
    s = st.get_subject(store=store, subject_id=subj.id)
    assert s.step == trial[0].step
    run2, _ = study.protocol.start_run(subj.id)
    assert run2.attempt == 2 and run2.step == trial[0].step


@pytest.mark.parametrize("kind", ["familiarisation", "trial"])
@pytest.mark.parametrize("status", ["restarted", "aborted", "interrupted"])
def test_every_ended_attempt_records_its_sample_count(env, status, kind):
    """Issue 26 §1: an attempt cut midway (restart, abort, a crash) records how many samples
    it has, and that count is the rows stored for it. A restarted attempt had NULL, so the
    export said 0 and the replay 'no samples' while its rows were there."""
    store, writer, make = env
    study, subj = make(familiarisation_s=3.0 if kind == "familiarisation" else 0.4, run_s=3.0)

    async def go():
        m, lr, _ = await _start(store, writer, study, subj)
        if kind == "trial":                       # the familiarisation first, in full
            while not lr.task.done():
                lr.feed((0.0, 0.0))
                await asyncio.sleep(0.02)
            run, step = study.protocol.start_run(subj.id)
            lr = m.start(st.get_subject(store=store, subject_id=subj.id), run, step, study)
        while lr.loop.k < 12 and not lr.loop.done:
            lr.feed((0.3, 0.1))
            await asyncio.sleep(0.02)
        ended = await m.stop_run(subj.id, status, "cut by the test")
        if status == "restarted":                 # what the restart route does next
            study.protocol.restart_run(subj.id, reason="cut by the test", ended=ended)
        return lr.run.id
    run_id = asyncio.run(go())
    run = st.get_run(store=store, run_id=run_id)
    rows = st.get_samples(store=store, run_id=run_id)
    assert run.status == status
    assert run.n_samples is not None and run.n_samples >= 12
    assert run.n_samples == len(rows)
    assert run.stale_samples is not None and run.paused_s is not None


def test_the_subjects_view_choice_holds_for_the_session(env):
    """Issue 26 §4: with view = "subject-choice" every drive began at the top view again
    while the page's box stayed ticked. The choice now carries to the next drive, recorded
    in its samples and in the audit log at its first sample."""
    store, writer, make = env
    study, subj = make(familiarisation_s=0.4, run_s=0.4, view="subject-choice")

    async def go():
        m, lr, _ = await _start(store, writer, study, subj)
        assert lr.view.mode == "top" and lr.set_view("chase")
        while not lr.task.done():
            lr.feed((0.0, 0.0))
            await asyncio.sleep(0.02)
        run, step = study.protocol.start_run(subj.id)
        lr2 = m.start(st.get_subject(store=store, subject_id=subj.id), run, step, study)
        view = lr2.view.mode
        while not lr2.task.done():
            lr2.feed((0.0, 0.0))
            await asyncio.sleep(0.02)
        await asyncio.sleep(0.2)
        return view, lr2.run.id
    view, run_id = asyncio.run(go())
    assert view == "chase"
    samples = st.get_samples(store=store, run_id=run_id)
    assert len(samples) == 10 and (samples[:, -1] == 1).all()      # the view column: chase
    ev = [e for e in st.list_events(store=store, subject_id=subj.id) if e.kind == "view_changed"]
    assert [(e.run_id == run_id, e.detail["view"], e.detail["k"]) for e in ev][-1] == \
        (True, "chase", 0)


def test_a_stalled_server_loop_does_not_read_as_silent_input(env):
    """Issue 26 §10: under load the server's own loop stalls; the page's input keeps
    arriving but waits unread in the socket, and the catch-up ticks judged its age by the
    wall clock: stale samples and an input pause with its countdown, the page not at fault.
    Here a thread plays the network (input handed to the loop at 30 Hz, as socket data is)
    while the loop is blocked for 0.7 s, longer than the 0.5 s input timeout."""
    import threading
    import time as _time
    store, writer, make = env
    study, subj = make(familiarisation_s=3.0, run_s=3.0, input_timeout_s=0.5)

    async def go():
        m, lr, _ = await _start(store, writer, study, subj)
        loop = asyncio.get_running_loop()
        q: asyncio.Queue = asyncio.Queue()
        stop = threading.Event()

        # socket readable → the websocket protocol's reader → its message queue → the
        # app's receive(): one loop turn each, as for a real frame
        def deliver(x, turns=2):
            if turns:
                loop.call_soon(deliver, x, turns - 1)
            else:
                q.put_nowait(x)

        def network():
            while not stop.is_set():
                loop.call_soon_threadsafe(deliver, (0.4, 0.0))
                _time.sleep(1 / 30)

        async def reader():          # the subject's receive loop
            while True:
                lr.feed(await q.get())
        t = threading.Thread(target=network, daemon=True)
        t.start()
        rd = loop.create_task(reader())
        await asyncio.sleep(0.6)
        k0 = lr.loop.k
        _time.sleep(0.7)             # the loop stalls (a long GC, a starved core)
        await asyncio.sleep(0.5)
        reasons = [e.detail["reason"] for e in st.list_events(store=store, subject_id=subj.id)
                   if e.kind == "run_paused"] + lr.pauses.sorted()
        k1 = lr.loop.k
        stop.set()
        rd.cancel()
        await m.stop_run(subj.id, "aborted", "end of test")
        return k0, k1, reasons, lr.run.id
    k0, k1, reasons, run_id = asyncio.run(go())
    writer.flush(5.0)
    samples = st.get_samples(store=store, run_id=run_id)
    stale = samples[:, 14]
    assert "input" not in reasons, reasons
    assert k1 > k0
    assert stale[k0:k1].sum() == 0, (k0, k1, np.flatnonzero(stale))


@pytest.mark.parametrize("status", ["restarted", "aborted", "interrupted"])
def test_a_run_stopped_before_its_first_tick_is_recorded(env, status):
    """Restart or abort pressed before a run's first sample: the end's RMSE was computed
    from no samples and the route answered 500 (found by the control test of issue 25's
    redesign); the run is recorded with 0 samples and no RMSE."""
    store, writer, make = env
    study, subj = make(familiarisation_s=3.0, run_s=3.0)

    async def go():
        m, lr, _ = await _start(store, writer, study, subj)
        assert lr.loop.k == 0
        out = await m.stop_run(subj.id, status, "before it began")
        if status == "restarted":
            study.protocol.restart_run(subj.id, reason="before it began", ended=out)
        return out
    out = asyncio.run(go())
    assert (out.status, out.n_samples, out.rmse) == (status, 0, None)
    run = st.get_run(store=store, run_id=out.run_id)
    assert (run.status, run.n_samples, run.rmse) == (status, 0, None)
