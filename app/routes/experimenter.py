"""The experimenter's dashboard and API; every route needs the token."""
from __future__ import annotations

import asyncio
import io
import json
import tempfile
import tomllib
import zipfile
from pathlib import Path

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse, Response

from controllers.references import TICK_S
from study import storage as st
from study.analysis.analyze import AnalysisError, analyze
from study.protocol.config import parse_config
from study.protocol.fields import ConfigError
from study.protocol.designs import DesignFileError
from study.outputs.export import export_csv
from study.protocol.steps import steps
from study.protocol.runs import Phase
from study.outputs.report import build_report
from study.protocol.service import create_study, enrol

from ..controls import control
from ..live.run import LiveSnapshot
from ..pages import STATIC
from ..deps import (ExperimenterDep, ReplaysDep, RowId, StateDep, StoreDep,
                    check_token, has_session)
from ..auth import SESSION_COOKIE
from ..schemas import (AnalysisOut, CreatedOut, JoinLinkOut, LiveOut, LoginIn, OkOut, ReasonIn, ReplayOut,
                       RestartOut, SamplesOut, SeekIn, StudyCreate, StudyOut,
                       SubjectCreate, SubjectRowOut)

router = APIRouter()


@router.get("/", include_in_schema=False)
def root():
    return RedirectResponse("/dashboard")


def _session(resp: Response, state, request: Request) -> Response:
    """Open a session; its random id (never the token) goes into the cookie."""
    resp.set_cookie(SESSION_COOKIE, state.logins.open(), httponly=True, samesite="strict",
                    secure=request.url.scheme == "https",
                    max_age=int(state.logins.ttl_s))
    return resp


@router.get("/login", include_in_schema=False)
async def login_page(request: Request, state: StateDep, token: str | None = None):
    """``/login?token=…`` (the address `lisc serve` prints) sets the session cookie and
    redirects to a URL without the token, so it stays out of the history and the logs."""
    if token is not None:
        wait = check_token(state, request, token[:256])
        if wait is None:
            return _session(RedirectResponse("/dashboard", status_code=303), state, request)
        if wait > 0:
            await asyncio.sleep(wait)
        # the page says why it is back (the token itself stays out of the address)
        return RedirectResponse("/login?failed=1", status_code=303)
    return FileResponse(STATIC / "login.html", media_type="text/html")


@router.post("/login", response_model=OkOut)
async def login(body: LoginIn, request: Request, state: StateDep):
    wait = check_token(state, request, body.token)
    if wait is not None:
        if wait > 0:
            await asyncio.sleep(wait)
        raise HTTPException(401, "wrong token")
    return _session(Response(json.dumps({"ok": True}), media_type="application/json"),
                    state, request)


@router.post("/logout", response_model=OkOut)
async def logout(request: Request, state: StateDep):
    """Ends this browser's session on the server: the cookie's value no longer works."""
    state.logins.close(request.cookies.get(SESSION_COOKIE))
    resp = Response(json.dumps({"ok": True}), media_type="application/json")
    resp.delete_cookie(SESSION_COOKIE)
    return resp


@router.get("/dashboard", include_in_schema=False)
async def dashboard(request: Request, state: StateDep):
    if not has_session(state, request):
        return RedirectResponse("/login")
    return FileResponse(STATIC / "dashboard.html", media_type="text/html")


@router.get("/api/x/studies", response_model=list[StudyOut])
def studies(_: ExperimenterDep, store: StoreDep):
    return [{"id": s.id, "name": s.name, "created_at": s.created_at,
             "controllers": s.controllers["source"]}
            for s in st.list_studies(store=store)]


@router.post("/api/x/studies", response_model=CreatedOut)
def new_study(body: StudyCreate, _: ExperimenterDep, store: StoreDep):
    try:
        cfg = parse_config(tomllib.loads(body.config_toml or ""))
        sid = create_study(store=store, config=cfg, config_toml=body.config_toml)
    except tomllib.TOMLDecodeError as exc:
        raise HTTPException(422, f"config is not valid TOML: {exc}") from None
    except (ConfigError, DesignFileError) as exc:
        raise HTTPException(422, f"config: {exc}") from None
    return {"id": sid}


