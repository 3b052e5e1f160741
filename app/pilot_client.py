"""``lisc pilot --server URL``: a cohort of virtual subjects driving a real lisc server through
its HTTP API and the subject websocket, as people's pages do (a load or soak test made of
virtual people).

Each virtual subject is enrolled by the experimenter API, consents, reads the instructions,
and then, step by step: starts each run, steers from the state messages it receives
(blinded like a person: it models the loop as the plain vehicle controller, since it cannot
know the condition), sends its axes 30 times a second with sequence numbers, answers each
questionnaire from what it saw (its own tracking error, its own effort) with the calibrated
questionnaire model, and finishes. Runs are real time.
"""
from __future__ import annotations

import asyncio
import dataclasses
import json
import time
import urllib.error
import urllib.request

import numpy as np

from controllers import PAPER_PARAMS, published_controller_set
from controllers.human_input import InputMap
from study.protocol.texts import QuestionItem
from study.simulation.pilot import QUESTIONNAIRE
from study.simulation.virtual_subject import VirtualSubject, draw_cohort

__all__ = ["ServerPilotError", "run_server_pilot"]


class ServerPilotError(RuntimeError):
    """The server refused or failed a step (the message names it)."""


def _http(url: str, body=None, token: str | None = None, timeout: float = 30.0):
    req = urllib.request.Request(
        url, method="POST" if body is not None else "GET",
        data=None if body is None else json.dumps(body).encode(),
        headers={"Content-Type": "application/json",
                 **({"Authorization": f"Bearer {token}"} if token else {})})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return json.loads(r.read())
    except urllib.error.HTTPError as exc:
        detail = exc.read().decode(errors="replace")[:300]
        raise ServerPilotError(f"{req.get_method()} {url.split('?')[0]}: HTTP {exc.code} "
                               f"{detail}") from None
    except urllib.error.URLError as exc:
        raise ServerPilotError(f"{url}: {exc.reason}") from None


@dataclasses.dataclass
class _Subject:
    code: str
    link: str
    traits: object
    leniency: float
    rng: np.random.Generator
    x: list = dataclasses.field(default_factory=lambda: [0.0] * 4)
    phase: str | None = None
    runs: int = 0
    errors: list = dataclasses.field(default_factory=list)


async def _drive(base: str, s: _Subject, cs, hz: float = 30.0) -> dict:
    import websockets
    tok = s.link.rsplit("/", 1)[-1]
    api = f"{base}/api/s/{tok}"
    await asyncio.to_thread(_http, f"{api}/consent", {})
    await asyncio.to_thread(_http, f"{api}/instructions", {})
    ws_url = base.replace("http", "ws", 1) + f"/ws/s/{tok}"
    step_changed = asyncio.Event()
    seen_dm, efforts = [], []
    imap = InputMap()
    async with websockets.connect(ws_url, open_timeout=30, ping_interval=None) as ws:
        async def reader():
            async for raw in ws:
                m = json.loads(raw)
                if m.get("type") == "state":
                    s.x = m.get("x") or s.x
                    s.phase = m.get("phase")
                elif m.get("type") == "step_changed":
                    s.phase = None
                    step_changed.set()
        rt = asyncio.create_task(reader())
        try:
            while True:
                st = await asyncio.to_thread(_http, f"{api}/state")
                step = st["step"]
                if step in ("familiarisation", "run"):
                    step_changed.clear()
                    vs = VirtualSubject(s.traits, "NC", cs, PAPER_PARAMS, run_index=s.runs)
                    s.runs += 1
                    await ws.send(json.dumps({"type": "start"}))
                    seq, dm, eff = 0, [], []
                    t_next = time.perf_counter()
                    while not step_changed.is_set():
                        axes = vs.act(s.x, 0.0) if s.phase == "running" else (0.0, 0.0)
                        seq += 1
                        await ws.send(json.dumps({"type": "input", "axes": list(axes),
                                                  "seq": seq}))
                        if s.phase == "running":
                            dm.append(s.x[0])
                            rates = imap.to_rates(axes)   # the rates the loop applies
                            eff.append(abs(float(rates[0])) + abs(float(rates[1])))
                        t_next += 1.0 / hz
                        await asyncio.sleep(max(0.0, t_next - time.perf_counter()))
                    if step == "run" and dm:
                        seen_dm.append(float(np.sqrt(np.mean(np.square(dm)))))
                        efforts.append(float(np.mean(eff)))
                elif step == "questionnaire":
                    items = [QuestionItem(i["id"], i["text"], i["low"], i["high"], i["min"],
                                          i["max"]) for i in st["items"]]
                    # what the subject saw of the condition's runs: its error, its effort
                    rmse = float(np.mean(seen_dm[-2:])) if seen_dm else 0.5
                    effort = float(np.mean(efforts[-2:])) if efforts else 0.07
                    ans = QUESTIONNAIRE.answers(items, rmse=rmse, effort=effort,
                                                leniency=s.leniency, rng=s.rng)
                    await asyncio.to_thread(_http, f"{api}/questionnaire",
                                            {"answers": ans, "notes": "(virtual subject)"})
                elif step == "final":
                    await asyncio.to_thread(_http, f"{api}/final",
                                            {"notes": "(virtual subject)"})
                else:
                    return {"subject": s.code, "runs": s.runs, "step": step}
        finally:
            rt.cancel()


async def _run(base, token, study_id, n, seed, prefix, concurrency):
    rng = np.random.default_rng(seed)
    cohort = draw_cohort(n, rng)
    cs = published_controller_set(PAPER_PARAMS)   # the subject's own (blinded) loop model
    subjects = []
    for i, traits in enumerate(cohort):
        row = await asyncio.to_thread(_http, f"{base}/api/x/studies/{study_id}/subjects",
                                      {"code": f"{prefix}{i + 1:03d}"}, token)
        subjects.append(_Subject(row["code"], row["link"], traits, float(rng.normal()),
                                 np.random.default_rng([seed, i])))
    sem = asyncio.Semaphore(concurrency)

    async def one(s):
        async with sem:
            return await _drive(base, s, cs)
    return await asyncio.gather(*(one(s) for s in subjects), return_exceptions=True)


def run_server_pilot(base: str, *, token: str, n_subjects: int, study_id: int | None = None,
                     seed: int = 0, prefix: str = "S", concurrency: int = 50) -> dict:
    """Drive ``n_subjects`` virtual subjects through the server at ``base``; returns
    ``{"subjects": [...], "errors": [...], "elapsed_s"}``."""
    base = base.rstrip("/")
    if study_id is None:
        studies = _http(f"{base}/api/x/studies", token=token)
        if not studies:
            raise ServerPilotError("the server has no study")
        study_id = studies[-1]["id"]
    t0 = time.perf_counter()
    res = asyncio.run(_run(base, token, study_id, n_subjects, seed, prefix, concurrency))
    done = [r for r in res if isinstance(r, dict)]
    errors = [repr(r) for r in res if not isinstance(r, dict)]
    return {"subjects": done, "errors": errors, "elapsed_s": time.perf_counter() - t0,
            "study_id": study_id}
