"""What one subject's tick costs the server's event loop, part by part (issue 23 §1). Prints
figures; not a timed test.

A live run in-process, as the server builds it (the server's SessionManager on a real SQLite
store and sample writer, no HTTP, no viewer): its tick groups are stopped and the parts of a
tick are called directly, each ``--n`` times: the input message's validation, ``feed``,
``LiveRun.tick`` (of which ``ClosedLoop.tick`` and the plant's step), the state message,
the snapshot for other threads, and the whole of one subject's tick with
``--state-every 1`` (input, tick, publish, the message's JSON). The socket's send and the
writer's insert are not in these figures (``bench/load.py`` and ``bench/writer_lag.py``).

The run is the familiarisation run (the plain vehicle controller); a condition's controller
step differs by under 1 µs.

Run: .venv/bin/python bench/tick_path.py [--n 20000]
"""
from __future__ import annotations

import argparse
import asyncio
import os
import platform
import sys
import tempfile
import time
import timeit
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import orjson
from threadpoolctl import threadpool_limits

from app import live as sess
from app.config import Settings
from app.routes.subject import _msg
from study import storage as st
from study.storage.writer import SampleWriter
from tests.studies import subject_ready_to_drive


class _Socket:
    async def send_text(self, text):
        pass


async def _measure(store, writer, study, subj, n: int) -> list:
    m = sess.SessionManager(store, writer, Settings(viewer=False, countdown_s=0,
                                                    state_every=1), None)
    m.bind(asyncio.get_running_loop())
    ch = sess.SubjectChannel(_Socket())
    if not await m.attach(subj.id, ch):
        raise RuntimeError("the subject's channel was refused")
    run, step = study.protocol.start_run(subj.id)
    lr = m.start(st.get_subject(store=store, subject_id=subj.id), run, step, study)
    lr.feed((0.1, 0.0), 0)
    t_end = time.monotonic() + 5
    while lr.loop.k < 3:          # running: the countdown (0 s) is over and it ticks
        if time.monotonic() > t_end:
            raise RuntimeError(f"the run did not start ticking (phase {lr.phase})")
        await asyncio.sleep(0.01)
    m.ticker.cancel()
    m.ticker.remove(lr)
    seq = [1000]
    text = '{"type": "input", "axes": [0.1234, -0.5], "seq": 1234}'

    def feed():
        seq[0] += 1
        lr.feed((0.2, -0.1), seq[0])

    def tick():
        lr.tick(time.perf_counter(), False, 0)

    def whole():
        feed()
        tick()
        msg = lr.publish()
        orjson.dumps(msg).decode()
    x = lr.loop.x
    parts = [("input message: pydantic validate_json", lambda: _msg.validate_json(text)),
             ("LiveRun.feed", feed),
             ("LiveRun.tick (writer hand-off, stats)", tick),
             ("  ClosedLoop.tick", lambda: lr.loop.tick((0.2, 0.1))),
             ("    Plant.step", lambda: lr.loop.plant.step(x, 0.1, (0.1, 0.2))),
             ("LiveRun.public_state (state message)", lr.public_state),
             ("snapshot for other threads (every 5th tick)", lr._changed),
             ("orjson of the state message", lambda s=lr.public_state(): orjson.dumps(s)),
             ("one subject's tick: feed + tick + publish + JSON", whole)]
    out = []
    for name, f in parts:
        if lr.loop.k + 3 * n >= lr.loop.track.n_ticks:
            raise RuntimeError("the run is too short for --n")
        out.append((name, min(timeit.repeat(f, number=n, repeat=3)) / n))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20000, help="calls per part (best of 3)")
    a = ap.parse_args()
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}; best of 3 × {a.n} calls")
    with tempfile.TemporaryDirectory() as tmp, threadpool_limits(1):
        db = str(Path(tmp) / "tick.db")
        store = st.open_store(db)
        # a run long enough for every part's calls (each advances the loop)
        study, subj = subject_ready_to_drive(store, familiarisation_s=40 * a.n * 0.04 + 60,
                                             run_s=60.0, input_timeout_s=1e6)
        writer = SampleWriter(db, flush_interval=0.5, lock=store.lock,
                              on_moved=store.reopen)
        try:
            res = asyncio.run(_measure(store, writer, study, subj, a.n))
        finally:
            writer.close()
            store.close()
    for name, s in res:
        print(f"{name:<52} {s * 1e6:7.2f} µs")


if __name__ == "__main__":
    main()
