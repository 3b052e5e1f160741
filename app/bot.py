"""A headless subject: one person's whole session through the subject's HTTP API and
websocket, as their page does it (in the style of oTree's bots: each step ``expect``\\ s
what the page would show, and ``must_fail`` checks that the server refuses a step out of
order).

The same :class:`SubjectBot` drives the app in-process (FastAPI's ``TestClient``:
:class:`InProcess`, the fast test layer) and a real server over the network
(:class:`OverNetwork`, ``lisc pilot --server``). It keeps every text the subject's side
received (HTTP bodies and socket frames) in :attr:`SubjectBot.received`, so a test can
scan a whole session for anything that would unblind the subject.

The steering is a :class:`~study.simulation.virtual_subject.VirtualSubject` that models the
loop as the plain vehicle controller (it cannot know the condition, like a person), sends
its axes 30 times a second with sequence numbers, and answers each questionnaire from what
it saw (its own tracking error and effort) with the calibrated questionnaire model.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import queue
import re
import threading
import time
import urllib.error
import urllib.request
from typing import Iterator, Protocol

import numpy as np

__all__ = ["SubjectBot", "BotError", "expect_ok", "InProcess", "OverNetwork", "Transport", "Socket",
           "condition_names_in", "CONDITION_NAMES"]

#: The words that name a condition (SPEC: nothing the subject receives may contain them).
CONDITION_NAMES = ("NC", "FISC", "LISC", "FI", "LI")
_NAMES = re.compile(r"\b(" + "|".join(CONDITION_NAMES) + r")\b")


def condition_names_in(texts) -> list:
    """Every condition name (as a word) in ``texts``, sorted."""
    return sorted({m for t in texts for m in _NAMES.findall(t)})


class BotError(AssertionError):
    """The server did not do what the subject's page expects (the message says what)."""


def expect_ok(transport: "Transport", method: str, path: str, body=None,
              seen: list | None = None) -> dict:
    """``method path`` through ``transport`` succeeds (2xx): its JSON body; else
    :class:`BotError` with the status and the server's words. ``seen`` collects the body."""
    code, text = transport.request(method, path, body)
    if seen is not None:
        seen.append(text)
    if not 200 <= code < 300:
        raise BotError(f"{method} {path}: expected success, got HTTP {code} {text[:300]}")
    return json.loads(text)


class Socket(Protocol):
    def send(self, text: str) -> None: ...
    def recv(self, timeout: float) -> str | None: ...   # None: nothing within timeout


class Transport(Protocol):
    """How the bot reaches the server: HTTP requests and the subject socket."""
    def request(self, method: str, path: str, body: dict | None = None) -> tuple[int, str]: ...
    def socket(self, path: str) -> contextlib.AbstractContextManager[Socket]: ...


class _Queued:
    """A socket whose frames a reader thread puts in a queue (receive with a timeout)."""

    def __init__(self, send, recv_blocking):
        self._send = send
        self._q: queue.Queue = queue.Queue()
        self._t = threading.Thread(target=self._read, args=(recv_blocking,), daemon=True,
                                   name="lisc-bot-reader")
        self._t.start()

    def _read(self, recv) -> None:
        try:
            while True:
                self._q.put(recv())
        except Exception:          # the socket closed
            self._q.put(None)

    def send(self, text: str) -> None:
        self._send(text)

    def recv(self, timeout: float) -> str | None:
        try:
            msg = self._q.get(timeout=max(0.0, timeout))
        except queue.Empty:
            return None
        if msg is None:
            raise BotError("the server closed the subject's socket")
        return msg


class InProcess:
    """The app in this process, through FastAPI's ``TestClient`` (its lifespan running)."""

    def __init__(self, client):
        self.client = client

    def request(self, method: str, path: str, body: dict | None = None) -> tuple[int, str]:
        r = self.client.request(method, path, json=body)
        return r.status_code, r.text

    @contextlib.contextmanager
    def socket(self, path: str) -> Iterator[Socket]:
        with self.client.websocket_connect(path) as ws:
            yield _Queued(ws.send_text, ws.receive_text)


