"""Entry points as a newcomer meets them (issue 26 §8, §9): a wrong token, a cut subject
link, a subject ID with a space, and a server whose output advertises only its own port."""
import time
import urllib.error
import urllib.request

import pytest

from .conftest import TOKEN, Server
from .test_web import wait_js   # wait_for_function evaluates a string: the pages' CSP refuses

pytestmark = pytest.mark.e2e   # a real server process and Chromium


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    s = Server(tmp_path_factory.mktemp("entry"))
    yield s
    s.stop()


class _NoRedirect(urllib.request.HTTPRedirectHandler):
    def redirect_request(self, *a, **k):
        return None


def test_the_server_output_names_no_internal_port(srv):
    time.sleep(0.5)
    log = (srv.tmp / "server.log").read_text()
    assert str(srv.port) in log                  # its own address is printed
    assert str(srv.viewer_port) not in log and "Websocket" not in log, log


@pytest.mark.parametrize("path", ["/s/", "/s"])
def test_a_subject_link_without_its_token_is_a_page(srv, path):
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(srv.url + path, timeout=5)
    assert e.value.code == 404
    body = e.value.read().decode()
    assert "This link does not work" in body and '"detail"' not in body


def test_a_wrong_token_in_the_login_link_says_so(srv, browser):
    opener = urllib.request.build_opener(_NoRedirect)
    with pytest.raises(urllib.error.HTTPError) as e:
        opener.open(srv.url + "/login?token=wrong", timeout=10)
    assert e.value.code == 303 and e.value.headers["Location"] == "/login?failed=1"
    page = browser.new_page()
    try:
        page.goto(srv.url + "/login?token=wrong")
        wait_js(page, "document.getElementById('err').textContent.length > 0")
        assert "not this server's" in page.text_content("#err")
        page.fill("#token", "still-wrong")
        page.click("button[type=submit]")
        wait_js(page, "document.getElementById('err').textContent === 'Wrong token.'")
    finally:
        page.close()


def test_a_subject_id_with_a_space_says_which_characters(srv, browser):
    page = browser.new_page()
    try:
        page.goto(f"{srv.url}/login?token={TOKEN}")
        page.wait_for_url("**/dashboard")
        wait_js(page, "!document.querySelector('#add button[type=submit]').disabled",
                timeout=15000)
        page.fill("#code", "P 03")
        page.click("#add button[type=submit]")
        msg = page.eval_on_selector("#code", "e => e.validationMessage")
        assert "letters, digits and . _ - only" in msg, msg
        page.fill("#code", "P03")
        assert page.eval_on_selector("#code", "e => e.checkValidity()")
    finally:
        page.close()
