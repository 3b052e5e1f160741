"""Live runs inside the server's event loop: one task per run for its states (countdown,
pause, finish) and a few shared 25 Hz tick groups (:class:`TickGroups`) for its ticks.

Each tick reads the subject's held input, runs the same :meth:`ClosedLoop.tick` as headless
runs and hands the row to the sample writer (never waits on the database); after its group
has ticked, it updates that subject's viser scene and queues a state message for their
socket (a slow socket drops old state messages instead of slowing the loop).

A run pauses when the subject's socket or their viewer drops, when no input message has
arrived for the study's ``input_timeout_s`` (a frozen page, a sleeping laptop, a network
stall without FIN or RST), when the database is lost, or when the experimenter pauses it; it
resumes after a countdown once every reason has cleared. Pauses are recorded in the audit
log and as the ``paused`` flag on the first sample after each resume.

The end of a run has one owner: the tick that fills the last sample takes the run out of
its tick group at once (nothing ticks a finished run), and :meth:`SessionManager.finish`
records it. A run that has all its samples is recorded ``complete`` whatever asked to end
it (an abort, a crash report or the shutdown racing the last tick), or ``invalid`` when more
than ``max_stale_fraction`` of its samples had stale input; every run row records its
stale samples, time paused, missed ticks and dropped (out-of-order) input messages.
"""
from __future__ import annotations

import asyncio
import math
import sqlite3
import threading
import time

import orjson

from controllers.human_input import HeldInput
from controllers.loop import ClosedLoop
from controllers.plant import Plant
from controllers.runtime import make_controller
from study import store as st
from study.protocol import course, steps

from .scheduler import FixedRateScheduler, GcWatch, TickInfo, TickStats

__all__ = ["SessionManager", "LiveRun", "SubjectChannel", "TickGroups", "VIEW_CODES"]

#: The ``view`` column of a sample: what the subject's display showed.
VIEW_CODES = {"top": 0, "chase": 1}


class SubjectChannel:
    """The one open socket of a subject; outgoing messages go through a small queue."""

    def __init__(self, websocket, maxsize: int = 8):
        self.ws = websocket
        self.queue: asyncio.Queue = asyncio.Queue(maxsize=maxsize)
        self.task: asyncio.Task | None = None
        self.dropped = 0

    def send(self, msg: dict) -> None:
        if self.queue.full():
            try:
                self.queue.get_nowait()  # drop the oldest: only the newest state matters
                self.dropped += 1
            except asyncio.QueueEmpty:
                pass
        self.queue.put_nowait(msg)

    async def send_now(self, msg: dict) -> None:
        """Send at once from the caller's task (the tick groups): no queue, no task wake.
        Falls back to the queue while earlier messages are still queued, to keep order. A
        closed socket is not an error here; its reader sees the disconnect."""
        if not self.queue.empty():
            self.send(msg)
            return
        try:
            await self.ws.send_text(orjson.dumps(msg).decode())
        except Exception:
            pass

    async def pump(self) -> None:
        while True:
            msg = await self.queue.get()
            await self.ws.send_text(orjson.dumps(msg).decode())