def _subject_row(s, study, sessions):
    # In a worker thread: the live run is read through its frozen snapshot only.
    sp = steps(s)
    cur = sp[s.step]
    live = sessions.snapshots.get(s.id)
    connected = s.id in sessions.connected
    worker = None
    if sessions.cluster is not None:
        # several workers: one driven elsewhere is shown from that worker's published state
        remote = None if live is not None or connected else sessions.cluster.remote.get(s.id)
        if remote is not None:
            worker, connected = remote["worker"], bool(remote.get("connected"))
            if "run_id" in remote:
                live = LiveSnapshot(run_id=remote["run_id"], phase=Phase(remote["phase"]),
                                    k=remote["k"], n_ticks=remote["n_ticks"], dt=remote["dt"],
                                    paused_for=tuple(remote["paused_for"]), viewer_key=None)
        elif live is not None or connected:
            worker = sessions.cluster.name
    prev = sp[s.step - 1] if s.step > 0 else None
    paused_for = list(live.paused_for) if live is not None else []
    # What each run control can do now (the dashboard enables only those).
    can = {"pause": live is not None and live.phase in (Phase.COUNTDOWN, Phase.RUNNING,
                                                         Phase.PAUSED)
           and "experimenter" not in paused_for,
           "resume": "experimenter" in paused_for,
           "abort": live is not None,
           "restart": live is not None or cur.drives or (prev is not None and prev.drives)}
    withdrawn = s.withdrawn
    if withdrawn:
        can = {k: False for k in can}
    can["withdraw"] = not withdrawn
    return {"id": s.id, "code": s.code, "idx": s.idx, "age": s.age,
            "gender": s.gender, "link": f"/s/{s.token}",
            "order": s.order, "labels": s.labels,
            "trajectories": s.trajectories,
            "step": cur.kind, "step_index": s.step, "n_steps": len(sp),
            "condition": cur.condition, "trajectory": cur.trajectory,
            "live": None if live is None else {"phase": live.phase, "t": live.t,
                                               "duration": live.duration,
                                               "paused_for": paused_for,
                                               "run_id": live.run_id},
            "can": can, "connected": connected,
            "slot": s.slot, "withdrawn": withdrawn,
            "withdrawn_reason": s.withdrawn_reason, "worker": worker,
            "online": s.completion_code is not None, "abandoned": s.abandoned_at is not None}


@router.get("/api/x/studies/{study_id}/subjects", response_model=list[SubjectRowOut])
def subjects(study_id: RowId, _: ExperimenterDep, state: StateDep):
    study = state.study(study_id)
    return [_subject_row(s, study, state.sessions)
            for s in st.list_subjects(store=state.store, study_id=study_id)]


@router.post("/api/x/studies/{study_id}/subjects", response_model=SubjectRowOut)
def add_subject(study_id: RowId, body: SubjectCreate, _: ExperimenterDep, state: StateDep):
    if state.sessions.db_lost:
        raise HTTPException(503, f"no new subjects: {state.sessions.db_lost}")
    study = state.study(study_id)
    s = enrol(store=state.store, study=study, code=body.code, age=body.age, gender=body.gender)
    return _subject_row(s, study, state.sessions)


def _join_link(study_id: int, state) -> dict:
    study = state.study(study_id)
    row = st.get_study(store=state.store, study_id=study_id)
    subs = st.list_subjects(store=state.store, study_id=study_id)
    joined = [s for s in subs if s.completion_code is not None]
    done = [s for s in joined if not s.withdrawn and steps(s)[s.step].kind == "done"]
    withdrawn = [s for s in joined if s.withdrawn and s.abandoned_at is None]
    abandoned = [s for s in joined if s.abandoned_at is not None]
    e = study.config.enrolment
    # screened out: people (by their id's keyed hash) who failed the check and never joined
    from study.protocol.enrolment import participant_hash
    key = st.id_key(store=state.store, study_id=study_id)
    joined_ids = {participant_hash(key, s.participant_id) for s in joined}
    out = {ev.detail.get("participant_hash") for ev in st.list_events(
        store=state.store, study_id=study_id, kind="subject_screened_out")}
    return {"open": e.open, "path": f"/join/{row.join_key}" if row.join_key else None,
            "id_param": e.id_param, "quota": e.quota,
            "counts": {"joined": len(joined), "complete": len(done),
                       "withdrawn": len(withdrawn), "abandoned": len(abandoned),
                       "screened_out": len(out - joined_ids),
                       "in_progress": len(joined) - len(done) - len(withdrawn) -
                       len(abandoned)}}


