"""A live run inside the server's event loop: one task for its states (countdown, pause,
finish), its ticks done by the shared tick groups (:mod:`.ticks`).

Each tick reads the subject's held input, runs the same :meth:`ClosedLoop.tick` as headless
runs and hands the row to the sample writer (never waits on the database); after its group
has ticked, it updates that subject's viser scene and returns a state message for their
socket.

A run is composed of small parts, each the one owner of its state: its :class:`Pauses`
(why it does not tick, and for how long), its :class:`InputGate` (the held input, the
sequence numbers, the page's silence) and its :class:`RunView` (the viewer and the view
mode). A run pauses when the subject's socket or their viewer drops, when no input message has
arrived for the study's ``input_timeout_s`` (a frozen page, a sleeping laptop, a network
stall without FIN or RST), when the database is lost, or when the experimenter pauses it; it
resumes after a countdown once every reason has cleared. Pauses are recorded in the audit
log and as the ``paused`` flag on the first sample after each resume.

Everything here runs on the event loop; nothing else writes a run's state.
"""
from __future__ import annotations

import asyncio
import dataclasses
import time
from typing import Awaitable, Callable

from controllers.loop import ClosedLoop
from controllers.plant import Plant
from controllers.runtime import make_controller
from study.protocol.service import LoadedStudy
from study.protocol.steps import Step, course, n_runs
from study.storage.rows import RunRow, SubjectRow
from study.protocol.runs import Phase, RunOutcome, RunQuality, RunStatus, StepKind

from ..scheduler import TickStats
from .input_gate import InputGate
from .pauses import Pauses
from .ports import SampleSink, TickScheduler, ViewerRegistry
from .run_view import VIEW_CODES, RunView

__all__ = ["LiveRun", "RunContext", "LiveSnapshot", "VIEW_CODES", "new_loop", "resumed_loop"]

@dataclasses.dataclass(frozen=True)
class LiveSnapshot:
    """What other threads may know of a live run: a frozen copy the loop replaces whenever
    the run's state changes (and with every state message), never the run itself."""
    run_id: int
    phase: Phase
    k: int                       # samples so far
    n_ticks: int                 # samples of the whole run
    dt: float                    # s per tick
    paused_for: tuple[str, ...]
    viewer_key: str | None

    @property
    def t(self) -> float:
        return self.k * self.dt

    @property
    def duration(self) -> float:
        return self.n_ticks * self.dt


@dataclasses.dataclass(frozen=True)
class RunContext:
    """All a live run may reach outside itself (given by the
    :class:`~app.live.manager.SessionManager`): the writer (``event``, ``submit``), the tick
    groups (``add``, ``remove``), a way to queue a message for its subject's socket, the
    tick statistics, the viewer hub (or None), the end of a run, and two settings."""
    writer: SampleSink
    ticker: TickScheduler
    push: Callable[[int, dict], None]
    stats: TickStats
    viewer: ViewerRegistry | None
    finish: Callable[..., Awaitable[None]]
    countdown_s: float
    state_every: int
    snapshot: Callable[[int, LiveSnapshot], None] = lambda subject_id, snap: None
    #: a worker among several: may it drive this subject now (its lease is surely live)?
    may_tick: Callable[[int], bool] | None = None


#: Ticks between two snapshots of a running run for other threads (0.2 s: the dashboard
#: and the other workers may be 1 s behind; a snapshot each tick cost 2.5 µs a run).
SNAPSHOT_TICKS = 5


def new_loop(step: Step, study: LoadedStudy) -> ClosedLoop:
    """The closed loop of the run at ``step``. Familiarisation is driven with the plain
    vehicle controller (free practice)."""
    track = course(step.kind, step.trajectory, study.config, study.params.v)
    return ClosedLoop(track, make_controller(step.controller, study.controllers),
                      Plant.make(study.params))


def resumed_loop(step: Step, study: LoadedStudy, samples) -> ClosedLoop:
    """The run's loop driven again through the samples it recorded (off the event loop: a
    long run takes tens of ms); :class:`controllers.loop.ReplayMismatch` if they do not
    come out again."""
    loop = new_loop(step, study)
    loop.replay(samples)
    return loop


