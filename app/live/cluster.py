"""This server as one worker among several on a PostgreSQL study (``lisc serve --worker``).

A worker drives a subject only while it holds the subject's lease
(:mod:`study.storage.leases`): it takes the lease before it accepts the subject's socket
and keeps it while the socket is open or a run is live. One thread of its own, on its own
connection, does every :attr:`Cluster.PASS_S`:

* renews the leases this worker holds (every other pass: a heartbeat of at most 0.5 s;
  a lease not renewed expires :attr:`Cluster.TTL_S` after its last renewal);
* publishes the state of its live runs and reads every other worker's (for the dashboard:
  at most about half a second old);
* takes the run controls other workers' dashboards sent to it and runs them on the loop.

The lease is also kept locally as a deadline (:meth:`Cluster.may_drive`), taken before each
renewal was asked for, a margin short of the TTL: a worker cut off from the database stops
ticking its runs before any other worker can take them over, so two workers never drive one
subject. A worker that finds a lease taken from it drops that run without recording its end
(the new owner records it).
"""
from __future__ import annotations

import asyncio
import logging
import os
import socket
import threading
import time
from typing import Callable

from study.storage import leases
from study.storage.postgres import pg_connect

__all__ = ["Cluster"]

log = logging.getLogger("lisc.cluster")