@router.get("/api/x/studies/{study_id}/join-link", response_model=JoinLinkOut)
def join_link(study_id: RowId, _: ExperimenterDep, state: StateDep):
    """The study's enrolment link (issue 24) and its live counts."""
    return _join_link(study_id, state)


@router.post("/api/x/studies/{study_id}/join-link", response_model=JoinLinkOut)
def new_join_link(study_id: RowId, _: ExperimenterDep, state: StateDep):
    """A new enrolment link: the old one stops working (the subjects who came through it
    keep their own links)."""
    if not state.study(study_id).config.enrolment.open:
        raise HTTPException(409, "this study has no enrolment link: its config needs "
                                 "[enrolment] open = true")
    import secrets
    st.set_join_key(store=state.store, study_id=study_id, key=secrets.token_urlsafe(18))
    return _join_link(study_id, state)


def join_url(request: Request, path: str) -> str:
    """The enrolment link's full address as people reach this server (behind a proxy, its
    forwarded scheme and host)."""
    return str(request.base_url).rstrip("/") + path


@router.get("/api/x/studies/{study_id}/join-link/qr.svg", include_in_schema=False)
def join_link_qr(study_id: RowId, request: Request, _: ExperimenterDep, state: StateDep):
    """A QR code of the enrolment link (for a class or a poster), as SVG (segno)."""
    import segno
    link = _join_link(study_id, state)
    if link["path"] is None:
        raise HTTPException(404, "no enrolment link yet")
    buf = io.BytesIO()
    # a whole SVG document (svg_inline leaves out the namespace an <img> needs)
    segno.make(join_url(request, link["path"]), error="m").save(
        buf, kind="svg", scale=4, dark="#111", light="#fff")
    return Response(buf.getvalue(), media_type="image/svg+xml",
                    headers={"Cache-Control": "no-store"})


@router.get("/api/x/studies/{study_id}/runs", response_model=list[st.RunRow])
def runs(study_id: RowId, _: ExperimenterDep, store: StoreDep):
    return st.list_runs(store=store, study_id=study_id)


@router.get("/api/x/subjects/{subject_id}/live", response_model=LiveOut)
async def live(subject_id: RowId, _: ExperimenterDep, state: StateDep):
    # On the loop (async def): it reads a live run, which only the loop writes.
    sessions = state.sessions
    rows = sessions.recent(subject_id, 25 * 20)
    lr = sessions.runs.get(subject_id)
    phase = lr.phase if lr else None
    remote = sessions.cluster.remote.get(subject_id) if sessions.cluster is not None and \
        lr is None else None
    if remote is not None and "run_id" in remote:
        # driven by another worker: its samples as committed (at most about 1 s behind)
        arr = await asyncio.to_thread(st.get_samples, store=state.store,
                                      run_id=remote["run_id"])
        rows, phase = arr[-25 * 20:], remote["phase"]
    from controllers.loop import COLUMNS
    cols = {c: ([] if rows is None else rows[:, i].tolist()) for i, c in enumerate(COLUMNS)
            if c in ("t", "d_m", "u_a", "uh_a", "uh_alpha", "axis_0", "axis_1")}
    return {"active": phase is not None, "phase": phase, **cols}


# The run controls run on the event loop (async def): they change a live run's state,
# which only the loop may touch; a worker among several sends one for a subject another
# worker drives to that worker (app.controls).
@router.post("/api/x/subjects/{subject_id}/pause", response_model=OkOut)
async def pause(subject_id: RowId, body: ReasonIn, _: ExperimenterDep, state: StateDep):
    return await control(state, subject_id, "pause", body.reason)


