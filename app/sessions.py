"""Live runs: one 25 Hz asyncio task per active run, inside the server's event loop.

Each tick reads the subject's held input, runs the same :meth:`ClosedLoop.tick` as headless
runs, hands the row to the sample writer (never waits on the database), updates that
subject's viser scene and queues a state message for their socket (a slow socket drops old
state messages instead of slowing the loop).

A run pauses when the subject's socket or their viewer drops, or when the experimenter
pauses it; it resumes after a countdown once every reason has cleared. Pauses are recorded
in the audit log and as the ``paused`` flag on the first sample after each resume.
"""
from __future__ import annotations

import asyncio
import json
import time

from controllers.human_input import HeldInput
from controllers.loop import ClosedLoop
from controllers.plant import Plant
from controllers.references import TrackConfig, make_track
from controllers.runtime import make_controller
from study import store as st
from study.protocol import steps

from .scheduler import FixedRateScheduler

__all__ = ["SessionManager", "LiveRun", "SubjectChannel"]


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

    async def pump(self) -> None:
        while True:
            msg = await self.queue.get()
            await self.ws.send_text(json.dumps(msg))


class LiveRun:
    def __init__(self, manager: "SessionManager", subject: dict, run: dict, step, study):
        self.m = manager
        self.subject_id = subject["id"]
        self.subject = subject
        self.run = run
        self.step = step
        self.study = study
        cfg = study.config
        fam = step.kind == "familiarisation"
        duration = cfg.familiarisation_s if fam else cfg.run_s
        self.track = make_track(TrackConfig(kind=step.trajectory or "step", duration=duration,
                                            v=study.params.v))
        # Familiarisation is driven with the plain vehicle controller (free practice).
        self.loop = ClosedLoop(self.track, make_controller(step.condition or "NC",
                                                           study.controllers),
                               Plant.make(study.params))
        self.held = HeldInput()
        self.sched = FixedRateScheduler(self.loop.dt)
        self.phase = "waiting"
        self.countdown = 0
        self.pause_reasons: set = set()
        self._resume = asyncio.Event()
        self._resume.set()
        self._flag_pause = False
        self.task: asyncio.Task | None = None
        self.viewer_key: str | None = None
        self.viewer_client = None      # set by the viser thread; the loop builds the scene
        self.scene = None
        self.top_down = True
        self.ended = None              # 'complete', 'aborted', 'restarted', 'interrupted'
        self.label = json.loads(subject["labels_json"]).get(step.condition, "Practice") \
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
                "paused_for": sorted(self.pause_reasons)}

    def set_pause(self, reason: str) -> None:
        if self.phase in ("finished", "ended"):
            return
        if not self.pause_reasons:
            # The loop may be awaiting its next deadline; it sees the reason when it wakes
            # and re-anchors the clock (sched.resume) after the countdown.
            self._resume.clear()
            st.log_event(store=self.m.store, kind="run_paused", subject_id=self.subject_id,
                         run_id=self.run["id"], detail={"reason": reason, "k": self.loop.k})
        self.pause_reasons.add(reason)
        self.phase = "paused"
        self.m.push(self.subject_id, self.public_state())

    def clear_pause(self, reason: str) -> None:
        if reason not in self.pause_reasons:
            return
        self.pause_reasons.discard(reason)
        if not self.pause_reasons:
            st.log_event(store=self.m.store, kind="run_resumed", subject_id=self.subject_id,
                         run_id=self.run["id"], detail={"reason": reason, "k": self.loop.k})
            self._resume.set()

    def feed(self, axes) -> None:
        self.held.set(axes, time.perf_counter())

    async def _countdown(self) -> None:
        n = self.m.settings.countdown_s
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
        if self.viewer_key is not None and self.viewer_client is None:
            self.pause_reasons.add("viewer")
            self._resume.clear()
        await self._wait_until_clear()
        self.phase = "running"
        self.sched.start()
        self.m.push(self.subject_id, self.public_state())
        writer, run_id = self.m.writer, self.run["id"]
        every = max(1, self.m.settings.state_every)
        while not self.loop.done:
            if self.pause_reasons or not self._resume.is_set():
                await self._wait_until_clear()
                self.phase = "running"
                self._flag_pause = True
                self.sched.resume()
            info = await self.sched.wait_async()
            if self.pause_reasons:
                continue
            axes, stale = self.held.read(time.perf_counter())
            row = self.loop.tick(axes, stale=stale, paused=self._flag_pause,
                                 lateness=info.lateness)
            self._flag_pause = False
            writer.submit(run_id, row)
            if self.viewer_client is not None:
                if self.scene is None or self.scene.client is not self.viewer_client:
                    from .scene import SceneView
                    self.scene = SceneView(self.viewer_client, self.track)
                self.scene.top_down = self.top_down
                self.scene.update(self.loop.k, self.loop.x)
            if self.loop.k % every == 0:
                self.m.push(self.subject_id, self.public_state())
            self.m.live_tick(self, row, info)
        self.phase = "finished"
        await self.m.finish(self, "complete")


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
        self.ticks = 0
        self.missed = 0
        self.live: dict[int, list] = {}   # subject -> recent rows for the dashboard plot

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

    def live_tick(self, run: LiveRun, row, info) -> None:
        self.ticks += 1
        if info.missed:
            self.missed += 1
        buf = self.live.setdefault(run.subject_id, [])
        buf.append(row.tolist())
        if len(buf) > 25 * 30:
            del buf[: len(buf) - 25 * 30]

    def start(self, subject: dict, run: dict, step, study) -> LiveRun:
        old = self.runs.get(subject["id"])
        if old is not None and old.task is not None and not old.task.done():
            old.task.cancel()
            self._release(old)
        lr = LiveRun(self, subject, run, step, study)
        self.runs[subject["id"]] = lr
        self.live[subject["id"]] = []
        if subject["id"] not in self.channels:
            lr.set_pause("socket")
        lr.task = asyncio.get_running_loop().create_task(lr.main())
        lr.task.add_done_callback(self._task_done)
        return lr

    def _task_done(self, task: asyncio.Task) -> None:
        """A run's task that ends with an exception is reported and its run interrupted."""
        if task.cancelled() or task.exception() is None:
            return
        exc = task.exception()
        lr = next((r for r in self.runs.values() if r.task is task), None)
        import traceback
        traceback.print_exception(exc)
        if lr is not None:
            st.log_event(store=self.store, kind="run_crashed", subject_id=lr.subject_id,
                         run_id=lr.run["id"], detail={"error": repr(exc)})
            asyncio.get_running_loop().create_task(
                self.finish(lr, "interrupted", f"internal error: {exc!r}"))

    def _release(self, lr: LiveRun) -> None:
        if self.viewer is not None and lr.viewer_key:
            self.viewer.drop_key(lr.viewer_key)

    async def finish(self, lr: LiveRun, status: str, reason: str | None = None) -> None:
        """End a run: flush its samples (in a thread: the loop must not wait on SQLite)."""
        if lr.ended:
            return
        lr.ended = status
        lr.phase = "ended" if status != "complete" else "finished"
        await asyncio.get_running_loop().run_in_executor(None, self.writer.flush, 10.0)
        if status == "complete":
            lr.study.protocol.complete_run(lr.run["id"], rmse=lr.loop.rmse(),
                                           n_samples=lr.loop.k)
        elif status in ("aborted", "interrupted"):
            st.finish_run(store=self.store, run_id=lr.run["id"], status=status,
                          n_samples=lr.loop.k, reason=reason)
        self._release(lr)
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

    def attach(self, subject_id: int, channel: SubjectChannel) -> bool:
        """Register the subject's socket; False if another one is open (a second tab)."""
        if subject_id in self.channels:
            return False
        self.channels[subject_id] = channel
        lr = self.runs.get(subject_id)
        if lr is not None:
            lr.clear_pause("socket")
        return True

    def detach(self, subject_id: int, channel: SubjectChannel) -> None:
        if self.channels.get(subject_id) is channel:
            del self.channels[subject_id]
            lr = self.runs.get(subject_id)
            if lr is not None:
                lr.set_pause("socket")

    async def shutdown(self) -> None:
        for lr in list(self.runs.values()):
            if lr.task is not None:
                lr.task.cancel()
            await self.finish(lr, "interrupted", "server shut down during the run")
