"""The storage's errors (every backend raises these; the web app maps them once)."""
from __future__ import annotations

__all__ = ["StoreError", "NotFound", "DatabaseInUse", "LinkClosed", "first_line"]


class StoreError(RuntimeError):
    """A request the data does not allow (unknown id, a step out of order, …)."""


class NotFound(StoreError):
    """No row with that id (the web app answers 404)."""


class LinkClosed(StoreError):
    """An online study's enrolment link takes no one new (its quota is full)."""


class DatabaseInUse(StoreError):
    """Another lisc server holds the database."""


def first_line(exc: BaseException) -> str:
    """A driver error's first line (psycopg's messages go on with hints and context)."""
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0]