class Cluster:
    """The worker ``name`` on the PostgreSQL database ``url``."""

    #: one pass of the thread (commands and live state); the leases every other pass
    PASS_S = 0.25
    #: a lease's life after its last renewal (issue 23 §3: expiry ≤ 5 s)
    TTL_S = 4.0
    #: the local deadline stops ticks this long before the lease could expire
    MARGIN_S = 1.0
    #: other workers' live states older than this are not shown
    LIVE_MAX_AGE_S = 1.5

    def __init__(self, url: str, name: str, *, loop: asyncio.AbstractEventLoop):
        self.url, self.name, self.loop = url, name, loop
        self._states: Callable[[], dict] = dict
        self._on_lost = self._on_renewed = self._on_command = lambda *a: None
        self.host = socket.gethostname()
        self._conn = pg_connect(url, application_name=f"lisc worker {name} leases")
        self._calls = pg_connect(url, application_name=f"lisc worker {name}")
        self._calls_lock = threading.Lock()
        leases.ensure_tables(self._conn)
        leases.register_worker(self._conn, name, self.host, os.getpid())
        self._held: dict[int, float] = {}     # subject -> monotonic deadline of safe driving
        self._lock = threading.Lock()
        self.remote: dict[int, dict] = {}     # other workers' live states (replaced per pass)
        self.error: str | None = None         # the thread's last database error, if any
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="lisc-cluster", daemon=True)

    def start(self, *, states: Callable[[], dict], on_lost: Callable[[int], None],
              on_renewed: Callable[[set], None],
              on_command: Callable[[int, int, str, str], None]) -> None:
        """Start the thread. It calls ``on_lost(subject)``, ``on_renewed(subjects)`` and
        ``on_command(id, subject, action, reason)`` on the loop, and ``states()`` (this
        worker's live states by subject) in its own thread."""
        self._states, self._on_lost = states, on_lost
        self._on_renewed, self._on_command = on_renewed, on_command
        self._thread.start()

    # -- called off the loop (asyncio.to_thread) -----------------------------------------
    def _call(self, fn, *args):
        with self._calls_lock:
            return fn(self._calls, *args)

    def acquire(self, subject_id: int) -> tuple[bool, str | None]:
        """Take the subject's lease: ``(True, previous owner or None)``, or ``(False,
        owner)`` while another worker's lease is live."""
        t0 = time.monotonic()
        epoch, who = self._call(leases.acquire, subject_id, self.name, self.TTL_S)
        if epoch is None:
            return False, who
        with self._lock:
            self._held[subject_id] = t0 + self.TTL_S - self.MARGIN_S
        return True, who

    def acquire_wait(self, subject_id: int, timeout: float) -> tuple[bool, str | None]:
        """:meth:`acquire`, retried each pass for ``timeout`` s: the lease of a worker that
        just died is free once it expires."""
        deadline = time.monotonic() + timeout
        while True:
            ok, who = self.acquire(subject_id)
            if ok or time.monotonic() >= deadline:
                return ok, who
            time.sleep(self.PASS_S * 2)

    def release(self, subject_id: int) -> None:
        with self._lock:
            if self._held.pop(subject_id, None) is None:
                return
        self._call(leases.release, subject_id, self.name)

    def owner(self, subject_id: int) -> str | None:
        """The worker whose lease on the subject is live, or None."""
        got = self._call(leases.lease_of, subject_id)
        return got[0] if got is not None and got[1] else None

    def relay(self, subject_id: int, worker: str, action: str, reason: str,
              timeout: float = 3.0) -> dict | None:
        """Send a run control to ``worker`` and wait for its result (None: no answer)."""
        cid = self._call(leases.send_command, subject_id, worker, action, reason, self.name)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            time.sleep(0.05)
            res = self._call(leases.command_result, cid)
            if res is not None:
                return res
        return None

    def finish_command(self, command_id: int, result: dict) -> None:
        self._call(leases.finish_command, command_id, result)

    # -- read anywhere --------------------------------------------------------------------
    def may_drive(self, subject_id: int) -> bool:
        """Is this worker's lease on the subject surely live now? (each tick asks)"""
        until = self._held.get(subject_id)
        return until is not None and time.monotonic() < until

    def holds(self, subject_id: int) -> bool:
        return subject_id in self._held

    # -- the thread -----------------------------------------------------------------------
    def _run(self) -> None:
        n = 0
        while not self._stop.wait(self.PASS_S):
            n += 1
            try:
                self._pass(renew=n % 2 == 0)
                self.error = None
            except Exception as exc:   # the database is away: keep trying each pass
                self.error = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
                log.warning("cluster pass failed: %s", self.error)
                self._reconnect()

    def _reconnect(self) -> None:
        try:
            self._conn.close()
        except Exception:
            pass
        try:
            self._conn = pg_connect(self.url, application_name=f"lisc worker {self.name} leases")
        except Exception:
            pass

    def _pass(self, *, renew: bool) -> None:
        c = self._conn
        if renew:
            with self._lock:
                ids = list(self._held)
            t0 = time.monotonic()
            kept = leases.renew(c, self.name, self.TTL_S, ids)
            lost = set(ids) - kept
            with self._lock:
                for sid in kept:
                    if sid in self._held:
                        self._held[sid] = t0 + self.TTL_S - self.MARGIN_S
                for sid in lost:
                    self._held.pop(sid, None)
            for sid in lost:
                self._post(self._on_lost, sid)
            if kept:
                self._post(self._on_renewed, kept)
        leases.publish_live(c, self.name, {sid: s for sid, s in self._states().items()
                                           if sid in self._held})
        self.remote = leases.read_live(c, max_age_s=self.LIVE_MAX_AGE_S, exclude=self.name)
        for cmd in leases.take_commands(c, self.name):
            self._post(self._on_command, *cmd)

    def _post(self, fn, *args) -> None:
        try:
            self.loop.call_soon_threadsafe(fn, *args)
        except RuntimeError:   # the loop has closed: the server is stopping
            pass

    def close(self) -> None:
        """Stop the thread and give back every lease (the pages go to another worker)."""
        self._stop.set()
        self._thread.join(2.0)
        try:
            leases.release_all(self._conn, self.name)
        except Exception as exc:
            log.warning("leases not released (they expire in %.0f s): %r", self.TTL_S, exc)
        for conn in (self._conn, self._calls):
            try:
                conn.close()
            except Exception:
                pass
