"""What every store gives the functions of :mod:`study.storage.queries`."""
from __future__ import annotations

import dataclasses
from contextlib import AbstractContextManager
from typing import Any, Callable, Protocol, Sequence

__all__ = ["Store", "Conn", "CommitSteps", "is_url", "describe", "beside"]


class Conn(Protocol):
    """A connection inside :meth:`Store.tx` or :meth:`Store.read`: ``?`` placeholders, rows
    read by name (``r["id"]``) or by position (``r[0]``), ``rowcount`` on the cursor."""

    def execute(self, sql: str, params: Sequence[Any] = ...) -> Any: ...

    def executemany(self, sql: str, params: Any) -> Any: ...


@dataclasses.dataclass(frozen=True)
class CommitSteps:
    """What the sample writer's commit does on one backend's connection: the statement that
    begins it, the driver's errors, and ``insert(conn, [(run_id, rows), …])``."""
    begin: str
    errors: tuple
    insert: Callable[[Any, list], None]


class Store(Protocol):
    """A study database. ``kind`` is ``"sqlite"`` or ``"postgresql"``; ``where`` names it
    for people (a file path, or a URL without its password)."""

    kind: str

    @property
    def db(self) -> str:
        """What ``--db`` said: the file path or the URL (to open another connection)."""

    @property
    def where(self) -> str: ...

    def tx(self) -> AbstractContextManager[Conn]:
        """One write transaction; no other writer of the database runs meanwhile."""

    def read(self) -> AbstractContextManager[Conn]:
        """A connection for reads (each statement sees committed data)."""

    def snapshot(self) -> AbstractContextManager[Conn]:
        """A read transaction: every statement in it sees the same moment."""

    def checkpoint(self) -> None:
        """Fold a write-ahead log into the database file, where there is one."""

    def close(self, timeout: float = -1) -> bool: ...


def is_url(db: str) -> bool:
    """Whether ``--db`` names a PostgreSQL database (``postgresql://…``) rather than a file."""
    return str(db).startswith(("postgresql://", "postgres://"))


def beside(db: str, name: str):
    """The local file called ``name`` that belongs with database ``db``: beside an SQLite
    file; for a PostgreSQL URL, ``data/<database name>.<name>`` (a URL is never a path)."""
    from pathlib import Path
    if not is_url(db):
        return Path(db).with_name(name)
    from urllib.parse import urlsplit
    base = urlsplit(str(db)).path.strip("/") or "postgresql"
    base = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in base)
    return Path("data") / f"{base}.{name}"


def describe(db: str) -> str:
    """``db`` for messages and logs: a URL without its password."""
    if not is_url(db):
        return str(db)
    from urllib.parse import urlsplit, urlunsplit
    u = urlsplit(str(db))
    if u.password is None:
        return str(db)
    netloc = u.netloc.rsplit("@", 1)
    user = (u.username or "") + ":***"
    return urlunsplit(u._replace(netloc=f"{user}@{netloc[-1]}"))
