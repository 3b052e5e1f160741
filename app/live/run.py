"""A live run inside the server's event loop: one task for its states (countdown, pause,
finish), its ticks done by the shared tick groups (:mod:`.ticks`).

Each tick reads the subject's held input, runs the same :meth:`ClosedLoop.tick` as headless
runs and hands the row to the sample writer (never waits on the database); after its group
has ticked, it updates that subject's viser scene and returns a state message for their
socket.

A run pauses when the subject's socket or their viewer drops, when no input message has
arrived for the study's ``input_timeout_s`` (a frozen page, a sleeping laptop, a network
stall without FIN or RST), when the database is lost, or when the experimenter pauses it; it
resumes after a countdown once every reason has cleared. Pauses are recorded in the audit
log and as the ``paused`` flag on the first sample after each resume.

Everything here runs on the event loop; nothing else writes a run's state.
"""
from __future__ import annotations

import asyncio
import dataclasses
import math
import time
from typing import Awaitable, Callable

from controllers.human_input import HeldInput
from controllers.loop import ClosedLoop
from controllers.plant import Plant
from controllers.runtime import make_controller
from study.protocol.service import LoadedStudy
from study.protocol.steps import Step, course, n_runs
from study.storage.rows import RunRow, SubjectRow
from study.protocol.runs import Phase, RunOutcome, RunQuality, RunStatus, StepKind

from ..scheduler import TickInfo, TickStats
from .ports import SampleSink, TickScheduler, ViewerRegistry

__all__ = ["LiveRun", "RunContext", "LiveSnapshot", "VIEW_CODES"]

#: The ``view`` column of a sample: what the subject's display showed.
VIEW_CODES = {"top": 0, "chase": 1}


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


