"""Run control over the real server with a scripted subject socket (no browser, no view):
experimenter pause/resume/abort/restart, a dropped socket, and invalid messages."""
import asyncio
import urllib.error
import json
import time

import pytest
import websockets

from study import storage as st

from .conftest import SubjectSocket, Server, api, new_subject


pytestmark = pytest.mark.e2e   # a real server process or a real browser


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    s = Server(tmp_path_factory.mktemp("ctl"), viewer=False,
               study_text="familiarisation_s = 20.0\nrun_s = 20.0\n")
    yield s
    s.stop()


async def states(ws, until, timeout=15.0):
    """Read frames until ``until(msg)``; return every state message seen."""
    seen, t0 = [], time.time()
    while time.time() - t0 < timeout:
        m = json.loads(await asyncio.wait_for(ws.recv(), timeout))
        if m["type"] == "state":
            seen.append(m)
        if until(m):
            return seen
    raise AssertionError(f"timed out; last {seen[-1:] if seen else None}")


def test_pause_resume_abort_restart(srv):
    sid, tok = new_subject(srv.url, "C1")

    async def go():
        async with SubjectSocket(f"ws://127.0.0.1:{srv.port}/ws/s/{tok}") as ws:
            await ws.send(json.dumps({"type": "start"}))
            await states(ws, lambda m: m.get("phase") == "running" and m["t"] > 0.5)
            live = api(srv.url, f"/api/x/subjects/{sid}/live")  # the dashboard's live plot
            assert live["active"] and live["phase"] == "running" and len(live["t"]) >= 10
            assert live["t"] == sorted(live["t"]) and len(live["d_m"]) == len(live["t"])
            api(srv.url, f"/api/x/subjects/{sid}/pause", {"reason": "subject asked a question"})
            s = await states(ws, lambda m: m.get("phase") == "paused")
            assert s[-1]["paused_for"] == ["experimenter"]
            t_paused = s[-1]["t"]
            await asyncio.sleep(1.0)
            api(srv.url, f"/api/x/subjects/{sid}/resume", {})
            s = await states(ws, lambda m: m.get("phase") == "running" and m["t"] > t_paused)
            assert s[-1]["t"] < t_paused + 0.6  # the clock stood still while paused
            api(srv.url, f"/api/x/subjects/{sid}/abort", {"reason": "wrong device"})
            await states(ws, lambda m: m["type"] == "step_changed")
            await ws.send(json.dumps({"type": "start"}))
            await states(ws, lambda m: m.get("phase") == "running")
            api(srv.url, f"/api/x/subjects/{sid}/restart", {"reason": "sneezed"})
            await states(ws, lambda m: m["type"] == "step_changed")
    asyncio.run(go())
    store = st.open_store(str(srv.db))
    runs = st.list_runs(store=store, subject_id=sid)
    assert [r.status for r in runs] == ["aborted", "restarted"]
    assert [r.attempt for r in runs] == [1, 2]
    assert runs[0].reason == "wrong device" and runs[1].reason == "sneezed"
    kinds = [e.kind for e in st.list_events(store=store, subject_id=sid)]
    assert {"run_paused", "run_resumed", "experimenter_pause", "run_restart"} <= set(kinds)
    samples = st.get_samples(store=store, run_id=runs[0].id)
    assert samples[:, 15].sum() >= 1  # the first tick after the resume carries the pause flag
    store.close()


def test_socket_drop_pauses_and_resumes(srv):
    sid, tok = new_subject(srv.url, "C2")
    url = f"ws://127.0.0.1:{srv.port}/ws/s/{tok}"

    async def go():
        ws = await SubjectSocket(url).__aenter__()
        await ws.send(json.dumps({"type": "start"}))
        await states(ws, lambda m: m.get("phase") == "running" and m["t"] > 0.5)
        await ws.close()  # the network drops
        await asyncio.sleep(1.5)
        async with SubjectSocket(url) as ws2:
            s = await states(ws2, lambda m: m.get("phase") == "running")
            assert any(m["phase"] == "countdown" for m in s)  # resumed after a countdown
            # a second socket for the same subject is refused, not a second loop
            async with websockets.connect(url) as ws3:
                msg = json.loads(await asyncio.wait_for(ws3.recv(), 5))
                assert msg["type"] == "refused" and "another tab" in msg["message"]
                with pytest.raises(websockets.ConnectionClosed) as exc:
                    await asyncio.wait_for(ws3.recv(), 5)
                assert exc.value.rcvd.code == 4409
    asyncio.run(go())
    store = st.open_store(str(srv.db))
    ev = [e for e in st.list_events(store=store, subject_id=sid)]
    paused = [e.detail for e in ev if e.kind == "run_paused"]
    assert any(p["reason"] == "socket" for p in paused)
    assert any(e.kind == "run_resumed" for e in ev)
    store.close()


def test_invalid_messages_are_rejected_and_the_loop_keeps_ticking(srv):
    sid, tok = new_subject(srv.url, "C3")
    bad = ['{"type": "input", "axes": [NaN, 0]}', '{"type": "input", "axes": [5, 0]}',
           '{"type": "input", "axes": "left"}', '{"type": "teleport"}', 'not json',
           '{"type": "input", "axes": [0.1, 0.2], "extra": 1}', "x" * 10000]

    async def go():
        async with SubjectSocket(f"ws://127.0.0.1:{srv.port}/ws/s/{tok}") as ws:
            await ws.send(json.dumps({"type": "start"}))
            await states(ws, lambda m: m.get("phase") == "running" and m["t"] > 0.3)
            errors = 0
            for b in bad:
                await ws.send(b)
            await ws.send(b"\x00\x01binary")
            t0 = time.time()
            last_t = 0.0
            while time.time() - t0 < 2.0:
                m = json.loads(await asyncio.wait_for(ws.recv(), 5))
                errors += m["type"] == "error"
                if m["type"] == "state":
                    last_t = m["t"]
            assert errors == len(bad) + 1
            assert last_t > 1.5  # still ticking
    asyncio.run(go())
    health = api(srv.url, "/api/x/health")
    assert health["rejected_messages"] >= len(bad) + 1
    store = st.open_store(str(srv.db))
    run = st.list_runs(store=store, subject_id=sid)[0]
    s = st.get_samples(store=store, run_id=run.id)
    assert abs(s[:, 12]).max() <= 1.0 and abs(s[:, 13]).max() <= 1.0  # nothing invalid recorded
    assert sum(e.kind == "message_rejected" for e in
               st.list_events(store=store, subject_id=sid)) >= 5
    store.close()


def test_replay_needs_the_viewer(srv):
    code = None
    try:
        api(srv.url, "/api/x/runs/1/replay", {})
    except urllib.error.HTTPError as e:
        code = e.code
    assert code == 409
