"""A worker's side of the leases (app.live.cluster.Cluster) on a real PostgreSQL server: a
lease taken from it is reported within a heartbeat, a worker that stops renewing stops
driving before its lease can expire, and a control relayed from another worker arrives."""
import asyncio
import threading
import time

import pytest

from app.live.cluster import Cluster
from study import storage as st
from study.storage import leases
from study.storage.postgres import pg_connect


@pytest.fixture
def loop():
    lp = asyncio.new_event_loop()
    t = threading.Thread(target=lp.run_forever, daemon=True)
    t.start()
    yield lp
    lp.call_soon_threadsafe(lp.stop)
    t.join(2)
    lp.close()


def _cluster(url, name, loop, calls):
    st.open_store(url).close()
    c = Cluster(url, name, loop=loop)
    c.start(states=lambda: {}, on_lost=lambda sid: calls.append(("lost", sid, time.monotonic())),
            on_renewed=lambda ids: calls.append(("renewed", set(ids), time.monotonic())),
            on_command=lambda *cmd: calls.append(("command", cmd, time.monotonic())))
    return c


def test_a_lease_taken_from_a_worker_is_reported_within_a_heartbeat(pg_url, loop):
    calls = []
    a = _cluster(pg_url, "a", loop, calls)
    try:
        assert a.acquire(4) == (True, None) and a.may_drive(4)
        conn = pg_connect(pg_url)
        conn.execute("UPDATE lisc_leases SET expires_at = now() - interval '1 second'")
        t0 = time.monotonic()
        assert leases.acquire(conn, 4, "b", 5.0)[0] is not None
        deadline = t0 + 2
        while not any(c[0] == "lost" for c in calls):
            assert time.monotonic() < deadline, calls
            time.sleep(0.02)
        lost = next(c for c in calls if c[0] == "lost")
        assert lost[1] == 4 and lost[2] - t0 <= 0.6      # one renewal pass (0.5 s)
        assert not a.may_drive(4) and not a.holds(4)
        conn.close()
    finally:
        a.close()


def test_a_worker_that_stops_renewing_stops_driving_before_its_lease_expires(pg_url, loop):
    calls = []
    a = _cluster(pg_url, "a", loop, calls)
    try:
        a.acquire(9)
        time.sleep(1.2)                                   # renewed at least twice
        assert any(c[0] == "renewed" and 9 in c[1] for c in calls)
        a._stop.set()                                     # a stalled worker: no more passes
        a._thread.join(2)
        stalled = time.monotonic()
        conn = pg_connect(pg_url)
        while a.may_drive(9):
            time.sleep(0.02)
        stopped = time.monotonic() - stalled
        # its ticks stop first (the local deadline), then the lease expires for the others
        assert leases.lease_of(conn, 9) == ("a", True)
        assert stopped <= Cluster.TTL_S - Cluster.MARGIN_S + 0.1, stopped
        deadline = time.monotonic() + Cluster.TTL_S
        while leases.lease_of(conn, 9)[1]:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        expired = time.monotonic() - stalled
        assert stopped + 0.5 <= expired <= Cluster.TTL_S + 0.2, (stopped, expired)
        conn.close()
    finally:
        a.close()


def test_a_control_relayed_by_another_worker_arrives_and_is_answered(pg_url, loop):
    calls_a, calls_b = [], []
    a = _cluster(pg_url, "a", loop, calls_a)
    b = _cluster(pg_url, "b", loop, calls_b)
    try:
        a.acquire(2)
        assert b.owner(2) == "a"

        def answer():
            while not any(c[0] == "command" for c in calls_a):
                time.sleep(0.01)
            cid, sid, action, reason = next(c for c in calls_a if c[0] == "command")[1]
            a.finish_command(cid, {"ok": True, "seen": [sid, action, reason]})
        threading.Thread(target=answer, daemon=True).start()
        t0 = time.monotonic()
        res = b.relay(2, "a", "pause", "from b")
        took = time.monotonic() - t0
        assert res == {"ok": True, "seen": [2, "pause", "from b"]}
        assert took <= 1.0, took
        assert calls_b == [] or all(c[0] != "command" for c in calls_b)
    finally:
        a.close()
        b.close()
    conn = pg_connect(pg_url)
    assert conn.execute("SELECT count(*) FROM lisc_leases").fetchone()[0] == 0  # given back
    conn.close()