class LiveRun:
    def __init__(self, manager: "SessionManager", subject: dict, run: dict, step, study):
        self.m = manager
        self.subject_id = subject.id
        self.subject = subject
        self.run = run
        self.step = step
        self.study = study
        cfg = study.config
        self.track = course(step.kind, step.trajectory, cfg, study.params.v)
        # Familiarisation is driven with the plain vehicle controller (free practice).
        self.loop = ClosedLoop(self.track, make_controller(step.condition or "NC",
                                                           study.controllers),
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
        self.phase = "waiting"
        self.countdown = 0
        self.pause_reasons: set = set()
        self._resume = asyncio.Event()
        self._resume.set()
        self._interrupt = asyncio.Event()
        self._flag_pause = False
        self._every = max(1, manager.settings.state_every)
        self.group = None
        self.task: asyncio.Task | None = None
        self.viewer_key: str | None = None
        self.viewer_client = None      # set by the viser thread; the loop builds the scene
        self.scene = None
        # Who chooses the view is the study's (cfg.view); every switch is audited and every
        # sample records the view it was driven in.
        self.view_choice = cfg.view == "subject-choice"
        self.view = "chase" if cfg.view == "chase" else "top"
        self.ended = None              # 'complete', 'aborted', 'restarted', 'interrupted'
        self.label = subject.labels.get(step.condition, "Practice") \
            if step.condition else "Practice"
        sp = steps(subject)
        self.run_number = step.index
        self.n_runs = sum(1 for s in sp if s.kind == "run")
        if manager.viewer is not None:
            self.viewer_key = manager.viewer.new_key(self._viewer_connected,
                                                     self._viewer_gone)

    # -- called from other threads: only set flags ------------------------------------
    def _viewer_connected(self, client) -> None:
        self.viewer_client = client
        self.m.call_soon(self.clear_pause, "viewer")

    def _viewer_gone(self) -> None:
        self.viewer_client = None
        self.m.call_soon(self.set_pause, "viewer")

    # -- the event loop ---------------------------------------------------------------
    def public_state(self) -> dict:
        return {"type": "state", "phase": self.phase, "countdown": self.countdown,
                "t": round(self.loop.k * self.loop.dt, 2), "duration": self.track.n_ticks *
                self.loop.dt, "run": self.run_number, "n_runs": self.n_runs, "label": self.label,
                "practice": self.step.kind == "familiarisation",
                "paused_for": sorted(self.pause_reasons), "ack": self.ack,
                "view": self.view, "view_choice": self.view_choice,
                # What the subject sees in the view: d_m, d_alpha, d_v, d_theta.
                "x": [round(float(v), 4) for v in self.loop.x]}

    def set_pause(self, reason: str) -> None:
        if self.phase in ("finished", "ended") or self.loop.done:
            return
        if not self.pause_reasons:
            # Leaves its tick group at once; after the countdown it rejoins at the group's
            # next deadline, so the pause is not counted as missed ticks.
            self._resume.clear()
            if self._paused_at is None:
                self._paused_at = time.perf_counter()
            self.m.writer.event("run_paused", subject_id=self.subject_id, run_id=self.run.id,
                                detail={"reason": reason, "k": self.loop.k})
        self.pause_reasons.add(reason)
        self.m.ticker.remove(self)    # no tick between now and the resume
        self._interrupt.set()
        self.phase = "paused"
        self.m.push(self.subject_id, self.public_state())

    def clear_pause(self, reason: str) -> None:
        if reason not in self.pause_reasons:
            return
        self.pause_reasons.discard(reason)
        if not self.pause_reasons:
            self.m.writer.event("run_resumed", subject_id=self.subject_id, run_id=self.run.id,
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

    def quality(self) -> dict:
        """The run's data-quality figures (the run row's :data:`study.store.RUN_QUALITY`)."""
        paused = self.paused_s
        if self._paused_at is not None:
            paused += time.perf_counter() - self._paused_at
        return {"stale_samples": int(self.loop.column("stale").sum()),
                "paused_s": round(paused, 3), "missed_ticks": self.missed_ticks,
                "dropped_inputs": self.dropped_inputs}

    def set_view(self, mode: str) -> bool:
        """The subject switched the view (only where the study lets them): True if it
        changed. Recorded in the audit log with the sample it took effect at."""
        if not self.view_choice or mode not in VIEW_CODES or mode == self.view:
            return False
        self.view = mode
        self.m.writer.event("view_changed", subject_id=self.subject_id, run_id=self.run.id,
                            detail={"view": mode, "k": self.loop.k})
        if self.phase != "running":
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
            from .scene import SceneView
            self.scene = SceneView(client, self.track, view=self.view)
        self.scene.view = self.view
        self.scene.update(self.loop.k, self.loop.x)

    async def _countdown(self) -> None:
        n = self.m.settings.countdown_s
        try:
            self.draw()
        except Exception as exc:  # a broken view must not stop the run's states
            self.m.writer.event("viewer_error", subject_id=self.subject_id,
                                run_id=self.run.id, detail={"error": repr(exc)})
        steps_ = max(0, int(round(n)))
        for i in range(steps_, 0, -1):
            self.phase, self.countdown = "countdown", i
            self.m.push(self.subject_id, self.public_state())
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
        run to the manager's tick groups until it pauses or ends; finish it."""
        if self.viewer_key is not None and self.viewer_client is None:
            self.pause_reasons.add("viewer")
            self._resume.clear()
        first = True
        while not self.loop.done:
            await self._wait_until_clear()
            self.phase = "running"
            self._flag_pause = not first
            first = False
            now = time.perf_counter()
            self._running_since = now   # the page has input_timeout_s from now to send
            if self._paused_at is not None:
                self.paused_s += now - self._paused_at
                self._paused_at = None
            self.m.push(self.subject_id, self.public_state())
            self._interrupt.clear()
            self.m.ticker.add(self)
            try:
                await self._interrupt.wait()   # set by set_pause, or by the last tick
            finally:
                self.m.ticker.remove(self)
        self.phase = "finished"
        await self.m.finish(self, "complete")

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
        self.m.writer.submit(self.run.id, samples[k: k + 1], copy=False)
        self.m.stats.record(info)
        if self.loop.done:
            # This tick filled the last sample: the run leaves its group now, so no catch-up
            # tick of the same group can reach it; its task records the end.
            self.m.ticker.remove(self)
            self.phase = "finished"
            self._interrupt.set()
        return True

    def publish(self) -> dict | None:
        """After a tick: move this subject's view; every n ticks, return their state."""
        self.draw()
        if self.loop.k % self._every == 0:
            return self.public_state()
        return None


class TickGroups:
    """Every running run of the process, ticked by a few shared 25 Hz tasks.

    One task per run waking 25 times a second costs a timer, a future and a coroutine
    resume per tick; with hundreds of subjects that overhead, not the 10 µs loop step,
    filled the event loop. Runs are spread over ``n_groups`` phase groups whose deadlines
    are ``dt / n_groups`` apart; a group ticks all its runs back to back at its deadline
    (each run's lateness is measured at its own step) and only then publishes their views
    and states. Each group keeps the scheduler's policy: catch up ≤ 3 periods, then
    re-anchor and count the skipped ticks.
    """

    def __init__(self, manager: "SessionManager", dt: float = 0.04, n_groups: int = 8):
        self.m = manager
        self.dt = float(dt)
        self.n = int(n_groups)
        self.members: list[dict] = [{} for _ in range(self.n)]
        self.tasks: list = [None] * self.n
        self._wake = [None] * self.n
        self._t0 = time.perf_counter()

    def add(self, lr: LiveRun) -> None:
        g = min(range(self.n), key=lambda i: len(self.members[i]))
        self.members[g][id(lr)] = lr
        lr.group = g
        if self.tasks[g] is None or self.tasks[g].done():
            self._wake[g] = asyncio.Event()
            self.tasks[g] = asyncio.get_running_loop().create_task(self._run(g))
        self._wake[g].set()

    def remove(self, lr: LiveRun) -> None:
        g = lr.group
        if g is not None:
            self.members[g].pop(id(lr), None)
            lr.group = None

    def _anchor(self, g: int) -> float:
        """The next deadline of group g on its fixed phase."""
        phase = self._t0 + g * self.dt / self.n
        now = time.perf_counter()
        return phase + math.ceil((now - phase) / self.dt) * self.dt

    async def _run(self, g: int) -> None:
        members, wake = self.members[g], self._wake[g]
        sched = FixedRateScheduler(self.dt)
        sched.start(self._anchor(g))
        while True:
            if not members:
                wake.clear()
                await wake.wait()
                sched.start(self._anchor(g))
            info = await sched.wait_async()
            ticked = []
            for lr in list(members.values()):
                if lr.pause_reasons or lr.ended or lr.group != g:
                    continue
                try:
                    if lr.tick(info.deadline, info.missed, info.skipped):
                        ticked.append(lr)
                except Exception as exc:  # one run's failure must not stop the others
                    self.remove(lr)
                    self.m.run_failed(lr, exc)
            out = []
            for lr in ticked:
                try:
                    msg = lr.publish()
                except Exception as exc:
                    self.remove(lr)
                    self.m.run_failed(lr, exc)
                    continue
                if msg is not None:
                    out.append((lr.subject_id, msg))
            channels = self.m.channels
            for sid, msg in out:
                ch = channels.get(sid)
                if ch is not None:
                    await ch.send_now(msg)

    def cancel(self) -> None:
        for t in self.tasks:
            if t is not None:
                t.cancel()


class SessionManager:
    """All live runs of this server process, by subject id."""

    def __init__(self, store, writer, settings, viewer=None):
        self.store = store
        self.writer = writer
        self.settings = settings
        self.viewer = viewer
        self.runs: dict[int, LiveRun] = {}
        self.channels: dict[int, SubjectChannel] = {}
        self.loop: asyncio.AbstractEventLoop | None = None
        self.stats = TickStats()
        self.gc = GcWatch()
        self.ticker = TickGroups(self)
        self.db_lost: str | None = None   # set when the database file is lost
        # subject -> their newest run, kept after it ends for the dashboard plot. Its samples
        # are the loop's own preallocated array: no per-tick copies, nothing for the GC.
        self.last: dict[int, LiveRun] = {}

    def bind(self, loop) -> None:
        self.loop = loop

    def call_soon(self, fn, *args) -> None:
        """Run ``fn`` on the event loop (safe from viser's threads)."""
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

    def start(self, subject: dict, run: dict, step, study) -> LiveRun:
        old = self.runs.get(subject.id)
        if old is not None and old.task is not None and not old.task.done():
            old.task.cancel()
            self._release(old)
        lr = LiveRun(self, subject, run, step, study)
        self.runs[subject.id] = lr
        self.last[subject.id] = lr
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
        import traceback
        traceback.print_exception(exc)
        if lr is None or lr.ended:
            return
        self.writer.event("run_crashed", subject_id=lr.subject_id, run_id=lr.run.id,
                          detail={"error": repr(exc)})
        if lr.task is not None and not lr.task.done():
            lr.task.cancel()
        asyncio.get_running_loop().create_task(
            self.finish(lr, "interrupted", f"internal error: {exc!r}"))

    def _release(self, lr: LiveRun) -> None:
        if self.viewer is not None and lr.viewer_key:
            self.viewer.drop_key(lr.viewer_key)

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
                     deadline: float | None = None) -> None:
        """End a run: flush its samples, then record its end (both off the loop).

        A run with all its samples is ``complete`` whatever asked to end it, or ``invalid``
        (a trial run with too much stale input). With a ``deadline`` (the shutdown's, on the
        loop's clock) each step waits only until then; a run whose end could not be recorded
        in time stays 'running' with its samples, and the next start marks it interrupted.
        """
        if lr.ended:
            return
        if lr.loop.done and status in ("interrupted", "aborted", "restarted"):
            status, reason = "complete", None
        quality = lr.quality()
        n = lr.loop.k
        if status == "complete" and lr.step.kind == "run" and n and \
                quality["stale_samples"] > lr.max_stale_fraction * n:
            status = "invalid"
            reason = (f"stale input in {quality['stale_samples']} of {n} samples "
                      f"({quality['stale_samples'] / n:.1%}, limit "
                      f"{lr.max_stale_fraction:.1%}): the run is repeated")
        lr.ended = status
        self.ticker.remove(lr)
        lr.phase = "ended" if status != "complete" else "finished"
        loop = asyncio.get_running_loop()

        def left():
            return None if deadline is None else deadline - loop.time()
        try:
            flushed = await self._in_thread(
                lambda: self.writer.flush(10.0 if deadline is None else max(0.0, left())),
                None if deadline is None else left())
        except asyncio.TimeoutError:
            flushed = False
        if status == "complete":
            def record():
                lr.study.protocol.complete_run(lr.run.id, rmse=lr.loop.rmse(),
                                               n_samples=n, quality=quality)
        elif status in ("aborted", "interrupted", "invalid"):
            rmse = lr.loop.rmse() if status == "invalid" else None

            def record():
                st.finish_run(store=self.store, run_id=lr.run.id, status=status, rmse=rmse,
                              n_samples=n, reason=reason, quality=quality)
        else:
            record = None
        if deadline is not None:
            # Shutting down: one bounded attempt, and only once the samples are in (the
            # run's status and its samples must agree; the startup recovery counts them).
            if record is not None and flushed:
                try:
                    await self._in_thread(record, left())
                except (asyncio.TimeoutError, sqlite3.Error) as exc:
                    print(f"lisc: run {lr.run.id} left 'running' for the next start to "
                          f"mark interrupted ({exc!r})", flush=True)
            return
        # The database may be locked, read-only or full: keep the run (and the subject's
        # place) until its end is recorded; the dashboard shows the writer's error meanwhile.
        while record is not None:
            try:
                await asyncio.to_thread(record)
                break
            except sqlite3.Error:
                self.push(lr.subject_id, {"type": "error", "message":
                                          "Saving the run; please wait a moment."})
                await asyncio.sleep(2.0)
        self._release(lr)
        if self.runs.get(lr.subject_id) is lr:
            self.runs.pop(lr.subject_id, None)
        self.push(lr.subject_id, {"type": "step_changed"})

    async def stop_run(self, subject_id: int, status: str, reason: str | None) -> bool:
        lr = self.runs.get(subject_id)
        if lr is None:
            return False
        if lr.task is not None:
            lr.task.cancel()
        await self.finish(lr, status, reason)
        return True

    def database_lost(self, message: str) -> None:
        """The writer found the database file removed or replaced (it saved everything to a
        rescue file): every run pauses and no new run starts until the server restarts."""
        self.db_lost = message
        for lr in list(self.runs.values()):
            lr.set_pause("database")

    def attach(self, subject_id: int, channel: SubjectChannel) -> bool:
        """Register the subject's socket; False if another one is open (a second tab)."""
        if subject_id in self.channels:
            return False
        self.channels[subject_id] = channel
        lr = self.runs.get(subject_id)
        if lr is not None:
            lr.new_connection()
            lr.clear_pause("socket")
        return True

    def detach(self, subject_id: int, channel: SubjectChannel) -> None:
        if self.channels.get(subject_id) is channel:
            del self.channels[subject_id]
            lr = self.runs.get(subject_id)
            if lr is not None:
                lr.set_pause("socket")

    async def shutdown(self, timeout: float = 1.0) -> None:
        """End every live run as interrupted (complete if it has all its samples), within
        ``timeout`` s whatever the database does."""
        self.ticker.cancel()
        deadline = asyncio.get_running_loop().time() + timeout
        runs = list(self.runs.values())
        for lr in runs:
            if lr.task is not None:
                lr.task.cancel()
        await asyncio.gather(*(self.finish(lr, "interrupted", "server shut down during the run",
                                           deadline=deadline) for lr in runs),
                             return_exceptions=True)
        self.gc.close()
