"""What a live run needs from the rest of the server, as typed ports (``typing.Protocol``):
the run is written against these, and the tests hand it fakes that satisfy them.

=====================  ===============================================================
:class:`SampleSink`     where a run's rows and audit events go (the sample writer)
:class:`TickScheduler`  who ticks it at 25 Hz (the tick groups), and :class:`Tickable`,
                        what the tick groups need of a run
:class:`ViewerRegistry` who gives it a viewer key and tells it when its view connects
=====================  ===============================================================
"""
from __future__ import annotations

from typing import Any, Callable, Protocol

__all__ = ["SampleSink", "TickScheduler", "ViewerRegistry", "Tickable"]


class SampleSink(Protocol):
    def submit(self, run_id: int, rows, *, copy: bool = True) -> None:
        """Queue a run's rows (an (m, ncols) array); never waits on the database."""

    def event(self, kind: str, *, study_id: int | None = None,
              subject_id: int | None = None, run_id: int | None = None,
              detail: dict | None = None) -> None:
        """Queue an audit event; never waits on the database."""

    def flush(self, timeout: float = 10.0) -> bool:
        """Block (off the loop) until everything queued is committed."""


class Tickable(Protocol):
    """What a tick group ticks (a :class:`~app.live.run.LiveRun`)."""
    subject_id: int

    @property
    def ticking(self) -> bool:
        """May it be ticked now (not paused, not ended)?"""

    def tick(self, deadline: float, group_missed: bool, skipped: int) -> bool:
        """One tick at ``deadline`` (perf_counter); False if it did not tick."""

    def publish(self) -> dict | None:
        """After its group ticked: its view, and a state message or None."""


class TickScheduler(Protocol):
    def add(self, lr: Tickable) -> None:
        """Tick ``lr`` from its group's next deadline on."""

    def remove(self, lr: Tickable) -> None:
        """No further tick of ``lr`` (idempotent)."""


class ViewerRegistry(Protocol):
    def new_key(self, on_connect: Callable[[Any], None], on_disconnect: Callable[[], None],
                *, subject_id: int | None = None, run_id: int | None = None) -> str:
        """A fresh viewer key; the callbacks run on the event loop."""

    def drop_key(self, key: str) -> None:
        """The key ends: its view connection is closed."""

    def direct(self, key: str | None) -> Any:
        """The direct path for the poses of ``key``'s open view connection, or None."""