class OverNetwork:
    """A lisc server at ``base`` (``http://host:port``): urllib for HTTP, ``websockets``'
    threaded client for the socket."""

    def __init__(self, base: str, timeout: float = 30.0, token: str | None = None):
        self.base = base.rstrip("/")
        self.timeout = timeout
        self.token = token        # the experimenter's (a bearer header), for enrolling

    def request(self, method: str, path: str, body: dict | None = None) -> tuple[int, str]:
        req = urllib.request.Request(
            self.base + path, method=method,
            data=None if body is None else json.dumps(body).encode(),
            headers={"Content-Type": "application/json",
                     **({"Authorization": f"Bearer {self.token}"} if self.token else {})})
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as r:
                return r.status, r.read().decode()
        except urllib.error.HTTPError as exc:
            return exc.code, exc.read().decode(errors="replace")
        except urllib.error.URLError as exc:
            raise BotError(f"{self.base}: {exc.reason}") from None

    def redirect(self, path: str) -> tuple[int, str | None]:
        """``(status, Location)`` of a GET, the redirect not followed (an enrolment link)."""
        import http.client
        from urllib.parse import urlsplit
        u = urlsplit(self.base)
        conn = (http.client.HTTPSConnection if u.scheme == "https" else
                http.client.HTTPConnection)(u.hostname, u.port, timeout=self.timeout)
        try:
            conn.request("GET", path)
            r = conn.getresponse()
            r.read()
            return r.status, r.getheader("Location")
        except OSError as exc:
            raise BotError(f"{self.base}: {exc}") from None
        finally:
            conn.close()

    @contextlib.contextmanager
    def socket(self, path: str) -> Iterator[Socket]:
        from websockets.sync.client import connect
        url = self.base.replace("http", "ws", 1) + path
        with connect(url, open_timeout=self.timeout, ping_interval=None) as ws:
            yield _Queued(ws.send, ws.recv)


@dataclasses.dataclass
class DriveResult:
    """What the subject saw of one drive."""
    step: str
    rmse_seen: float | None    # of d_m over the running states, m
    effort: float | None       # mean |rate| the inputs asked for
    notice: str | None         # the page's neutral notice, if the drive ended early
    states: int