class LiveRun:
    """One subject's run: its closed loop, held input, pause reasons and view. It reaches
    the rest of the server only through its :class:`RunContext`."""

    def __init__(self, ctx: RunContext, subject: SubjectRow, run: RunRow, step: Step,
                 study: LoadedStudy):
        self.ctx = ctx
        self.subject_id = subject.id
        self.subject = subject
        self.run = run
        self.step = step
        self.study = study
        cfg = study.config
        self.track = course(step.kind, step.trajectory, cfg, study.params.v)
        # Familiarisation is driven with the plain vehicle controller (free practice).
        self.loop = ClosedLoop(self.track, make_controller(step.controller, study.controllers),
                               Plant.make(study.params))
        self.held = HeldInput()
        self._seq_in = None            # the newest input's sequence number (optional)
        self.ack = None                # the one applied in the last tick
        self.input_timeout = cfg.input_timeout_s
        self.max_stale_fraction = cfg.max_stale_fraction
        self._last_input = -math.inf   # perf_counter of the newest input message
        self._running_since = -math.inf
        self._paused_at: float | None = None
        self.paused_s = 0.0
        self.missed_ticks = 0
        self.dropped_inputs = 0
        self.phase = Phase.WAITING
        self.countdown = 0
        self.pause_reasons: set = set()
        self._resume = asyncio.Event()
        self._resume.set()
        self._interrupt = asyncio.Event()
        self._flag_pause = False
        self._every = max(1, ctx.state_every)
        self.group = None
        self.task: asyncio.Task | None = None
        self.viewer_key: str | None = None
        self.viewer_client = None      # the viser client showing this run (set on the loop)
        self.scene = None
        # Who chooses the view is the study's (cfg.view); every switch is audited and every
        # sample records the view it was driven in.
        self.view_choice = cfg.view == "subject-choice"
        self.view = "chase" if cfg.view == "chase" else "top"
        self.ended: RunStatus | None = None
        self.outcome: RunOutcome | None = None   # set with ``ended`` by the manager
        self.label = step.label(subject.labels)
        self.run_number = step.index
        self.n_runs = n_runs(subject)
        if ctx.viewer is not None:
            # The hub calls these on the event loop (it schedules them from viser's thread).
            self.viewer_key = ctx.viewer.new_key(self._viewer_connected, self._viewer_gone,
                                                 subject_id=subject.id, run_id=run.id)

    def _viewer_connected(self, client) -> None:
        self.viewer_client = client
        self.clear_pause("viewer")

    def _viewer_gone(self) -> None:
        self.viewer_client = None
        self.set_pause("viewer")

    # -- the event loop ---------------------------------------------------------------
    def snapshot(self) -> LiveSnapshot:
        return LiveSnapshot(run_id=self.run.id, phase=self.phase, k=self.loop.k,
                            n_ticks=self.track.n_ticks, dt=self.loop.dt,
                            paused_for=tuple(sorted(self.pause_reasons)),
                            viewer_key=self.viewer_key)

    def _changed(self) -> None:
        """Hand other threads a fresh :class:`LiveSnapshot` (called on every change)."""
        self.ctx.snapshot(self.subject_id, self.snapshot())

    def public_state(self) -> dict:
        return {"type": "state", "phase": self.phase, "countdown": self.countdown,
                "t": round(self.loop.k * self.loop.dt, 2), "duration": self.track.n_ticks *
                self.loop.dt, "run": self.run_number, "n_runs": self.n_runs, "label": self.label,
                "practice": self.step.kind == StepKind.FAMILIARISATION,
                "paused_for": sorted(self.pause_reasons), "ack": self.ack,
                "view": self.view, "view_choice": self.view_choice,
                # What the subject sees in the view: d_m, d_alpha, d_v, d_theta.
                "x": [round(float(v), 4) for v in self.loop.x]}

    def set_pause(self, reason: str) -> None:
        if self.phase in (Phase.FINISHED, Phase.ENDED) or self.loop.done:
            return
        if not self.pause_reasons:
            # Leaves its tick group at once; after the countdown it rejoins at the group's
            # next deadline, so the pause is not counted as missed ticks.
            self._resume.clear()
            if self._paused_at is None:
                self._paused_at = time.perf_counter()
            self.ctx.writer.event("run_paused", subject_id=self.subject_id, run_id=self.run.id,
                                detail={"reason": reason, "k": self.loop.k})
        self.pause_reasons.add(reason)
        self.ctx.ticker.remove(self)    # no tick between now and the resume
        self._interrupt.set()
        self.phase = Phase.PAUSED
        self._changed()
        self.ctx.push(self.subject_id, self.public_state())

    def clear_pause(self, reason: str) -> None:
        if reason not in self.pause_reasons:
            return
        self.pause_reasons.discard(reason)
        self._changed()
        if not self.pause_reasons:
            self.ctx.writer.event("run_resumed", subject_id=self.subject_id, run_id=self.run.id,
                                detail={"reason": reason, "k": self.loop.k})
            self._resume.set()

    def feed(self, axes, seq=None) -> None:
        """A new input message. A ``seq`` not above the last one (a reordered or repeated
        message) is dropped and counted, never applied."""
        if seq is not None and self._seq_in is not None and seq <= self._seq_in:
            self.dropped_inputs += 1
            return
        now = time.perf_counter()
        self.held.set(axes, now)
        self._last_input = now
        self._seq_in = seq
        if "input" in self.pause_reasons:
            self.clear_pause("input")

    def new_connection(self) -> None:
        """The subject's socket was (re)opened: its sequence numbers start afresh."""
        self._seq_in = None

    def quality(self) -> RunQuality:
        """The run's data-quality figures so far (what its row records at its end)."""
        paused = self.paused_s
        if self._paused_at is not None:
            paused += time.perf_counter() - self._paused_at
        return RunQuality(stale_samples=int(self.loop.column("stale").sum()),
                          paused_s=round(paused, 3), missed_ticks=self.missed_ticks,
                          dropped_inputs=self.dropped_inputs)

    def set_view(self, mode: str) -> bool:
        """The subject switched the view (only where the study lets them): True if it
        changed. Recorded in the audit log with the sample it took effect at."""
        if not self.view_choice or mode not in VIEW_CODES or mode == self.view:
            return False
        self.view = mode
        self.ctx.writer.event("view_changed", subject_id=self.subject_id, run_id=self.run.id,
                            detail={"view": mode, "k": self.loop.k})
        if self.phase != Phase.RUNNING:
            self.draw()
        return True

    def draw(self) -> None:
        """Show the run's current sample in the subject's view (building the scene for a
        new viewer client): after each tick, and at every countdown, so the subject sees
        where the run starts or resumes before it moves."""
        client = self.viewer_client
        if client is None:
            return
        if self.scene is None or self.scene.client is not client:
            from ..scene import SceneView
            self.scene = SceneView(client, self.track, view=self.view)
        self.scene.view = self.view
        self.scene.update(self.loop.k, self.loop.x)

    async def _countdown(self) -> None:
        n = self.ctx.countdown_s
        try:
            self.draw()
        except Exception as exc:  # a broken view must not stop the run's states
            self.ctx.writer.event("viewer_error", subject_id=self.subject_id,
                                run_id=self.run.id, detail={"error": repr(exc)})
        steps_ = max(0, int(round(n)))
        for i in range(steps_, 0, -1):
            self.phase, self.countdown = Phase.COUNTDOWN, i
            self._changed()
            self.ctx.push(self.subject_id, self.public_state())
            await asyncio.sleep(n / steps_ if steps_ else 0)
            if self.pause_reasons:
                return
        self.countdown = 0

    async def _wait_until_clear(self) -> None:
        """Wait for every pause reason to clear, then count down (again if one came back)."""
        while True:
            await self._resume.wait()
            await self._countdown()
            if not self.pause_reasons:
                return

    async def main(self) -> None:
        """The run's states: wait for every pause reason to clear, count down, then hand the
        run to the tick groups until it pauses or ends; finish it."""
        if self.viewer_key is not None and self.viewer_client is None:
            self.pause_reasons.add("viewer")
            self._resume.clear()
        first = True
        while not self.loop.done:
            await self._wait_until_clear()
            self.phase = Phase.RUNNING
            self._flag_pause = not first
            first = False
            now = time.perf_counter()
            self._running_since = now   # the page has input_timeout_s from now to send
            if self._paused_at is not None:
                self.paused_s += now - self._paused_at
                self._paused_at = None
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

    def tick(self, deadline: float, group_missed: bool, skipped: int) -> bool:
        """One 25 Hz tick of this run (called by its tick group): read the held input, step
        the loop, hand the row to the writer; False if the run did not tick (it is over, or
        its input fell silent and it paused). Sending and the view come after the whole
        group has ticked (:meth:`publish`), so they never delay another run's tick."""
        if self.loop.done:
            return False
        now = time.perf_counter()
        if now - max(self._last_input, self._running_since) > self.input_timeout:
            self.set_pause("input")
            return False
        late = now - deadline
        info = TickInfo(self.loop.k, deadline, max(late, 0.0),
                        group_missed or late > self.loop.dt, skipped)
        if info.missed:
            self.missed_ticks += 1
        axes, stale = self.held.read(now)
        self.ack = self._seq_in
        k, samples = self.loop.k, self.loop.samples
        self.loop.tick(axes, stale=stale, paused=self._flag_pause, lateness=info.lateness,
                       view=VIEW_CODES[self.view])
        self._flag_pause = False
        self.ctx.writer.submit(self.run.id, samples[k: k + 1], copy=False)
        self.ctx.stats.record(info)
        if self.loop.done:
            # This tick filled the last sample: the run leaves its group now, so no catch-up
            # tick of the same group can reach it; its task records the end.
            self.ctx.ticker.remove(self)
            self.phase = Phase.FINISHED
            self._interrupt.set()
        return True

    def publish(self) -> dict | None:
        """After a tick: move this subject's view; every n ticks, return their state."""
        self.draw()
        if self.loop.k % self._every == 0:
            self._changed()
            return self.public_state()
        return None