class LiveRun:
    """One subject's run: its closed loop and its parts (pauses, input gate, view). It
    reaches the rest of the server only through its :class:`RunContext`."""

    def __init__(self, ctx: RunContext, subject: SubjectRow, run: RunRow, step: Step,
                 study: LoadedStudy, loop: ClosedLoop | None = None):
        self.ctx = ctx
        self.subject_id = subject.id
        self.subject = subject
        self.run = run
        self.step = step
        self.study = study
        cfg = study.config
        # ``loop``: a run taken over from a worker that died, already driven again through
        # its recorded samples (:func:`resumed_loop`), so it continues where they end.
        self.loop = loop if loop is not None else new_loop(step, study)
        self.track = self.loop.track
        self.resumed_at = self.loop.k if loop is not None and loop.k else None
        self.max_stale_fraction = cfg.max_stale_fraction
        self.input = InputGate(cfg.input_timeout_s)
        self.pauses = Pauses()
        # Every switch of the view is audited and every sample records the view it was
        # driven in.
        self.view = RunView(cfg.view)
        self.missed_ticks = 0
        self.phase = Phase.WAITING
        self.countdown = 0
        self._interrupt = asyncio.Event()   # set by a pause or by the last tick
        self._flag_pause = False            # the next sample is the first after a pause
        self._every = max(1, ctx.state_every)
        self.task: asyncio.Task | None = None
        self.ended: RunStatus | None = None
        self.outcome: RunOutcome | None = None   # set with ``ended`` by the manager
        self.label = step.label(subject.labels)
        self.run_number = step.index
        self.n_runs = n_runs(subject)
        # The state message's constants, once: it may go out every tick.
        self._duration = self.track.n_ticks * self.loop.dt
        self._practice = step.kind == StepKind.FAMILIARISATION
        if ctx.viewer is not None:
            # The hub calls these on the event loop (it schedules them from viser's thread).
            self.view.key = ctx.viewer.new_key(self._viewer_connected, self._viewer_gone,
                                               subject_id=subject.id, run_id=run.id)

    def _viewer_connected(self, client) -> None:
        self.view.client = client
        self.view.direct = self.ctx.viewer.direct(self.view.key)
        self.clear_pause("viewer")

    def _viewer_gone(self) -> None:
        self.view.client = self.view.direct = None
        self.set_pause("viewer")

    # -- the event loop ---------------------------------------------------------------
    def snapshot(self) -> LiveSnapshot:
        return LiveSnapshot(run_id=self.run.id, phase=self.phase, k=self.loop.k,
                            n_ticks=self.track.n_ticks, dt=self.loop.dt,
                            paused_for=tuple(self.pauses.sorted()),
                            viewer_key=self.view.key)

    def _changed(self) -> None:
        """Hand other threads a fresh :class:`LiveSnapshot` (called on every change)."""
        self.ctx.snapshot(self.subject_id, self.snapshot())

    def public_state(self) -> dict:
        return {"type": "state", "phase": self.phase, "countdown": self.countdown,
                "t": round(self.loop.k * self.loop.dt, 2), "duration": self._duration,
                "run": self.run_number, "n_runs": self.n_runs, "label": self.label,
                "practice": self._practice, "paused_for": self.pauses.sorted(),
                "ack": self.input.ack, "view": self.view.mode, "view_choice": self.view.choice,
                # What the subject sees in the view: d_m, d_alpha, d_v, d_theta.
                "x": [round(v, 4) for v in self.loop.x.tolist()]}

    def _event(self, kind: str, **detail) -> None:
        self.ctx.writer.event(kind, subject_id=self.subject_id, run_id=self.run.id,
                              detail=detail)

    def set_pause(self, reason: str) -> None:
        if self.phase in (Phase.FINISHED, Phase.ENDED) or self.loop.done:
            return
        if self.pauses.add(reason):
            # Leaves its tick group at once; after the countdown it rejoins at the group's
            # next deadline, so the pause is not counted as missed ticks.
            self._event("run_paused", reason=reason, k=self.loop.k)
        self.ctx.ticker.remove(self)    # no tick between now and the resume
        self._interrupt.set()
        self.phase = Phase.PAUSED
        self._changed()
        self.ctx.push(self.subject_id, self.public_state())

    def clear_pause(self, reason: str) -> None:
        if reason not in self.pauses:
            return
        if self.pauses.discard(reason):
            self._event("run_resumed", reason=reason, k=self.loop.k)
        self._changed()

    def feed(self, axes, seq=None) -> None:
        """A new input message (see :class:`InputGate`: a reordered or repeated one is
        dropped and counted, never applied); it clears an input pause."""
        if self.input.feed(axes, seq, time.perf_counter()) and "input" in self.pauses:
            self.clear_pause("input")

    def new_connection(self) -> None:
        """The subject's socket was (re)opened: its sequence numbers start afresh."""
        self.input.new_connection()

    def quality(self) -> RunQuality:
        """The run's data-quality figures so far (what its row records at its end)."""
        return RunQuality(stale_samples=int(self.loop.column("stale").sum()),
                          paused_s=round(self.pauses.total_s(), 3),
                          missed_ticks=self.missed_ticks, dropped_inputs=self.input.dropped)

    def set_view(self, mode: str) -> bool:
        """The subject switched the view (only where the study lets them): True if it
        changed. Recorded in the audit log with the sample it took effect at."""
        if not self.view.switch(mode):
            return False
        self._event("view_changed", view=mode, k=self.loop.k)
        if self.phase != Phase.RUNNING:
            self.draw()
        return True

    def draw(self) -> None:
        """Show the run's current sample in the subject's view: after each tick, and at
        every countdown, so the subject sees where the run starts or resumes before it
        moves."""
        self.view.draw(self.track, self.loop.k, self.loop.x)

    async def _countdown(self) -> None:
        n = self.ctx.countdown_s
        try:
            self.draw()
        except Exception as exc:  # a broken view must not stop the run's states
            self._event("viewer_error", error=repr(exc))
        steps_ = max(0, int(round(n)))
        for i in range(steps_, 0, -1):
            self.phase, self.countdown = Phase.COUNTDOWN, i
            self._changed()
            self.ctx.push(self.subject_id, self.public_state())
            await asyncio.sleep(n / steps_ if steps_ else 0)
            if self.pauses:
                return
        self.countdown = 0

    async def _wait_until_clear(self) -> None:
        """Wait for every pause reason to clear, then count down (again if one came back)."""
        while True:
            await self.pauses.wait_clear()
            await self._countdown()
            if not self.pauses:
                return

    async def main(self) -> None:
        """The run's states: wait for every pause reason to clear, count down, then hand the
        run to the tick groups until it pauses or ends; finish it."""
        if self.view.key is not None and self.view.client is None:
            self.pauses.add("viewer", timed=False)   # not yet a pause of the run
        first = self.resumed_at is None   # a taken-over run's first sample follows a pause
        while not self.loop.done:
            await self._wait_until_clear()
            self.phase = Phase.RUNNING
            self._flag_pause = not first
            first = False
            now = time.perf_counter()
            self.input.ticking_from(now)
            self.pauses.resumed(now)
            self._changed()
            self.ctx.push(self.subject_id, self.public_state())
            self._interrupt.clear()
            self.ctx.ticker.add(self)
            try:
                await self._interrupt.wait()   # set by set_pause, or by the last tick
            finally:
                self.ctx.ticker.remove(self)
        self.phase = Phase.FINISHED
        await self.ctx.finish(self, RunStatus.COMPLETE)

    @property
    def ticking(self) -> bool:
        """May a tick group tick this run now (not paused, not ended)?"""
        return not self.pauses and self.ended is None

    def tick(self, deadline: float, group_missed: bool, skipped: int) -> bool:
        """One 25 Hz tick of this run (called by its tick group): read the held input, step
        the loop, hand the row to the writer; False if the run did not tick (it is over, or
        its input fell silent and it paused). Sending and the view come after the whole
        group has ticked (:meth:`publish`), so they never delay another run's tick."""
        if self.loop.done:
            return False
        if self.ctx.may_tick is not None and not self.ctx.may_tick(self.subject_id):
            self.set_pause("lease")   # cut off from the database: another worker may take it
            return False
        now = time.perf_counter()
        if self.input.silent(now):
            self.set_pause("input")
            return False
        late = now - deadline
        lateness = late if late > 0.0 else 0.0
        missed = group_missed or late > self.loop.dt
        if missed:
            self.missed_ticks += 1
        axes, stale = self.input.read(now)
        k, samples = self.loop.k, self.loop.samples
        self.loop.tick(axes, stale=stale, paused=self._flag_pause, lateness=lateness,
                       view=self.view.code)
        self._flag_pause = False
        self.ctx.writer.submit(self.run.id, samples[k: k + 1], copy=False)
        self.ctx.stats.add(lateness, missed, skipped)
        if self.loop.done:
            # This tick filled the last sample: the run leaves its group now, so no catch-up
            # tick of the same group can reach it; its task records the end.
            self.ctx.ticker.remove(self)
            self.phase = Phase.FINISHED
            self._interrupt.set()
        return True

    def publish(self) -> dict | None:
        """After a tick: move this subject's view; every n ticks, return their state. Other
        threads' snapshot follows the samples every :data:`SNAPSHOT_TICKS` (every change
        of phase or pause at once)."""
        self.draw()
        k = self.loop.k
        if k % SNAPSHOT_TICKS == 0 or self.loop.done:
            self._changed()
        if k % self._every == 0:
            return self.public_state()
        return None
