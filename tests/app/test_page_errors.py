"""What a person sees when the server refuses or fails a click (issue 25 §4): every page
calls the server through ``static/common.js``, and its errors are shown on the page in the
server's words — never "[object Object]", a console warning, or a "Starting…" that stays."""
import sqlite3

import pytest

from .conftest import TOKEN, Server, api
from .test_web import wait_js

pytestmark = pytest.mark.e2e   # a real server process and Chromium


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    s = Server(tmp_path_factory.mktemp("page-errors"), viewer=False)
    yield s
    s.stop()


def _subject(srv, code):
    s = api(srv.url, "/api/x/studies/1/subjects", {"code": code})
    return s["link"].split("/")[-1]


def test_a_malformed_login_names_the_field(srv, browser):
    """A 422 (here: a token over 256 characters) said "[object Object]"."""
    page = browser.new_page()
    try:
        page.goto(srv.url + "/login")
        page.fill("#token", "x" * 300)
        page.click("button[type=submit]")
        wait_js(page, "document.getElementById('err').textContent.length > 0")
        text = page.text_content("#err")
        assert text.startswith("token: ") and "256" in text, text
        assert "object" not in text
    finally:
        page.close()


def test_a_refused_click_is_shown_and_the_page_moves_on(srv, browser):
    """The consent was given behind the page's back (another tab): the click's refusal is
    shown in the server's words, and the page shows where the subject really is."""
    tok = _subject(srv, "E1")
    page = browser.new_page()
    try:
        page.goto(f"{srv.url}/s/{tok}")
        page.wait_for_selector("#consent.on")
        # the page refreshes once more when its socket opens: only then is it settled
        wait_js(page, "document.getElementById('hud-conn').textContent === 'connected'")
        api(srv.url, f"/api/s/{tok}/consent", {}, token="")
        page.click("#btn-consent")
        page.wait_for_selector("#instructions.on")
        err = page.text_content("#page-err")
        assert "expected step" in err and "consent" in err, err
        assert page.is_visible("#page-err")
        page.click("#btn-instructions")                 # the next click works: cleared
        page.wait_for_selector("#run.on")
        assert page.text_content("#page-err") == "" and not page.is_visible("#page-err")
    finally:
        page.close()


def test_a_refused_start_gives_the_button_back_with_the_reason(srv, browser):
    """The database is locked by another program when the subject presses Start: the server
    refuses the run; the page said "Starting…" until reloaded."""
    tok = _subject(srv, "E2")
    for step in ("consent", "instructions"):
        api(srv.url, f"/api/s/{tok}/{step}", {}, token="")
    page = browser.new_page()
    lock = sqlite3.connect(str(srv.db), isolation_level=None, timeout=5)
    try:
        page.goto(f"{srv.url}/s/{tok}")
        page.wait_for_selector("#run.on")
        wait_js(page, "!document.getElementById('btn-start').disabled")
        lock.execute("BEGIN EXCLUSIVE")
        page.click("#btn-start")
        assert page.text_content("#ov-text") == "Starting…"
        # the server's busy timeout is 10 s
        wait_js(page, "document.getElementById('ov-text').textContent !== 'Starting…'", 25000)
        assert "cannot start right now" in page.text_content("#ov-text")
        assert page.is_visible("#btn-start")
        lock.execute("ROLLBACK")
        page.click("#btn-start")                        # and now it starts
        wait_js(page, "document.getElementById('hud-time').textContent.endsWith('left')")
    finally:
        if lock.in_transaction:
            lock.execute("ROLLBACK")
        lock.close()
        page.close()


def test_a_failing_dashboard_poll_says_so_and_recovers(srv, browser):
    ctx = browser.new_context()
    page = ctx.new_page()
    try:
        page.goto(f"{srv.url}/login?token={TOKEN}")
        page.wait_for_url("**/dashboard")
        wait_js(page, "document.querySelectorAll('#subjects tbody tr').length > 0", 10000)

        def fail(route):
            route.fulfill(status=500, content_type="application/json",
                          body='{"detail": "the planted failure"}')
        page.route("**/api/x/studies/1/subjects", fail)
        wait_js(page, "document.getElementById('poll-err').textContent.length > 0", 10000)
        assert page.text_content("#poll-err") == "Not up to date: the planted failure"
        page.unroute("**/api/x/studies/1/subjects")
        wait_js(page, "document.getElementById('poll-err').textContent === ''", 10000)
    finally:
        ctx.close()
