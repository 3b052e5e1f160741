"""What a live run needs from the rest of the server, as typed ports (``typing.Protocol``):
the run is written against these, and the tests hand it fakes that satisfy them.

=====================  ===============================================================
:class:`SampleSink`     where a run's rows and audit events go (the sample writer)
:class:`TickScheduler`  who ticks it at 25 Hz (the tick groups)
:class:`ViewerRegistry` who gives it a viewer key and tells it when its view connects
=====================  ===============================================================
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, Callable, Protocol

if TYPE_CHECKING:
    from .run import LiveRun

__all__ = ["SampleSink", "TickScheduler", "ViewerRegistry"]


class SampleSink(Protocol):
    def submit(self, run_id: int, rows, *, copy: bool = True) -> None:
        """Queue a run's rows (an (m, ncols) array); never waits on the database."""

    def event(self, kind: str, *, study_id: int | None = None,
              subject_id: int | None = None, run_id: int | None = None,
              detail: dict | None = None) -> None:
        """Queue an audit event; never waits on the database."""

    def flush(self, timeout: float = 10.0) -> bool:
        """Block (off the loop) until everything queued is committed."""


class TickScheduler(Protocol):
    def add(self, lr: LiveRun) -> None:
        """Tick ``lr`` from its group's next deadline on."""

    def remove(self, lr: LiveRun) -> None:
        """No further tick of ``lr`` (idempotent)."""


class ViewerRegistry(Protocol):
    def new_key(self, on_connect: Callable[[Any], None], on_disconnect: Callable[[], None],
                *, subject_id: int | None = None, run_id: int | None = None) -> str:
        """A fresh viewer key; the callbacks run on the event loop."""

    def drop_key(self, key: str) -> None:
        """The key ends: its view connection is closed."""