class SubjectBot:
    """One virtual subject's session at the link ``token``.

    ``traits`` and ``rng`` make it a :class:`VirtualSubject` of the calibrated cohort;
    ``leniency`` its questionnaire bias. ``hz`` is its input rate; ``max_drive_s`` bounds a
    drive (a server that never ends a run fails the bot, not the test runner).
    """

    def __init__(self, transport: Transport, token: str, *, traits=None, leniency: float = 0.0,
                 rng: np.random.Generator | None = None, hz: float = 30.0,
                 max_drive_s: float = 600.0, code: str = ""):
        from controllers import PAPER_PARAMS, published_controller_set
        from study.simulation.virtual_subject import draw_cohort
        self.t = transport
        self.token = token
        self.code = code
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.traits = traits if traits is not None else draw_cohort(1, self.rng)[0]
        self.leniency = leniency
        self.hz = hz
        self.max_drive_s = max_drive_s
        self._cs = published_controller_set(PAPER_PARAMS)  # its own (blinded) loop model
        self.received: list[str] = []   # every HTTP body and socket frame it got
        self.drives: list[DriveResult] = []
        self.refusals: list[tuple[str, int, str]] = []
        self._seq = 0

    # -- oTree-style checks --------------------------------------------------------------
    def _call(self, method: str, path: str, body=None) -> tuple[int, str]:
        code, text = self.t.request(method, path, body)
        self.received.append(text)
        return code, text

    def expect(self, method: str, path: str, body=None) -> dict:
        """The request succeeds (2xx); its JSON body."""
        return expect_ok(self.t, method, path, body, seen=self.received)

    def must_fail(self, method: str, path: str, body=None, *, status: int = 409) -> str:
        """The server refuses the request with ``status``; its message."""
        code, text = self._call(method, path, body)
        if code != status:
            raise BotError(f"{method} {path}: expected HTTP {status}, got {code} {text[:300]}")
        try:
            detail = json.loads(text).get("detail")
        except (ValueError, AttributeError):
            detail = text
        self.refusals.append((path, code, str(detail)))
        return str(detail)

    def state(self) -> dict:
        return self.expect("GET", f"/api/s/{self.token}/state")

    def expect_step(self, kind: str) -> dict:
        s = self.state()
        if s["step"] != kind:
            raise BotError(f"expected the page at '{kind}', it is at '{s['step']}'")
        return s

    # -- a whole session -------------------------------------------------------------------
    def run_session(self, *, checks: bool = True) -> dict:
        """Consent, instructions, every drive, every questionnaire, the final notes; with
        ``checks``, each step also tries what the server must refuse at that point.
        ``{"subject", "runs", "step"}`` at the end."""
        api = f"/api/s/{self.token}"
        self.expect_step("consent")
        if checks:
            self.must_fail("POST", f"{api}/instructions", {})       # before consent
        self.expect("POST", f"{api}/consent", {})
        if checks:
            self.must_fail("POST", f"{api}/consent", {})            # only once
        self.expect("POST", f"{api}/instructions", {})
        with self.t.socket(f"/ws/s/{self.token}") as ws:
            while True:
                s = self.state()
                step = s["step"]
                if step in ("familiarisation", "run"):
                    if checks and step == "run" and not any(
                            p.endswith("/questionnaire") for p, _, _ in self.refusals):
                        self.must_fail("POST", f"{api}/questionnaire",   # none due yet
                                       {"answers": {}, "notes": ""})
                    self.drives.append(self.drive(ws, step))
                elif step == "questionnaire":
                    self.expect("POST", f"{api}/questionnaire",
                                {"answers": self._answers(s["items"]),
                                 "notes": "(virtual subject)"})
                elif step == "final":
                    self.expect("POST", f"{api}/final", {"notes": "(virtual subject)"})
                else:
                    return {"subject": self.code, "runs": len(self.drives), "step": step}

    def _answers(self, items) -> dict:
        from study.protocol.texts import QuestionItem
        from study.simulation.pilot import QUESTIONNAIRE
        its = [QuestionItem(i["id"], i["text"], i["low"], i["high"], i["min"], i["max"])
               for i in items]
        seen = [d for d in self.drives if d.step == "run" and d.rmse_seen is not None]
        rmse = float(np.mean([d.rmse_seen for d in seen[-2:]])) if seen else 0.5
        effort = float(np.mean([d.effort for d in seen[-2:]])) if seen else 0.07
        return QUESTIONNAIRE.answers(its, rmse=rmse, effort=effort, leniency=self.leniency,
                                     rng=self.rng)

    def drive(self, ws: Socket, step: str) -> DriveResult:
        """Start the drive on the open socket ``ws`` and steer, at :attr:`hz` off the
        frames' rhythm as a page does, until the step moves on; every frame goes to
        :attr:`received`."""
        from controllers import PAPER_PARAMS
        from controllers.human_input import InputMap
        from study.simulation.virtual_subject import VirtualSubject
        vs = VirtualSubject(self.traits, "NC", self._cs, PAPER_PARAMS,
                            run_index=len(self.drives))
        imap = InputMap()
        ws.send(json.dumps({"type": "start"}))
        x, phase, dm, eff, states = [0.0] * 4, None, [], [], 0
        period = 1.0 / self.hz
        t_next = time.monotonic()
        end = t_next + self.max_drive_s
        while True:
            now = time.monotonic()
            if now > end:
                raise BotError(f"the {step} did not end within {self.max_drive_s:g} s")
            msg = ws.recv(max(0.0, t_next - now))
            if msg is not None:
                self.received.append(msg)
                m = json.loads(msg)
                kind = m.get("type")
                if kind == "state":
                    x, phase = m.get("x") or x, m.get("phase")
                    states += 1
                    if phase == "running":
                        dm.append(x[0])
                elif kind == "probe":                 # as the page's socket worker does
                    ws.send('{"type":"ping"}')
                elif kind == "step_changed":
                    rmse = float(np.sqrt(np.mean(np.square(dm)))) if dm else None
                    return DriveResult(step, rmse, float(np.mean(eff)) if eff else None,
                                       m.get("notice"), states)
                elif kind == "refused":
                    raise BotError(f"the socket was refused: {m.get('message')}")
                continue
            t_next += period
            axes = vs.act(x, 0.0) if phase == "running" else (0.0, 0.0)
            if phase == "running":
                rates = imap.to_rates(axes)           # the rates the loop applies
                eff.append(abs(float(rates[0])) + abs(float(rates[1])))
            self._seq += 1
            ws.send(json.dumps({"type": "input", "axes": [float(a) for a in axes],
                                "seq": self._seq}))
