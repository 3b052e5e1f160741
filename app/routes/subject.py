"""The subject's pages and API: reachable only with the subject's own unguessable token.

Nothing here names a condition: runs carry the subject's neutral label only.
"""
from __future__ import annotations

import asyncio
import json
import time

from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, WebSocket, WebSocketDisconnect
from fastapi.responses import FileResponse
from pydantic import TypeAdapter, ValidationError

from study import storage as st
from study.protocol.texts import subject_texts
from study.protocol.steps import ProtocolError, n_runs, steps

from ..pages import STATIC, message_page
from ..deps import StateDep, StoreDep
from ..schemas import (ClientMessage, FinalIn, OkOut, QuestionnaireIn, QuestionnaireOut,
                       SubjectStateOut)
from ..live import SubjectChannel
from ..live.manager import RUN_NOTICES
from ..live.run import resumed_loop
from controllers.loop import ReplayMismatch
from study.protocol.runs import RunQuality, RunStatus, end_run, judge_end

router = APIRouter()
_msg = TypeAdapter(ClientMessage)


def subject_of(token: str, store: StoreDep) -> st.SubjectRow:
    """The subject whose link holds ``token`` (404 for any other)."""
    s = st.get_subject_by_token(store=store, token=token) if len(token) < 100 else None
    if s is None:
        raise HTTPException(404, "unknown link")
    return s


SubjectDep = Annotated[st.SubjectRow, Depends(subject_of)]


@router.get("/s", include_in_schema=False)
@router.get("/s/", include_in_schema=False)
def subject_page_without_token():
    """A subject link cut before its token: the same page as an unknown link, not JSON."""
    return _unknown_link()


def _unknown_link():
    return message_page(404, "unknown-link", "This link does not work",
                        "The address may be incomplete or mistyped, or it belongs to a session "
                        "that no longer exists. Please ask the experimenter for your link.")


@router.get("/s/{token}", include_in_schema=False)
def subject_page(token: str, store: StoreDep):
    s = st.get_subject_by_token(store=store, token=token) if len(token) < 100 else None
    if s is None:   # a person opened this link: a page that says what to do, not JSON
        return _unknown_link()
    return FileResponse(STATIC / "subject.html", media_type="text/html")


@router.get("/api/s/{token}/state", response_model=SubjectStateOut)
def subject_state(s: SubjectDep, state: StateDep):
    state.writer.touch(s.id)   # an online study's activity (through the writer's queue)
    study = state.study(s.study_id)
    cur = steps(s)[s.step]
    labels = s.labels
    live = state.sessions.snapshots.get(s.id)   # a worker thread: the frozen snapshot
    out = {"step": "done" if s.withdrawn else cur.kind,
           "run": cur.index, "n_runs": n_runs(s),
           "label": labels.get(cur.condition) if cur.condition and not s.withdrawn else None,
           "withdrawn": s.withdrawn, "abandoned": s.abandoned_at is not None,
           "duration_s": (study.config.familiarisation_s if cur.kind == "familiarisation"
                          else study.config.run_s),
           "viewer_key": live.viewer_key if live else None,
           "active": live is not None,
           "texts": subject_texts(study.config),
           "view_choice": study.config.view == "subject-choice"}
    e = study.config.enrolment
    if s.completion_code is not None and (s.withdrawn or cur.kind == "done"):
        # an online subject's end: their code, or the platform's no-code path
        from study.protocol.enrolment import completion_link
        out["completion"] = {"code": None, "url": e.no_code_url} if s.withdrawn else \
            {"code": s.completion_code, "url": completion_link(e.completion_url,
                                                               s.completion_code)}
    if cur.kind == "questionnaire":
        out["items"] = [{"id": i.id, "text": i.text, "low": i.low, "high": i.high,
                         "min": i.min, "max": i.max} for i in study.config.items]
    return out


@router.post("/api/s/{token}/consent", response_model=OkOut)
def consent(s: SubjectDep, state: StateDep):
    state.study(s.study_id).protocol.consent(s.id)
    return {"ok": True}


@router.post("/api/s/{token}/instructions", response_model=OkOut)
def instructions(s: SubjectDep, state: StateDep):
    state.study(s.study_id).protocol.instructions_done(s.id)
    return {"ok": True}


