"""The web app in a real browser (Debian's Chromium through Playwright): a whole blinded
session driven by held keys, the blinding scan, authentication and the run page's view."""
import json
import re
import time
from pathlib import Path

import numpy as np
import pytest

from controllers.loop import COLUMNS
from study import storage as st

from .conftest import TOKEN, api, http


pytestmark = pytest.mark.e2e   # a real server process or a real browser

FORBIDDEN_CODES = re.compile(r"(?<![A-Za-z0-9_])(NC|FISC|LISC|FI|LI)(?![A-Za-z0-9_])")
FORBIDDEN_PHRASES = re.compile(r"non-cooperative|full information|limited information", re.I)


def _viser_client_bytes():
    import viser
    return (Path(viser.__file__).parent / "client" / "build" / "index.html").read_bytes()


def _viser_strings(payload: bytes) -> list:
    """The strings inside one viser frame (16-byte header, zstd msgpack, raw buffers)."""
    import msgspec
    import zstandard
    n_inner = int.from_bytes(payload[:8], "little")
    n_comp = int.from_bytes(payload[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(payload[16:16 + n_comp],
                                                    max_output_size=n_inner)
    out = []

    def walk(o):
        if isinstance(o, str):
            out.append(o)
        elif isinstance(o, dict):
            for k, v in o.items():
                walk(k)
                walk(v)
        elif isinstance(o, (list, tuple)):
            for v in o:
                walk(v)
    walk(msgspec.msgpack.decode(inner))
    return out


class Recorder:
    """Everything the subject's browser receives: HTTP bodies and websocket frames."""

    def __init__(self, context, page):
        self.bodies, self.text_frames, self.viser_frames = [], [], []
        context.on("response", self._response)
        page.on("websocket", self._ws)

    def _response(self, r):
        try:
            self.bodies.append((r.url, r.body()))
        except Exception:  # redirects and aborted requests have no body
            pass

    def count(self, kind: str) -> int:
        return sum(f'"type": "{kind}"' in f or f'"type":"{kind}"' in f for f in self.text_frames)

    def _ws(self, ws):
        def got(payload):
            if isinstance(payload, (bytes, bytearray)):
                self.viser_frames.append(bytes(payload))
            else:
                self.text_frames.append(payload)
        ws.on("framereceived", got)


def wait_js(page, expr: str, timeout: float = 30000):
    """Poll a JS expression with ``page.evaluate`` (Playwright's ``wait_for_function`` builds
    its predicate with eval, which the pages' Content-Security-Policy forbids)."""
    deadline = time.time() + timeout / 1000
    while not page.evaluate(expr):
        assert time.time() < deadline, f"timed out waiting for {expr}"
        page.wait_for_timeout(100)


def _login(browser, server):
    ctx = browser.new_context()
    page = ctx.new_page()
    page.goto(f"{server.url}/login?token={TOKEN}")
    page.wait_for_url("**/dashboard")
    return ctx, page


def _drive_run(page, rec, key: str):
    """Start the run and hold ``key`` through all of it: pressed at the start, released when
    the server's ``step_changed`` frame says the run is over. The frames are watched at the
    network layer, because the page itself may trail the server by seconds while headless
    Chromium renders the view in software."""
    n0 = rec.count("step_changed")
    page.wait_for_selector("#btn-start:not([disabled])", state="visible", timeout=40000)
    page.click("#btn-start")
    page.keyboard.down(key)
    deadline = time.time() + 60
    while rec.count("step_changed") == n0:
        assert time.time() < deadline, "the run did not end"
        page.wait_for_timeout(100)
    page.keyboard.up(key)


@pytest.fixture(scope="module")
def session(server, browser):
    """The experimenter adds a subject in the dashboard; the subject does the whole study."""
    ctx, dash = _login(browser, server)
    dash.fill("#code", "P01")
    dash.fill("#age", "31")
    dash.click("#add button[type=submit]")
    dash.wait_for_selector("#subjects tbody tr a.sl")
    link = dash.get_attribute("#subjects tbody tr a.sl", "href")
    assert link.startswith("/s/")
    sctx = browser.new_context()  # the subject's own browser: no experimenter cookie
    page = sctx.new_page()
    rec = Recorder(sctx, page)
    page.goto(server.url + link)
    page.click("#btn-consent")
    page.click("#btn-instructions")
    _drive_run(page, rec, "ArrowRight")  # familiarisation
    # The server's step says what comes next: a run the protocol repeats (stale input on a
    # loaded machine) is driven again, not taken for the questionnaire.
    token = link.rsplit("/", 1)[-1]
    answered = drives = 0
    while answered < 3:
        drives += 1
        assert drives <= 12, "runs kept being repeated"
        _drive_run(page, rec, "ArrowRight")
        if api(server.url, f"/api/s/{token}/state", token="")["step"] == "questionnaire":
            page.wait_for_selector("#questionnaire.on", timeout=40000)
            for q, v in (("Q1", 7), ("Q2", 5 + answered), ("Q3", 6)):
                page.check(f"input[name={q}][value='{v}']")
            page.fill("#q-notes", f"notes {answered}")
            page.click("#btn-q")
            answered += 1
            wait_js(page, "!document.getElementById('questionnaire').classList.contains('on')")
    page.wait_for_selector("#final.on", timeout=40000)
    page.fill("#f-notes", "done")
    page.click("#btn-final")
    page.wait_for_selector("#done.on", timeout=40000)
    yield {"rec": rec, "dash": dash, "ctx": ctx, "link": link, "page": page}
    sctx.close()
    ctx.close()


def test_database_holds_runs_samples_answers(server, session):
    store = st.open_store(str(server.db))
    subj = st.list_subjects(store=store, study_id=1)[0]
    runs = st.list_runs(store=store, subject_id=subj.id)
    done = [r for r in runs if r.status == "complete"]
    assert len([r for r in done if r.kind == "trial"]) == 6
    assert len([r for r in done if r.kind == "familiarisation"]) == 1
    assert {r.condition for r in done if r.kind == "trial"} == {"NC", "FISC", "LISC"}
    qs = st.list_questionnaires(store=store, study_id=1)
    assert len(qs) == 3 and all(set(q.answers) == {"Q1", "Q2", "Q3"} for q in qs)
    assert st.get_subject(store=store, subject_id=subj.id).final_notes == "done"
    c = {n: i for i, n in enumerate(COLUMNS)}
    moved = []
    for r in done:
        s = st.get_samples(store=store, run_id=r.id)
        assert len(s) == r.n_samples > 40
        held = s[:, c["axis_0"]] == 1.0
        assert held.sum() > 10, "the held key did not reach the loop"
        assert np.all(s[held, c["uh_a"]] == pytest.approx(0.8))
        # The key says "out" (→): the tip moves outward, d_m grows while it is held.
        idx = np.flatnonzero(held[:-1] & held[1:])
        moved.append(np.mean(s[idx + 1, c["d_m"]] - s[idx, c["d_m"]]))
    assert np.mean(moved) > 0 and sum(m > 0 for m in moved) >= 6
    store.close()


def scan_blinding(rec) -> None:
    """Nothing the subject's browser received (HTTP bodies, socket frames, the strings in
    viser's frames) names a condition."""
    viser_html = _viser_client_bytes()
    assert rec.bodies and rec.text_frames and rec.viser_frames
    checked = 0
    for url, body in rec.bodies:
        if "/viewer/" in url:
            # viser's own client bundle, byte-identical for every subject and condition (its
            # compressed payload contains letter pairs like "FI" by chance), with only the
            # app's style that hides viser's overlays added.
            from app.routes.viewer import HIDE_OVERLAYS
            assert not FORBIDDEN_CODES.search(HIDE_OVERLAYS.decode())
            assert body.replace(HIDE_OVERLAYS, b"", 1) == viser_html
            continue
        text = body.decode("utf-8", errors="replace")
        assert not FORBIDDEN_CODES.search(text), (url, FORBIDDEN_CODES.search(text))
        assert not FORBIDDEN_PHRASES.search(text), url
        checked += 1
    for f in rec.text_frames:
        assert not FORBIDDEN_CODES.search(f) and not FORBIDDEN_PHRASES.search(f), f
    n_strings = 0
    for payload in rec.viser_frames:
        for s in _viser_strings(payload):
            n_strings += 1
            assert not FORBIDDEN_CODES.search(s) and not FORBIDDEN_PHRASES.search(s), s
    assert checked >= 10 and n_strings > 50
    labels = [json.loads(f).get("label") for f in rec.text_frames if '"state"' in f]
    assert set(labels) - {None} <= {"Practice", "Controller A", "Controller B", "Controller C"}


def test_blinding_scan(session):
    scan_blinding(session["rec"])


def test_report_downloads_from_dashboard(session, server):
    dash = session["dash"]
    dash.click("#analyze")
    wait_js(dash, "document.getElementById('analysis').textContent.length > 0")
    with dash.expect_download() as dl:
        dash.click("#dl-report")
    path = dl.value.path()
    text = Path(path).read_text()
    assert "<svg" in text and "study report" in text
    assert 'id="synthetic"' not in text       # people, not `lisc pilot`: no banner
    with dash.expect_download() as dl2:
        dash.click("#dl-export")
    import zipfile
    names = zipfile.ZipFile(dl2.value.path()).namelist()
    assert {"runs.csv", "samples.csv", "questionnaires.csv", "subjects.csv", "results.csv",
            "events.csv", "codebook.csv", "design.json", "manifest.sha256", "README.md"} <= set(names)


def _get(url, token=None, method="GET", body=None):
    return http(url, method=method, token=token,
                data=None if body is None else json.dumps(body).encode())


def test_subject_link_reads_only_its_own_session(server, session):
    code, body = _get(server.url + "/api/x/studies", TOKEN, "POST", {"config_toml": ""})
    code, body = _get(server.url + "/api/x/studies/1/subjects", TOKEN, "POST", {"code": "P02"})
    assert code == 200
    other = json.loads(body)["link"].split("/")[-1]
    mine = session["link"].split("/")[-1]
    code, a = _get(f"{server.url}/api/s/{mine}/state")
    code2, b = _get(f"{server.url}/api/s/{other}/state")
    assert json.loads(a)["step"] == "done" and json.loads(b)["step"] == "consent"
    for bad in ("nope", mine[:-2], "../../api/x/studies"):
        code, _ = _get(f"{server.url}/api/s/{bad}/state")
        assert code == 404
    code, _ = _get(f"{server.url}/api/s/{mine}/consent", None, "POST", {})
    assert code == 409  # a finished subject cannot step back
    # the subject's own answers cannot be re-submitted or changed
    code, _ = _get(f"{server.url}/api/s/{mine}/questionnaire", None, "POST",
                   {"answers": {"Q1": 1, "Q2": 1, "Q3": 1}, "notes": ""})
    assert code == 409


@pytest.fixture(scope="module")
def long_server(tmp_path_factory):
    """A server whose practice run lasts 30 s, so the view is caught mid-run even when the
    machine is loaded (headless Chromium renders in software)."""
    from .conftest import Server
    s = Server(tmp_path_factory.mktemp("long"), study_text="familiarisation_s = 30.0\n")
    yield s
    s.stop()


def test_run_page_shows_the_scene(long_server, browser, tmp_path):
    server = long_server
    code, body = _get(server.url + "/api/x/studies/1/subjects", TOKEN, "POST", {"code": "P03"})
    link = json.loads(body)["link"]
    ctx = browser.new_context(viewport={"width": 1280, "height": 900})
    page = ctx.new_page()
    page.goto(server.url + link)
    page.click("#btn-consent")
    page.click("#btn-instructions")
    page.click("#btn-start")
    wait_js(page, "live && live.phase === 'running' && live.t > 0.5", timeout=60000)
    # The HUD overlay is translucent; the property here is what the view itself renders.
    page.evaluate("for (const id of ['overlay']) document.getElementById(id).style.display = 'none'")
    from .test_pages import _scene_shot
    _scene_shot(page, tmp_path / "run.png")
    ctx.close()


def test_second_tab_is_refused(server, browser):
    code, body = _get(server.url + "/api/x/studies/1/subjects", TOKEN, "POST", {"code": "P04"})
    link = json.loads(body)["link"]
    ctx = browser.new_context()
    a = ctx.new_page()
    a.goto(server.url + link)
    a.wait_for_selector("#hud-conn.ok")
    b = ctx.new_page()
    b.goto(server.url + link)
    b.wait_for_selector("#refused.on", timeout=10000)
    assert "another tab" in b.inner_text("#refused")
    ctx.close()


def test_experimenter_routes_refuse_without_token(tmp_path):
    # Its own server: the wrong tokens below slow later wrong attempts from 127.0.0.1 (the
    # login backoff), which must not depend on the order the tests run in.
    from app.main import create_app

    from .conftest import Server
    server = Server(tmp_path, viewer=False)
    try:
        _refuse_without_token(server, create_app)
    finally:
        server.stop()


def _refuse_without_token(server, create_app):
    code, body = _get(server.url + "/api/x/studies/1/subjects", TOKEN, "POST", {"code": "T1"})
    subject_token = json.loads(body)["link"].split("/")[-1]
    paths = []
    for path, ops in create_app().openapi()["paths"].items():
        if path.startswith("/api/x/"):
            for m in ops:
                paths.append((m.upper(), path.replace("{study_id}", "1")
                              .replace("{subject_id}", "1").replace("{run_id}", "1")
                              .replace("{key}", "k")))
    assert len(paths) >= 14
    code, _ = _get(server.url + "/api/x/studies", TOKEN)
    assert code == 200
    for i, (method, path) in enumerate(paths):
        body = {"reason": "x", "k": 0, "code": "Z9"} if method == "POST" else None
        for tok in (None, "wrong-token-wrong-token", subject_token):
            # each route's wrong tokens from their own address: this test is about the
            # 401, not the backoff (test_security's), which made it 34 s
            code, _ = http(server.url + path, method=method, token=tok,
                           data=None if body is None else json.dumps(body).encode(),
                           source=f"127.0.1.{10 + i}")
            assert code == 401, (method, path, tok, code)
    # Brute force is slowed (issue 11 §5), never turned into a lockout of the right token.
    code, body = _get(server.url + "/api/x/studies", "another-wrong-token-value")
    assert code == 401
    code, _ = _get(server.url + "/api/x/studies", TOKEN)
    assert code == 200
