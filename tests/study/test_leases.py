"""The leases, live states and relayed controls of several workers (study.storage.leases) and
the workers' database lock, on a real PostgreSQL server."""
import threading
import time

import pytest

from study import storage as st
from study.storage import leases
from study.storage.postgres import pg_connect


@pytest.fixture
def conn(pg_url):
    st.open_store(pg_url).close()     # the study's schema, as a server starts with
    c = pg_connect(pg_url)
    leases.ensure_tables(c)
    yield c
    c.close()


def test_a_live_lease_is_never_taken_and_an_expired_one_is(conn):
    assert leases.acquire(conn, 7, "a", 0.6) == (1, None)
    assert leases.acquire(conn, 7, "b", 5.0) == (None, "a")      # live: refused, owner named
    assert leases.acquire(conn, 7, "a", 0.6) == (2, None)        # one's own: renewed, epoch+1
    assert leases.lease_of(conn, 7) == ("a", True)
    time.sleep(0.8)
    assert leases.lease_of(conn, 7) == ("a", False)
    assert leases.acquire(conn, 7, "b", 5.0) == (3, "a")         # expired: taken, from a
    # a renewal by the old owner does not take it back
    assert leases.renew(conn, "a", 5.0, [7]) == set()
    assert leases.renew(conn, "b", 5.0, [7]) == {7}
    leases.release(conn, 7, "a")                                  # not a's: nothing happens
    assert leases.lease_of(conn, 7) == ("b", True)
    leases.release(conn, 7, "b")
    assert leases.lease_of(conn, 7) is None


def test_an_expired_lease_nobody_took_is_renewed_by_its_owner(conn):
    leases.acquire(conn, 3, "a", 0.2)
    time.sleep(0.4)
    assert leases.renew(conn, "a", 5.0, [3]) == {3}
    assert leases.lease_of(conn, 3) == ("a", True)


def test_eight_workers_racing_for_one_subject_give_it_to_one(pg_url, conn):
    won, errors = [], []

    def race(name):
        c = pg_connect(pg_url)
        try:
            epoch, _ = leases.acquire(c, 11, name, 5.0)
            if epoch is not None:
                won.append(name)
        except Exception as exc:   # a unique violation here would be a lost race
            errors.append(exc)
        finally:
            c.close()
    threads = [threading.Thread(target=race, args=(f"w{i}",)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == [] and len(won) == 1, (won, errors)
    assert leases.lease_of(conn, 11) == (won[0], True)


def test_live_states_are_shown_only_while_fresh_and_leased(conn):
    leases.acquire(conn, 1, "a", 5.0)
    leases.acquire(conn, 2, "b", 5.0)
    leases.publish_live(conn, "a", {1: {"phase": "running", "k": 10}})
    leases.publish_live(conn, "b", {2: {"connected": True}})
    got = leases.read_live(conn, max_age_s=1.0)
    assert got[1]["phase"] == "running" and got[1]["worker"] == "a" and got[1]["age_s"] < 1
    assert got[2] == {"connected": True, "worker": "b", "age_s": got[2]["age_s"]}
    assert set(leases.read_live(conn, max_age_s=1.0, exclude="a")) == {2}   # a's own: not
    # Several at once, text that needs escaping in JSON and in SQL, one subject dropped: the
    # states go as one JSON document and come back as they were.
    odd = {"label": 'Set "A" \\ <b>\u00e9</b>\n\'; DROP', "k": [1, 2.5, None]}
    for sid in (3, 4):
        leases.acquire(conn, sid, "a", 5.0)
    leases.publish_live(conn, "a", {1: odd, 3: {"k": 3}, 4: {"k": 4}})
    leases.publish_live(conn, "a", {1: odd, 4: {"k": 5}})
    got = leases.read_live(conn, max_age_s=1.0, exclude="b")
    assert set(got) == {1, 4} and got[4]["k"] == 5
    assert {k: got[1][k] for k in odd} == odd
    leases.publish_live(conn, "a", {})                     # a's subjects left it
    assert set(leases.read_live(conn, max_age_s=1.0)) == {2}
    time.sleep(0.3)
    assert leases.read_live(conn, max_age_s=0.2) == {}      # stale: not shown
    leases.release_all(conn, "b")
    assert leases.read_live(conn, max_age_s=10) == {}


def test_a_relayed_control_is_taken_once_and_answered(conn):
    cid = leases.send_command(conn, 5, "a", "pause", "why", "b")
    assert leases.command_result(conn, cid) is None
    assert leases.take_commands(conn, "b") == []
    assert leases.take_commands(conn, "a") == [(cid, 5, "pause", "why")]
    assert leases.take_commands(conn, "a") == []            # once
    leases.finish_command(conn, cid, {"ok": True})
    assert leases.command_result(conn, cid) == {"ok": True}


def test_workers_share_a_database_a_lone_server_does_not(pg_url):
    st.open_store(pg_url).close()
    a = st.lock_for_server(pg_url, "a")
    b = st.lock_for_server(pg_url, "b")
    try:
        with pytest.raises(st.DatabaseInUse, match="worker 'a' already runs on"):
            st.lock_for_server(pg_url, "a")
        with pytest.raises(st.DatabaseInUse, match="in use by another lisc server"):
            st.lock_for_server(pg_url)
    finally:
        a.release()
        b.release()
    lone = st.lock_for_server(pg_url)
    try:
        with pytest.raises(st.DatabaseInUse, match="in use by a lone lisc server"):
            st.lock_for_server(pg_url, "c")
    finally:
        lone.release()


def test_an_sqlite_file_takes_no_worker(tmp_path):
    with pytest.raises(st.StoreError, match="workers share a PostgreSQL database"):
        st.lock_for_server(str(tmp_path / "x.db"), "a")