@router.post("/api/s/{token}/questionnaire", response_model=QuestionnaireOut)
def questionnaire(body: QuestionnaireIn, s: SubjectDep, state: StateDep):
    _, created = state.study(s.study_id).protocol.submit_questionnaire(s.id, body.answers,
                                                                        body.notes)
    return {"ok": True, "created": created}


@router.post("/api/s/{token}/final", response_model=OkOut)
def final(body: FinalIn, s: SubjectDep, state: StateDep):
    state.study(s.study_id).protocol.submit_final(s.id, body.notes)
    return {"ok": True}


@router.websocket("/ws/s/{token}")
async def subject_socket(websocket: WebSocket, token: str, state: StateDep):
    store = state.store
    # Every database call from the loop runs in a thread: the database may be locked by
    # another program for seconds, and every subject's 25 Hz tick shares this loop.
    s = await asyncio.to_thread(st.get_subject_by_token, store=store, token=token) \
        if len(token) < 100 else None
    if s is None:
        await websocket.close(code=4404, reason="unknown link")
        return
    cluster = state.sessions.cluster
    taken_from = None
    if cluster is not None:
        # A worker among several drives a subject only with their lease, taken before the
        # page hears anything (it must not offer a start while another worker's run of
        # theirs may still be live). A worker that just died holds it until it expires.
        try:
            ok, who = await asyncio.to_thread(cluster.acquire_wait, s.id, cluster.TTL_S + 1.5)
        except (st.StoreError, *st.DRIVER_ERRORS):
            await websocket.close(code=1013, reason="the study's database cannot be reached")
            return
        if not ok:
            await websocket.accept()
            await websocket.send_text(json.dumps({
                "type": "refused", "message": "This session is already open in another tab "
                                              "or window. Close this one and continue there."}))
            await websocket.close(code=4409, reason="session open elsewhere")
            state.sessions.release_lease(s.id)
            return
        taken_from = who
    await websocket.accept()
    state.writer.touch(s.id)
    ch = SubjectChannel(websocket)
    # The probe of an older socket needs this one's reader running: it is not (yet); the
    # old socket's reader is, and marks it heard.
    if not await state.sessions.attach(s.id, ch):
        await websocket.send_text(json.dumps({
            "type": "refused", "message": "This session is already open in another tab or "
                                          "window. Close this one and continue there."}))
        await websocket.close(code=4409, reason="session open elsewhere")
        return
    ch.task = asyncio.create_task(ch.pump())
    # Audit events from the socket go through the writer's queue: never a wait on SQLite here.
    writer = state.writer
    writer.event("socket_connected", study_id=s.study_id, subject_id=s.id)
    live = state.sessions.runs.get(s.id)
    if live is None and cluster is not None:
        live = await _resume_run(state, s.id, ch, taken_from)
    if live is not None:
        ch.send(live.public_state())
    bad = 0
    starting = None

    def _clear_starting():
        nonlocal starting
        starting = None
    rate_limit = state.settings.max_messages_per_s
    win_t, win_n = time.monotonic(), 0
    try:
        while True:
            raw = await websocket.receive()
            if raw.get("type") == "websocket.disconnect":
                break
            ch.heard()
            now = time.monotonic()
            if now - win_t >= 1.0:
                win_t, win_n = now, 0
            win_n += 1
            if win_n > rate_limit:  # a flood: protect the other subjects' loops
                writer.event("socket_flood", study_id=s.study_id, subject_id=s.id,
                             detail={"limit_per_s": rate_limit})
                await websocket.close(code=1008, reason=f"too many messages (over "
                                                        f"{rate_limit} a second)")
                break
            text = raw.get("text")
            if text is None or len(text) > 4096:
                bad += 1
                reason = "binary frame" if text is None else "message too large"
                msg = None
            else:
                try:
                    msg = _msg.validate_json(text)
                    reason = None
                except ValidationError as exc:
                    bad += 1
                    msg = None
                    reason = exc.errors()[0]["msg"] if exc.errors() else "invalid message"
            if msg is None:
                state.sessions.rejected_messages += 1
                if bad <= 5 or bad % 100 == 0:
                    writer.event("message_rejected", study_id=s.study_id, subject_id=s.id,
                                 detail={"reason": reason, "count": bad})
                ch.send({"type": "error", "message": f"rejected: {reason}"})
                if bad >= 200:
                    await websocket.close(code=1008, reason="too many invalid messages")
                    break
                continue
            live = state.sessions.runs.get(s.id)
            if msg.type == "input":
                if live is not None:
                    live.feed(msg.axes, msg.seq)
            elif msg.type == "start":
                if live is None and not starting:
                    # The start runs as its own task: the socket keeps reading (input, pings)
                    # while the protocol waits on the database.
                    starting = asyncio.create_task(_start_run(state, s.id, ch))
                    starting.add_done_callback(lambda _t: _clear_starting())
                else:
                    ch.send(live.public_state())
            elif msg.type == "ping":
                ch.send({"type": "pong"})
            elif msg.type == "view":
                if live is not None and live.set_view(msg.mode):
                    ch.send(live.public_state())
    except WebSocketDisconnect:
        pass
    finally:
        state.sessions.detach(s.id, ch)
        if ch.task is not None:
            ch.task.cancel()
        writer.event("socket_disconnected", study_id=s.study_id, subject_id=s.id)
        writer.touch(s.id)   # idle from here


