"""Issue 22 in-process: cross-site requests, experimenter sessions, and the data routes
on a study at every stage. Each test failed on the code before issue 22."""
import pytest
from fastapi.testclient import TestClient
from starlette.routing import Route

from app.auth import ExperimenterSessions
from app.config import Settings
from app.main import create_app

TOKEN = "hardening-token-0123456789"
STUDY = 'name = "hardening"\nseed = 5\nfamiliarisation_s = 1.0\nrun_s = 1.0\n'
AUTH = {"Authorization": f"Bearer {TOKEN}"}
EVIL = {"Origin": "http://evil.example"}


@pytest.fixture
def client(tmp_path):
    study = tmp_path / "study.toml"
    study.write_text(STUDY)
    app = create_app(Settings(db=str(tmp_path / "lisc.db"), study=str(study), viewer=False,
                              token=TOKEN, countdown_s=0.0, state_every=1))
    with TestClient(app) as c:
        yield c


def _login(client) -> str:
    r = client.post("/login", json={"token": TOKEN}, headers={"Origin": "http://testserver"})
    assert r.status_code == 200, r.text
    return client.cookies.get("lisc_session")


def _state_changing_paths():
    """Every non-GET route the experimenter's side has, with its ids filled in."""
    from app.routes import experimenter
    out = []
    for r in experimenter.router.routes:
        if not isinstance(r, Route):
            continue
        if not (r.path.startswith("/api/x/") or r.path in ("/login", "/logout")):
            continue
        for m in sorted(r.methods - {"GET", "HEAD"}):
            out.append((m, r.path.replace("{study_id}", "1").replace("{subject_id}", "1")
                        .replace("{run_id}", "1").replace("{replay_id}", "1")))
    return out


def test_every_state_changing_route_refuses_a_foreign_origin(client):
    _login(client)
    _subject = client.post("/api/x/studies/1/subjects", json={"code": "C1"},
                           headers={"Origin": "http://testserver"})
    assert _subject.status_code == 200, _subject.text
    paths = _state_changing_paths()
    assert len(paths) >= 11, paths
    for method, path in paths:
        for bad in (EVIL, {"Origin": "http://testserver:8001"},   # another port, same site
                    {"Origin": "null"},
                    {"Referer": "http://evil.example/form.html"}):
            r = client.request(method, path, json={}, headers=bad)
            assert r.status_code == 403, (method, path, bad, r.status_code)
            assert "cross-site request refused" in r.json()["detail"]
            assert r.headers["X-Content-Type-Options"] == "nosniff"
    # the pause that a foreign form tried to lift is still there
    assert client.post("/api/x/subjects/1/resume", data={"x": "1"},
                       headers={"Origin": "http://127.0.0.1:9"}).status_code == 403


def test_own_origin_and_programs_without_origin_still_work(client):
    _login(client)
    r = client.post("/api/x/studies/1/subjects", json={"code": "O1"},
                    headers={"Origin": "http://testserver"})
    assert r.status_code == 200
    r = client.post("/api/x/studies/1/subjects", json={"code": "O2"},
                    headers={"Referer": "http://testserver/dashboard"})
    assert r.status_code == 200
    # curl or `lisc pilot --server`: no Origin, no Referer, the token as a bearer header
    client.cookies.clear()
    r = client.post("/api/x/studies/1/subjects", json={"code": "O3"}, headers=AUTH)
    assert r.status_code == 200


def test_the_cookie_is_a_session_that_logout_ends(client):
    sid = _login(client)
    assert sid and sid != TOKEN and TOKEN not in sid
    assert client.get("/api/x/studies").status_code == 200
    assert client.get("/dashboard", follow_redirects=False).status_code == 200
    # the token itself is no cookie
    client.cookies.clear()
    client.cookies.set("lisc_session", TOKEN)
    assert client.get("/api/x/studies").status_code == 401
    client.cookies.clear()
    client.cookies.set("lisc_session", sid)
    assert client.post("/logout", headers={"Origin": "http://testserver"}).status_code == 200
    # the same value, replayed after logout, works nowhere
    client.cookies.set("lisc_session", sid)
    assert client.get("/api/x/studies").status_code == 401
    r = client.get("/dashboard", follow_redirects=False)
    assert r.status_code in (302, 307) and r.headers["location"] == "/login"


def test_sessions_expire():
    now = [0.0]
    s = ExperimenterSessions(ttl_s=3600, clock=lambda: now[0])
    a = s.open()
    now[0] = 3599.0
    assert s.valid(a)
    now[0] = 3600.0
    assert not s.valid(a) and len(s) == 0
    b, c = s.open(), s.open()
    assert s.close_all() == 2 and not s.valid(b) and not s.valid(c)
    with pytest.raises(ValueError):
        ExperimenterSessions(ttl_s=0)


def test_every_log_line_is_redacted_whatever_its_arguments():
    """At level debug websockets logs frames as objects (``"> %s", frame``): the filter
    redacts the line they make, not only string arguments; uvicorn's access lines keep
    their arguments for its formatter."""
    import logging
    from app.security import RedactTokens

    class Frame:
        def __str__(self):
            return 'TEXT \'{"type":"viewer","key":"Secr3tViewerKey0123"}\' [50 bytes]'
    rec = logging.LogRecord("websockets.server", logging.DEBUG, __file__, 1, "> %s",
                            (Frame(),), None)
    assert RedactTokens().filter(rec) and "Secr3tViewerKey0123" not in rec.getMessage()
    rec = logging.LogRecord("uvicorn.error", logging.INFO, __file__, 1,
                            '%s - "WebSocket %s" [accepted]',
                            ("127.0.0.1:5", "/ws/s/AbCdEfGhIjKlMnOp"), None)
    RedactTokens().filter(rec)
    assert "AbCdEfGhIjKlMnOp" not in rec.getMessage()
    rec = logging.LogRecord("uvicorn.access", logging.INFO, __file__, 1,
                            '%s - "%s %s HTTP/%s" %d',
                            ("127.0.0.1:5", "GET", "/s/AbCdEfGhIjKlMnOp", "1.1", 200), None)
    RedactTokens().filter(rec)
    assert isinstance(rec.args, tuple) and rec.args[2] == "/s/<redacted>"
