"""The experimenter's run controls (pause, resume, abort, restart, withdraw), carried out
where the subject is driven.

A lone server carries each out itself. A worker among several carries out those for the
subjects it drives; one for a subject another worker drives (a live lease) goes to that
worker through the database (:meth:`app.live.cluster.Cluster.relay`), which carries it out
on its loop within one pass of its thread and writes back the same answer the route gives.
"""
from __future__ import annotations

import asyncio
import logging

from fastapi import HTTPException

from study import storage as st
from study.protocol.runs import RunStatus
from study.protocol.steps import ProtocolError

from .live import NoActiveRun
from .live.manager import REPEAT_NOTICE, RUN_NOTICES

__all__ = ["ACTIONS", "control", "carry_out", "run_command"]

log = logging.getLogger("lisc.controls")

ACTIONS = ("pause", "resume", "abort", "restart", "withdraw")


async def carry_out(state, subject_id: int, action: str, reason: str) -> dict:
    """Carry out ``action`` here (on the loop: a live run's state is the loop's); the
    route's answer. Raises as the routes do (:class:`NoActiveRun`, the store's errors)."""
    sessions, store = state.sessions, state.store
    if action == "pause":
        lr = sessions.live_run(subject_id)
        lr.set_pause("experimenter")
        state.writer.event("experimenter_pause", subject_id=subject_id, run_id=lr.run.id,
                           detail={"reason": reason})
        return {"ok": True}
    if action == "resume":
        sessions.live_run(subject_id).clear_pause("experimenter")
        return {"ok": True}
    if action == "abort":
        if not await sessions.stop_run(subject_id, RunStatus.ABORTED, reason):
            raise NoActiveRun(subject_id)
        return {"ok": True}
    if action == "restart":
        # The database calls run in threads: this runs on the loop every run ticks on.
        s = await asyncio.to_thread(st.get_subject, store=store, subject_id=subject_id)
        stopped = await sessions.stop_run(subject_id, RunStatus.RESTARTED, reason)

        def protocol_restart():
            return state.study(s.study_id).protocol.restart_run(subject_id, reason=reason,
                                                                ended=stopped)
        step = await asyncio.to_thread(protocol_restart)
        # the page says why the drive is back (a live one stopped, or the last one again)
        sessions.push(subject_id, {"type": "step_changed", "notice": RUN_NOTICES["restarted"]
                                   if stopped else REPEAT_NOTICE})
        return {"ok": True, "step": str(step.kind)}
    if action == "withdraw":
        await asyncio.to_thread(st.get_subject, store=store, subject_id=subject_id)
        await sessions.stop_run(subject_id, RunStatus.ABORTED, f"withdrawn: {reason}")
        await asyncio.to_thread(st.withdraw_subject, store=store, subject_id=subject_id,
                                reason=reason)
        sessions.push(subject_id, {"type": "step_changed"})
        return {"ok": True}
    raise ValueError(f"action: expected one of {ACTIONS}, got {action!r}")


async def control(state, subject_id: int, action: str, reason: str) -> dict:
    """``action`` for the subject, here or on the worker that drives them (an HTTP error
    with that worker's answer, or 504 if it gives none within 3 s)."""
    cluster = state.sessions.cluster
    if cluster is not None and subject_id not in state.sessions.runs:
        owner = await asyncio.to_thread(cluster.owner, subject_id)
        if owner is not None and owner != cluster.name:
            res = await asyncio.to_thread(cluster.relay, subject_id, owner, action, reason)
            if res is None:
                raise HTTPException(504, f"worker {owner!r}, which drives this subject, did "
                                         "not answer within 3 s; try again")
            if res.get("status", 200) >= 400:
                raise HTTPException(res["status"], res["detail"])
            return res
    return await carry_out(state, subject_id, action, reason)


def _refusal(exc: BaseException) -> dict:
    """The answer the app's error handlers give to ``exc``."""
    if isinstance(exc, HTTPException):
        return {"status": exc.status_code, "detail": exc.detail}
    if isinstance(exc, NoActiveRun):
        return {"status": 409, "detail": "no active run"}
    if isinstance(exc, st.NotFound):
        return {"status": 404, "detail": str(exc)}
    if isinstance(exc, (st.StoreError, ProtocolError)):
        return {"status": 409, "detail": str(exc)}
    if isinstance(exc, st.DRIVER_ERRORS):
        return {"status": 503, "detail": f"the database cannot be used right now "
                                         f"({st.first_line(exc)}); try again in a moment"}
    return {"status": 500, "detail": f"internal error: {type(exc).__name__}"}


async def run_command(state, command_id: int, subject_id: int, action: str,
                      reason: str) -> None:
    """Carry out a control another worker sent, and write back its answer."""
    try:
        res = await carry_out(state, subject_id, action, reason)
    except Exception as exc:   # every refusal is an answer for the worker that asked
        if not isinstance(exc, (HTTPException, NoActiveRun, st.StoreError, ProtocolError,
                                *st.DRIVER_ERRORS)):
            log.error("relayed %s failed", action, exc_info=exc)
        res = _refusal(exc)
    try:
        await asyncio.to_thread(state.sessions.cluster.finish_command, command_id, res)
    except Exception as exc:
        log.warning("answer to relayed %s not written: %r", action, exc)
