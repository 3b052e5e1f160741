"""The storage's errors (every backend raises these; the web app maps them once)."""
from __future__ import annotations

__all__ = ["StoreError", "NotFound", "DatabaseInUse"]


class StoreError(RuntimeError):
    """A request the data does not allow (unknown id, a step out of order, …)."""


class NotFound(StoreError):
    """No row with that id (the web app answers 404)."""


class DatabaseInUse(StoreError):
    """Another lisc server holds the database."""
