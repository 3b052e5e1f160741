"""Several ``lisc serve --worker`` processes on one PostgreSQL database, optionally behind
nginx (:mod:`tests.proxy`): the parts of the multi-worker tests and benchmarks."""
from __future__ import annotations

import time
from pathlib import Path

import psycopg

from tests.proxy import Nginx

from .conftest import Server

__all__ = ["Workers", "WORKER_STUDY", "worker_study"]


def worker_study(run_s: float = 8.0) -> str:
    """The workers' study config, with runs of ``run_s`` seconds."""
    return f'name = "workers"\nseed = 5\nfamiliarisation_s = 1.0\nrun_s = {float(run_s)}\n'


WORKER_STUDY = worker_study()


class Workers:
    """``names`` workers on ``pg_url`` (each a real server process, with its viewer unless
    ``viewer=False``), and nginx in front of them with ``proxy``; ``stop()`` ends all."""

    def __init__(self, tmp: Path, pg_url: str, names=("a", "b"), *, proxy: bool = True,
                 viewer: bool = True, study: str = WORKER_STUDY, extra_args=()):
        self.pg_url = pg_url
        self.servers: dict[str, Server] = {}
        self.proxy = None
        try:
            for name in names:
                (tmp / name).mkdir(parents=True, exist_ok=True)
                self.servers[name] = Server(
                    tmp / name, viewer=viewer, study_text=study, db=pg_url,
                    extra_args=["--worker", name, "--forwarded-allow-ips", "127.0.0.1",
                                *extra_args])
            if proxy:
                self.proxy = Nginx([f"127.0.0.1:{s.port}" for s in self.servers.values()]
                                   ).start()
        except BaseException:
            self.stop()
            raise
        self.url = self.proxy.url if self.proxy else None

    def sql(self, query: str, params=()):
        with psycopg.connect(self.pg_url, autocommit=True) as c:
            return c.execute(query, params).fetchall()

    def owner(self, subject_id: int) -> str | None:
        """The worker whose lease on the subject is live now."""
        rows = self.sql("SELECT worker FROM lisc_leases WHERE subject_id = %s AND "
                        "expires_at >= clock_timestamp()", (subject_id,))
        return rows[0][0] if rows else None

    def wait_owner(self, subject_id: int, timeout: float = 10.0) -> str:
        deadline = time.time() + timeout
        while time.time() < deadline:
            w = self.owner(subject_id)
            if w is not None:
                return w
            time.sleep(0.05)
        raise AssertionError(f"no worker took subject {subject_id} within {timeout} s")

    def stop(self) -> None:
        if self.proxy is not None:
            self.proxy.stop()
        for s in self.servers.values():
            if s.proc.poll() is None:
                s.stop()
            elif not s.log.closed:
                s.log.close()
