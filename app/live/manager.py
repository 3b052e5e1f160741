"""All live runs of the server process: who runs, which socket each subject has open, and
the end of every run.

The end of a run has one owner: the tick that fills the last sample takes the run out of
its tick group at once (nothing ticks a finished run), and :meth:`SessionManager.finish`
records it. A run that has all its samples is recorded ``complete`` whatever asked to end
it (an abort, a crash report or the shutdown racing the last tick), or ``invalid`` when more
than ``max_stale_fraction`` of its samples had stale input; every run row records its
stale samples, time paused, missed ticks and dropped (out-of-order) input messages.
"""
from __future__ import annotations

import asyncio
import logging
import threading

from study import storage as st
from study.protocol.service import LoadedStudy
from study.protocol.steps import Step
from study.storage.rows import RunRow, SubjectRow
from study.protocol.runs import Phase, RunOutcome, RunStatus, end_run, judge_end

from ..scheduler import GcWatch, TickStats
from .channel import SubjectChannel
from .run import LiveRun, LiveSnapshot, RunContext
from .ticks import TickGroups

__all__ = ["SessionManager", "NoActiveRun", "RUN_NOTICES", "REPEAT_NOTICE"]

log = logging.getLogger("lisc.live")


#: What the subject's page says when a drive ends early (neutral: no condition, no blame).
RUN_NOTICES = {
    "aborted": "The experimenter stopped this drive. It will be repeated.",
    "restarted": "The experimenter stopped this drive. It will be repeated.",
    "interrupted": "This drive was interrupted. It will be repeated.",
    "invalid": "The page's input had too many gaps during this drive. It will be repeated.",
}
#: ... and when the experimenter asks for a drive that had ended to be driven again.
REPEAT_NOTICE = "The experimenter asked to repeat the last drive."


class NoActiveRun(LookupError):
    """The subject has no live run (the web app answers 409)."""