async def _resume_run(state, subject_id: int, ch: SubjectChannel, taken_from: str | None):
    """Continue the subject's run that is still 'running' with no live lease (its worker
    died or handed it over): driven again through its recorded samples, it goes on after
    the countdown where they end. One that does not replay is ended as interrupted (the
    subject repeats it, as after a lone server's restart). None if there is none."""
    store = state.store

    def find():
        subject = st.get_subject(store=store, subject_id=subject_id)
        run = st.running_run(store=store, subject_id=subject_id, step=subject.step)
        if run is None or subject.withdrawn:
            return None
        study = state.study(subject.study_id)
        step = steps(subject)[subject.step]
        rows = st.get_samples(store=store, run_id=run.id)
        try:
            return subject, study, run, step, resumed_loop(step, study, rows), None
        except ReplayMismatch as exc:
            # its end, recorded by the one owner of a run's end (as a crash's would be)
            stale = int(rows[:, st.SAMPLE_COLUMNS.index("stale")].sum()) if len(rows) else 0
            end_run(study.protocol, judge_end(
                run.id, RunStatus.INTERRUPTED, step_kind=step.kind, samples_done=False,
                n_samples=len(rows), rmse=None, quality=RunQuality(stale_samples=stale),
                max_stale_fraction=study.config.max_stale_fraction,
                reason=f"not resumed: {exc}"))
            return subject, study, run, step, None, str(exc)
    try:
        found = await asyncio.to_thread(find)
    except st.DRIVER_ERRORS:
        return None
    if found is None or state.sessions.runs.get(subject_id) is not None:
        return state.sessions.runs.get(subject_id)
    subject, study, run, step, loop, failed = found
    if loop is None:
        state.writer.event("run_not_resumed", subject_id=subject_id, run_id=run.id,
                           detail={"error": failed, "worker": state.sessions.cluster.name})
        ch.send({"type": "step_changed", "notice": RUN_NOTICES["interrupted"]})
        return None
    lr = state.sessions.start(subject, run, step, study, loop=loop)
    state.writer.event("run_taken_over", subject_id=subject_id, run_id=run.id,
                       detail={"worker": state.sessions.cluster.name, "from": taken_from,
                               "k": loop.k})
    ch.send({"type": "viewer", "key": lr.view.key})
    return lr


async def _start_run(state, subject_id: int, ch: SubjectChannel) -> None:
    if state.sessions.db_lost:
        ch.send({"type": "error", "message": "The run cannot start right now; please tell "
                                             "the experimenter."})
        return

    def begin():  # in a thread: the loop never waits on SQLite (which may be locked)
        subject = st.get_subject(store=state.store, subject_id=subject_id)
        study = state.study(subject.study_id)
        run, step = study.protocol.start_run(subject_id)
        return st.get_subject(store=state.store, subject_id=subject_id), study, run, step
    try:
        subject, study, run, step = await asyncio.to_thread(begin)
    except ProtocolError as exc:
        ch.send({"type": "error", "message": str(exc)})
        return
    except st.DRIVER_ERRORS:
        ch.send({"type": "error", "message": "The run cannot start right now; please tell "
                                             "the experimenter."})
        return
    if state.sessions.runs.get(subject_id) is not None:
        return
    lr = state.sessions.start(subject, run, step, study)
    ch.send({"type": "viewer", "key": lr.view.key})
    ch.send(lr.public_state())