@router.post("/api/x/subjects/{subject_id}/resume", response_model=OkOut)
async def resume(subject_id: RowId, _: ExperimenterDep, state: StateDep):
    return await control(state, subject_id, "resume", "")


@router.post("/api/x/subjects/{subject_id}/abort", response_model=OkOut)
async def abort(subject_id: RowId, body: ReasonIn, _: ExperimenterDep, state: StateDep):
    return await control(state, subject_id, "abort", body.reason)


@router.post("/api/x/subjects/{subject_id}/restart", response_model=RestartOut)
async def restart(subject_id: RowId, body: ReasonIn, _: ExperimenterDep, state: StateDep):
    return await control(state, subject_id, "restart", body.reason)


@router.post("/api/x/subjects/{subject_id}/withdraw", response_model=OkOut)
async def withdraw(subject_id: RowId, body: ReasonIn, _: ExperimenterDep, state: StateDep):
    """The subject drops out: a live run is aborted, their data stay but enter no test, and
    their slot (sequence) goes to the next subject enrolled."""
    return await control(state, subject_id, "withdraw", body.reason)


@router.get("/api/x/studies/{study_id}/analysis", response_model=AnalysisOut)
def analysis(study_id: RowId, _: ExperimenterDep, store: StoreDep):
    try:
        return analyze(store=store, study_id=study_id).to_dict()
    except AnalysisError as exc:
        raise HTTPException(409, str(exc)) from None


@router.get("/api/x/studies/{study_id}/report")
def report(study_id: RowId, _: ExperimenterDep, store: StoreDep):
    try:
        text = build_report(store=store, study_id=study_id)
    except AnalysisError as exc:
        raise HTTPException(409, str(exc)) from None
    return HTMLResponse(text, headers={"Content-Disposition":
                                       f'attachment; filename="lisc-report-{study_id}.html"'})


@router.get("/api/x/studies/{study_id}/export")
def export(study_id: RowId, _: ExperimenterDep, store: StoreDep):
    st.get_study(store=store, study_id=study_id)
    buf = io.BytesIO()
    with tempfile.TemporaryDirectory() as d:
        paths = export_csv(store=store, out_dir=d, study_id=study_id)
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
            for p in paths:
                z.write(p, arcname=Path(p).name)
    return Response(buf.getvalue(), media_type="application/zip",
                    headers={"Content-Disposition":
                             f'attachment; filename="lisc-export-{study_id}.zip"'})


@router.get("/api/x/runs/{run_id}/samples", response_model=SamplesOut)
def samples(run_id: RowId, _: ExperimenterDep, store: StoreDep):
    run = st.get_run(store=store, run_id=run_id)
    arr = st.get_samples(store=store, run_id=run_id)
    return {"run": run, "columns": list(st.SAMPLE_COLUMNS), "rows": arr.tolist()}


@router.post("/api/x/runs/{run_id}/replay", response_model=ReplayOut)
def replay(run_id: RowId, _: ExperimenterDep, replays: ReplaysDep, store: StoreDep):
    """Open a viser replay of a recorded run: returns the viewer key for the iframe."""
    run = st.get_run(store=store, run_id=run_id)
    return {"key": replays.open(run), "n": run.n_samples or 0, "dt": TICK_S}


# Seek and close run on the loop (async def), where the replay's view is drawn.
@router.post("/api/x/replay/{key}/seek", response_model=OkOut)
async def seek(key: str, body: SeekIn, _: ExperimenterDep, replays: ReplaysDep):
    if not replays.seek(key, body.k):
        raise HTTPException(404, "no such replay, or its viewer is not connected yet")
    return {"ok": True}


@router.post("/api/x/replay/{key}/close", response_model=OkOut)
async def close_replay(key: str, _: ExperimenterDep, replays: ReplaysDep):
    """Give the replay's viewer key back (the dashboard closes one when it opens another)."""
    if not replays.close(key):
        raise HTTPException(404, "no such replay")
    return {"ok": True}