class SessionManager:
    """All live runs of this server process, by subject id."""

    def __init__(self, store, writer, settings, viewer=None, cluster=None):
        self.store = store
        self.writer = writer
        self.viewer = viewer
        self.runs: dict[int, LiveRun] = {}
        self.channels: dict[int, SubjectChannel] = {}
        self.loop: asyncio.AbstractEventLoop | None = None
        self.stats = TickStats()
        self.gc = GcWatch()
        self.ticker = TickGroups(self.channels.get, self.run_failed)
        self.rejected_messages = 0         # subject messages refused (bad type or shape)
        # What every live run may reach (and nothing else of the manager).
        self.context = RunContext(writer=writer, ticker=self.ticker, push=self.push,
                                  stats=self.stats, viewer=viewer, finish=self.finish,
                                  countdown_s=settings.countdown_s,
                                  state_every=settings.state_every,
                                  snapshot=self._snapshot,
                                  may_tick=cluster.may_drive if cluster is not None else None)
        # This worker among others (``lisc serve --worker``), or None for a lone server.
        self.cluster = cluster
        # What routes running in worker threads may read (the loop replaces, never edits,
        # them): a frozen snapshot of each live run, and who has a socket open.
        self.snapshots: dict[int, LiveSnapshot] = {}
        self.connected: frozenset[int] = frozenset()
        self.db_lost: str | None = None   # set when the database file is lost
        # subject -> their newest run, kept after it ends for the dashboard plot. Its samples
        # are the loop's own preallocated array: no per-tick copies, nothing for the GC.
        self.last: dict[int, LiveRun] = {}

    def _snapshot(self, subject_id: int, snap: LiveSnapshot) -> None:
        lr = self.runs.get(subject_id)
        if lr is not None and lr.run.id == snap.run_id and not lr.ended:
            self.snapshots[subject_id] = snap

    def _channels_changed(self) -> None:
        self.connected = frozenset(self.channels)

    def live_run(self, subject_id: int) -> LiveRun:
        """The subject's live run (on the loop only); :class:`NoActiveRun` if none."""
        lr = self.runs.get(subject_id)
        if lr is None:
            raise NoActiveRun(subject_id)
        return lr

    def bind(self, loop) -> None:
        self.loop = loop

    def call_soon(self, fn, *args) -> None:
        """Run ``fn`` on the event loop (safe from other threads: the writer's)."""
        if self.loop is not None:
            self.loop.call_soon_threadsafe(fn, *args)

    def push(self, subject_id: int, msg: dict) -> None:
        ch = self.channels.get(subject_id)
        if ch is not None:
            ch.send(msg)

    def recent(self, subject_id: int, n: int):
        """The last ``n`` sample rows of the subject's newest run (an (m, ncols) view), or
        None before their first run."""
        lr = self.last.get(subject_id)
        if lr is None:
            return None
        k = lr.loop.k
        return lr.loop.samples[max(0, k - n): k]

    def start(self, subject: SubjectRow, run: RunRow, step: Step, study: LoadedStudy,
              loop=None) -> LiveRun:
        """Start the subject's run (``loop``: one taken over from a worker that died,
        driven again through its samples by :func:`.run.resumed_loop`)."""
        old = self.runs.get(subject.id)
        if old is not None and old.task is not None and not old.task.done():
            old.task.cancel()
            self._release(old)
        lr = LiveRun(self.context, subject, run, step, study, loop=loop)
        prev = self.last.get(subject.id)
        if prev is not None and lr.view.switch(prev.view.mode):
            # the subject's own choice of view holds for their session, not only the drive
            # (audited like a switch, at the run's first sample)
            self.writer.event("view_changed", subject_id=subject.id, run_id=run.id,
                              detail={"view": lr.view.mode, "k": 0, "kept": True})
        self.runs[subject.id] = lr
        self.last[subject.id] = lr
        self.snapshots[subject.id] = lr.snapshot()
        if subject.id not in self.channels:
            lr.set_pause("socket")
        if self.db_lost:
            lr.set_pause("database")
        lr.task = asyncio.get_running_loop().create_task(lr.main())
        lr.task.add_done_callback(self._task_done)
        return lr

    def _task_done(self, task: asyncio.Task) -> None:
        """A run's task that ends with an exception is reported and its run interrupted."""
        if task.cancelled() or task.exception() is None:
            return
        lr = next((r for r in self.runs.values() if r.task is task), None)
        self.run_failed(lr, task.exception())

    def run_failed(self, lr: LiveRun | None, exc: BaseException) -> None:
        """A run that raised: report it, log it, and end the run as interrupted."""
        log.error("live run failed", exc_info=exc)
        if lr is None or lr.ended:
            return
        self.writer.event("run_crashed", subject_id=lr.subject_id, run_id=lr.run.id,
                          detail={"error": repr(exc)})
        if lr.task is not None and not lr.task.done():
            lr.task.cancel()
        asyncio.get_running_loop().create_task(
            self.finish(lr, "interrupted", f"internal error: {exc!r}"))

    def _release(self, lr: LiveRun) -> None:
        if self.viewer is not None and lr.view.key:
            self.viewer.drop_key(lr.view.key)

    async def _in_thread(self, fn, timeout: float | None):
        """``fn()`` off the loop. With a timeout, in a daemon thread: a shutdown must not
        wait at interpreter exit for a thread stuck on a locked database."""
        if timeout is None:
            return await asyncio.to_thread(fn)
        loop = asyncio.get_running_loop()
        fut = loop.create_future()

        def done(res, exc):
            if not fut.done():
                fut.set_exception(exc) if exc is not None else fut.set_result(res)

        def work():
            try:
                res, exc = fn(), None
            except BaseException as e:  # handed to the awaiting task
                res, exc = None, e
            try:
                loop.call_soon_threadsafe(done, res, exc)
            except RuntimeError:        # the loop is gone: nobody waits any more
                pass
        threading.Thread(target=work, name="lisc-finish", daemon=True).start()
        return await asyncio.wait_for(fut, max(0.0, timeout))

    async def finish(self, lr: LiveRun, status: str, reason: str | None = None, *,
                     deadline: float | None = None) -> RunOutcome | None:
        """End a run: flush its samples, then record its end (both off the loop); its
        :class:`RunOutcome` (None if it had ended already).

        The status is :func:`study.protocol.runs.judge_end`'s (a run with all its samples is
        complete whatever asked to end it, a trial run with too much stale input invalid)
        and :func:`study.protocol.runs.end_run` records it. With a ``deadline`` (the shutdown's, on
        the loop's clock) each step waits only until then; a run whose end could not be
        recorded in time stays 'running' with its samples, and the next start marks it
        interrupted.
        """
        if lr.ended:
            return None
        n = lr.loop.k
        outcome = judge_end(lr.run.id, status, step_kind=lr.step.kind,
                            samples_done=lr.loop.done, n_samples=n,
                            rmse=lr.loop.rmse() if n else None, quality=lr.quality(),
                            max_stale_fraction=lr.max_stale_fraction, reason=reason)
        lr.ended, lr.outcome = outcome.status, outcome
        self.ticker.remove(lr)
        lr.phase = Phase.FINISHED if outcome.status == RunStatus.COMPLETE else Phase.ENDED
        loop = asyncio.get_running_loop()

        def left():
            return None if deadline is None else deadline - loop.time()
        try:
            flushed = await self._in_thread(
                lambda: self.writer.flush(10.0 if deadline is None else max(0.0, left())),
                None if deadline is None else left())
        except asyncio.TimeoutError:
            flushed = False
        # A restart is recorded by the protocol's restart, with this outcome, in the one
        # transaction that also logs the restart; the route must not wait here for a locked
        # database (it answers 503 instead).
        record = None if outcome.status == RunStatus.RESTARTED else \
            (lambda: end_run(lr.study.protocol, outcome))
        if deadline is not None:
            # Shutting down: one bounded attempt, and only once the samples are in (the
            # run's status and its samples must agree; the startup recovery counts them).
            if record is not None and flushed:
                try:
                    await self._in_thread(record, left())
                except (asyncio.TimeoutError, *st.DRIVER_ERRORS) as exc:
                    log.warning("run %s left 'running' for the next start to mark "
                                "interrupted (%r)", lr.run.id, exc)
            return outcome
        # The database may be locked, read-only or full: keep the run (and the subject's
        # place) until its end is recorded; the dashboard shows the writer's error meanwhile.
        while record is not None:
            try:
                await asyncio.to_thread(record)
                break
            except st.DRIVER_ERRORS:
                self.push(lr.subject_id, {"type": "error", "message":
                                          "Saving the run; please wait a moment."})
                await asyncio.sleep(2.0)
        self._release(lr)
        if self.runs.get(lr.subject_id) is lr:
            self.runs.pop(lr.subject_id, None)
            self.snapshots.pop(lr.subject_id, None)
        self.release_lease(lr.subject_id)
        msg = {"type": "step_changed"}
        if outcome.status in RUN_NOTICES:   # the page says what happened, neutrally
            msg["notice"] = RUN_NOTICES[outcome.status]
        self.push(lr.subject_id, msg)
        return outcome

    async def stop_run(self, subject_id: int, status: str,
                       reason: str | None) -> RunOutcome | None:
        """End the subject's live run as ``status`` (or complete, if it had all its samples
        already); its outcome (None: no live run)."""
        lr = self.runs.get(subject_id)
        if lr is None:
            return None
        if lr.task is not None:
            lr.task.cancel()
        await self.finish(lr, status, reason)
        return lr.outcome     # this end, or the one it had already (its last tick's)

    def database_lost(self, message: str) -> None:
        """The writer found the database file removed or replaced (it saved everything to a
        rescue file): every run pauses and no new run starts until the server restarts."""
        self.db_lost = message
        for lr in list(self.runs.values()):
            lr.set_pause("database")

    async def attach(self, subject_id: int, channel: SubjectChannel) -> bool:
        """Register the subject's socket; False if another one is open and alive (a second
        tab). A socket that does not answer a probe within :attr:`PROBE_S` is dead (its
        network path died silently: the server would notice only ~40 s later) and the new
        connection takes its place at once (issue 22 §2)."""
        old = self.channels.get(subject_id)
        if old is not None:
            if await old.alive(self.PROBE_S):
                return False
            if self.channels.get(subject_id) is old:
                del self.channels[subject_id]
                self._channels_changed()
            old.replaced = True
            asyncio.get_running_loop().create_task(_close_quietly(old))
            self.writer.event("socket_replaced", subject_id=subject_id,
                              detail={"silent_s": round(asyncio.get_running_loop().time()
                                                        - old.last_rx, 3)})
        if subject_id in self.channels:   # another connection won the race meanwhile
            return False
        self.channels[subject_id] = channel
        self._channels_changed()
        lr = self.runs.get(subject_id)
        if lr is not None:
            lr.new_connection()
            lr.clear_pause("socket")
        return True

    #: seconds a connected page has to answer before a newer connection replaces it
    PROBE_S = 1.0

    def detach(self, subject_id: int, channel: SubjectChannel) -> None:
        if self.channels.get(subject_id) is channel:
            del self.channels[subject_id]
            self._channels_changed()
            lr = self.runs.get(subject_id)
            if lr is not None:
                lr.set_pause("socket")
            self.release_lease(subject_id)

    # -- a worker among several (``self.cluster``) ----------------------------------------
    def release_lease(self, subject_id: int) -> None:
        """Give the subject's lease back once they have neither a socket nor a live run
        here (their next connection may go to any worker)."""
        if self.cluster is None or subject_id in self.channels or subject_id in self.runs:
            return
        if self.cluster.holds(subject_id):
            task = asyncio.get_running_loop().create_task(
                asyncio.to_thread(self.cluster.release, subject_id))
            task.add_done_callback(_log_failure)

    def live_states(self) -> dict:
        """What the other workers' dashboards show of this one's subjects (read by the
        cluster's thread: frozen snapshots and the set of open sockets only)."""
        snaps, connected = self.snapshots, self.connected
        out = {}
        for sid in set(snaps) | set(connected):
            snap = snaps.get(sid)
            out[sid] = {"connected": sid in connected} if snap is None else {
                "connected": sid in connected, "run_id": snap.run_id, "phase": str(snap.phase),
                "k": snap.k, "n_ticks": snap.n_ticks, "dt": snap.dt,
                "paused_for": list(snap.paused_for), "viewer_key": snap.viewer_key}
        return out

    def lease_lost(self, subject_id: int) -> None:
        """Another worker took the subject over (this one was cut off for longer than the
        lease): its run here stops without an end recorded (the new owner records it), and
        its socket, if still open, is closed as replaced."""
        lr = self.runs.pop(subject_id, None)
        self.snapshots.pop(subject_id, None)
        if lr is not None and not lr.ended:
            lr.ended = RunStatus.INTERRUPTED
            self.ticker.remove(lr)
            if lr.task is not None:
                lr.task.cancel()
            self._release(lr)
            log.warning("run %s of subject %s went to another worker", lr.run.id, subject_id)
        ch = self.channels.pop(subject_id, None)
        if ch is not None:
            self._channels_changed()
            ch.replaced = True
            asyncio.get_running_loop().create_task(_close_quietly(ch))

    def leases_renewed(self, subject_ids) -> None:
        for sid in subject_ids:
            lr = self.runs.get(sid)
            if lr is not None and "lease" in lr.pauses:
                lr.clear_pause("lease")

    async def shutdown(self, timeout: float = 1.0) -> None:
        """End every live run as interrupted (complete if it has all its samples), within
        ``timeout`` s whatever the database does. A worker among several hands its runs
        over instead: their samples are flushed, their ends left unrecorded and the leases
        given back, so each subject's page reconnects to another worker, which resumes the
        run where its samples end."""
        self.ticker.cancel()
        deadline = asyncio.get_running_loop().time() + timeout
        runs = list(self.runs.values())
        for lr in runs:
            if lr.task is not None:
                lr.task.cancel()
        if self.cluster is not None:
            unfinished = [lr for lr in runs if not lr.loop.done]
            for lr in unfinished:
                lr.ended = RunStatus.INTERRUPTED   # nothing here records it
                self.runs.pop(lr.subject_id, None)
            try:
                await self._in_thread(lambda: self.writer.flush(max(0.0, timeout - 0.1)),
                                      timeout)
            except asyncio.TimeoutError:
                pass
            runs = [lr for lr in runs if lr.loop.done]
        await asyncio.gather(*(self.finish(lr, "interrupted", "server shut down during the run",
                                           deadline=deadline) for lr in runs),
                             return_exceptions=True)
        self.gc.close()


def _log_failure(task: asyncio.Task) -> None:
    if not task.cancelled() and task.exception() is not None:
        log.warning("lease not given back (it expires by itself): %r", task.exception())


async def _close_quietly(ch: SubjectChannel) -> None:
    """Close a replaced socket (4000: the page says its session went on elsewhere and does
    not reconnect); a dead path may make the close itself hang or fail."""
    try:
        await asyncio.wait_for(ch.ws.close(code=4000, reason="replaced by a newer "
                                                             "connection"), 2.0)
    except Exception:
        pass
