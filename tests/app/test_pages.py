"""The subject's view and the dashboard as people use them (issue 12), in Debian's Chromium:
what is drawn (pixels of screenshots) and what can be clicked, not only the routes."""
import time

import numpy as np
import pytest

from study import storage as st

from . import pixels
from .conftest import TOKEN, Server, api, http
from .test_web import wait_js


pytestmark = pytest.mark.e2e   # a real server process or a real browser

STUDY = """
name = "pages test"
seed = 5
familiarisation_s = 30.0   # room for the screenshots of the view tests, retried under load
run_s = 3.0
trajectories = ["step"]
view = "subject-choice"

[texts]
consent = "Consent text from the config: <b>not markup</b>.\\n\\nA second paragraph."
done = "All done: thank you from the config."
"""


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = Server(tmp_path_factory.mktemp("pages"), study_text=STUDY,
               extra_args=["--countdown", "5"])
    yield s
    s.stop()


def _subject_page(browser, server, code, *, viewport=(1280, 900), init=None):
    s = api(server.url, "/api/x/studies/1/subjects", {"code": code})
    ctx = browser.new_context(viewport={"width": viewport[0], "height": viewport[1]})
    if init:
        ctx.add_init_script(init)
    page = ctx.new_page()
    page.goto(server.url + s["link"])
    return ctx, page, s


def _view_shot(page, path):
    """The view alone: the page's overlay (countdown, pauses) is hidden for it; the slow-view
    notice sits below the view (hiding it would resize the view)."""
    page.evaluate("for (const id of ['overlay']) document.getElementById(id).style.display = 'none'")
    page.locator("#viewer").screenshot(path=str(path))
    page.evaluate("for (const id of ['overlay']) document.getElementById(id).style.display = ''")
    return pixels.load(path)


def _scene_shot(page, path, locator="#viewer", tries=8):
    """A screenshot of the view that shows the whole scene, retried for a few seconds:
    software WebGL under load draws a frame late, and viser's adaptive resolution resizes
    the canvas, which shows blank until the next frame. Fails with the last counts."""
    for i in range(tries):
        img = (_view_shot(page, path) if locator == "#viewer"
               else _shot(page.locator(locator), path))
        try:
            return img, pixels.shows_the_scene(img)
        except AssertionError:
            if i == tries - 1:
                raise
            page.wait_for_timeout(700)


def _shot(locator, path):
    locator.screenshot(path=str(path))
    return pixels.load(path)


def _to_the_drive(page, *, start=True):
    """Consent, instructions, the run page; with ``start``, press Start and wait until the
    drive runs."""
    page.click("#btn-consent")
    page.click("#btn-instructions")
    page.wait_for_selector("#run.on")
    if start:
        wait_js(page, "!document.getElementById('btn-start').disabled", timeout=60000)
        page.click("#btn-start")
        wait_js(page, "live && live.phase === 'running'", timeout=60000)


def _store(server):
    return st.open_store(str(server.db))


def test_both_views_show_the_scene_and_every_switch_is_recorded(server, browser, tmp_path):
    ctx, page, s = _subject_page(browser, server, "V01")
    page.click("#btn-consent")
    page.click("#btn-instructions")
    page.wait_for_selector("#run.on")
    assert page.is_visible("#view-row")        # the study lets the subject choose
    page.click("#btn-start")
    # The countdown already shows where the run starts (it was empty before: issue 12).
    wait_js(page, "live && live.phase === 'countdown'", timeout=60000)
    page.wait_for_timeout(800)
    _scene_shot(page, tmp_path / "countdown.png", tries=5)
    assert page.evaluate("live.phase") == "countdown"   # still counting down
    wait_js(page, "live && live.phase === 'running' && live.t > 1", timeout=60000)
    # the page's own notice stands for viser's toast: shown exactly when the measured frame
    # rate is under 20 fps (it is measured every 2 s)
    page.wait_for_timeout(2100)
    fps, slow = page.evaluate("[fps, !document.getElementById('slow').classList.contains('invisible')]")
    assert fps is not None and slow == (fps < 20), (fps, slow)
    top, _ = _scene_shot(page, tmp_path / "top.png")
    page.click("#chase")
    wait_js(page, "live && live.view === 'chase'")
    page.wait_for_timeout(1500)
    chase, c = _scene_shot(page, tmp_path / "chase.png")
    # a different picture, not the same one: from behind, the road runs up to the horizon
    assert np.abs(top - chase).mean() > 10, c
    # viser's own overlays are hidden in the frame itself
    view = next(f for f in page.frames if "/viewer/" in f.url)
    assert view.evaluate("[...document.querySelectorAll('.mantine-Paper-root, "
                         ".mantine-Notifications-root')].every(e => getComputedStyle(e).display === 'none')")
    page.click("#chase")
    wait_js(page, "live && live.view === 'top'")
    wait_js(page, "document.getElementById('practice-note').offsetParent === null || live === null",
            timeout=60000)
    ctx.close()
    store = _store(server)
    try:
        run = next(r for r in st.list_runs(store=store, subject_id=s["id"]))
        ev = [e for e in st.list_events(store=store, subject_id=s["id"])
              if e.kind == "view_changed"]
        assert [e.detail["view"] for e in ev] == ["chase", "top"]
        samples = st.get_samples(store=store, run_id=run.id)
        view_col = samples[:, st.SAMPLE_COLUMNS.index("view")]
        k_chase, k_top = (e.detail["k"] for e in ev)
        assert (view_col[:k_chase] == 0).all() and (view_col[k_chase:k_top] == 1).all()
        assert (view_col[k_top:] == 0).all() and k_top > k_chase + 10
    finally:
        store.close()


def test_a_small_window_fits_and_shows_the_scene(server, browser, tmp_path):
    """480 × 320 with ?dpr=0.5 (the view at half resolution, for machines without a GPU):
    the run page fits without scrolling and the top-down view still shows everything."""
    s = api(server.url, "/api/x/studies/1/subjects", {"code": "W01"})
    ctx = browser.new_context(viewport={"width": 480, "height": 320})
    page = ctx.new_page()
    page.goto(server.url + s["link"] + "?dpr=0.5")
    page.click("#btn-consent")
    page.click("#btn-instructions")
    page.wait_for_selector("#run.on")
    page.click("#btn-start")
    wait_js(page, "live && live.phase === 'running' && live.t > 1", timeout=60000)
    assert "fixedDpr=0.5" in page.get_attribute("#viewer", "src")
    w, h = page.evaluate("[document.documentElement.scrollWidth, document.documentElement.scrollHeight]")
    assert w <= 480 and h <= 320, (w, h)
    box = page.locator("#viewer").bounding_box()
    assert box["height"] > 150 and box["width"] > 400
    _scene_shot(page, tmp_path / "small.png")
    ctx.close()


def test_meters_move_with_the_keys(server, browser):
    ctx, page, _ = _subject_page(browser, server, "M01")
    page.click("#btn-consent")
    page.click("#btn-instructions")
    page.wait_for_selector("#run.on")
    box = page.locator("#meter0").bounding_box()
    assert box["width"] > 100 and box["height"] > 5    # a real bar, not a 0-wide span
    assert page.locator("#m0").bounding_box()["width"] < 2
    page.keyboard.down("ArrowRight")
    page.wait_for_timeout(200)
    assert page.locator("#m0").bounding_box()["width"] > 0.4 * box["width"]
    assert page.inner_text("#v0") == "1.00"
    page.keyboard.up("ArrowRight")
    page.keyboard.down("ArrowUp")
    page.wait_for_timeout(200)
    assert page.locator("#m0").bounding_box()["width"] < 2
    assert page.locator("#m1").bounding_box()["width"] > 0.4 * box["width"]
    page.keyboard.up("ArrowUp")
    ctx.close()


# A virtual gamepad behind navigator.getGamepads: the test moves its left stick.
GAMEPAD = """
window.__pad = {id: "virtual pad", index: 0, connected: true, mapping: "standard",
                axes: [0, 0, 0, 0], buttons: [], timestamp: 0};
navigator.getGamepads = () => [window.__pad];
"""


def test_gamepad_stick_moves_the_tip_and_the_selector_switches(server, browser, tmp_path):
    ctx, page, s = _subject_page(browser, server, "G01", init=GAMEPAD)
    page.click("#btn-consent")
    page.click("#btn-instructions")
    page.evaluate("window.__pad.axes = [0.8, 0, 0, 0]")
    wait_js(page, "document.getElementById('dev-active').textContent === 'gamepad'")
    assert page.inner_text("#v0") == "0.80"
    page.select_option("#device", "keyboard")     # the selector wins over the pad
    wait_js(page, "document.getElementById('dev-active').textContent === 'keyboard'")
    assert page.inner_text("#v0") == "0.00"
    page.select_option("#device", "gamepad")
    wait_js(page, "document.getElementById('v0').textContent === '0.80'")
    direct0 = api(server.url, "/api/x/ticks")["view_frames_direct"]
    page.click("#btn-start")
    wait_js(page, "live && live.phase === 'running' && live.t > 2", timeout=60000)
    # what the view shows follows the run: the tip drawn out, then back (its poses reach
    # the browser past viser, app.view_frames), each shot while the experimenter pauses the
    # run (so the tip stands still at a known sample)
    def paused_shot(name):
        api(server.url, f"/api/x/subjects/{s['id']}/pause", {"reason": "screenshot"})
        wait_js(page, "live && live.phase === 'paused'", timeout=15000)
        page.wait_for_timeout(500)
        t = page.evaluate("live.t")
        img, _ = _scene_shot(page, tmp_path / name)
        assert page.evaluate("live.t") == t
        return img, t
    out, t_out = paused_shot("out.png")
    page.evaluate("window.__pad.axes = [-0.6, 0, 0, 0]")
    api(server.url, f"/api/x/subjects/{s['id']}/resume", {})
    wait_js(page, f"live && live.phase === 'running' && live.t > {t_out} + 1.5",
            timeout=60000)
    back, t_back = paused_shot("back.png")
    direct = api(server.url, "/api/x/ticks")["view_frames_direct"] - direct0
    api(server.url, f"/api/x/subjects/{s['id']}/abort", {"reason": "test done"})
    ctx.close()
    store = _store(server)
    try:
        run = st.list_runs(store=store, subject_id=s["id"])[0]
        x = st.get_samples(store=store, run_id=run.id)
        a0 = x[:, st.SAMPLE_COLUMNS.index("axis_0")]
        d_m = x[:, st.SAMPLE_COLUMNS.index("d_m")]
        assert np.isclose(a0, 0.8).sum() > 25 and np.isclose(a0, -0.6).sum() > 10
        # the stick moved the tip: outward (d_m up) while pushed, back while pulled
        k = int(np.flatnonzero(np.isclose(a0, -0.6))[0])
        assert d_m[k] > d_m[5] + 0.3 and d_m[-1] < d_m[k]
    finally:
        store.close()
    # the tip drawn where the run had it (top view: 1 m ≈ 24 px; 8 px a metre asserted)
    d_out, d_back = (d_m[min(len(d_m), round(t / 0.04)) - 1] for t in (t_out, t_back))
    moved = np.hypot(*(pixels.centroid(out, "tip", erode=2)
                       - pixels.centroid(back, "tip", erode=2)))
    print(f"tip moved {moved:.1f} px for d_m {d_out:.2f} → {d_back:.2f} m")
    assert d_out - d_back > 0.3 and moved > 8 * (d_out - d_back), (moved, d_out, d_back)
    assert direct > 25 * (t_back - 2), direct    # the view's frames came the direct way


def test_a_whole_session_shows_only_what_is_true_now(server, browser):
    """Config texts, a clean HUD between drives and at the end, the view page cached."""
    ctx, page, s = _subject_page(browser, server, "H01")
    cdp = ctx.new_cdp_session(page)
    cdp.send("Network.enable")
    viewer_ids, got = set(), {}
    cdp.on("Network.requestWillBeSent", lambda e: viewer_ids.add(e["requestId"])
           if "/viewer/" in e["request"]["url"] else None)
    cdp.on("Network.loadingFinished", lambda e: got.__setitem__(e["requestId"],
                                                                e["encodedDataLength"]))
    page.wait_for_selector("#consent-text p")
    paras = page.locator("#consent-text p").all_inner_texts()
    assert paras == ["Consent text from the config: <b>not markup</b>.", "A second paragraph."]
    assert page.inner_text("#hud-time") == "" and not page.is_visible("#hud-progress")
    page.click("#btn-consent")
    page.wait_for_selector("#instructions.on")
    assert "from above" in page.inner_text("#instructions-text")
    page.click("#btn-instructions")
    srcs, drives = [], 0
    deadline = time.time() + 180
    while not page.is_visible("#done"):
        assert time.time() < deadline, "the session did not end"
        if page.is_visible("#run"):
            wait_js(page, "!document.getElementById('btn-start').disabled", timeout=60000)
            assert page.inner_text("#hud-time") == "" and not page.is_visible("#hud-progress")
            page.click("#btn-start")
            wait_js(page, "live && live.phase === 'running'", timeout=60000)
            srcs.append(page.get_attribute("#viewer", "src"))
            assert page.is_visible("#hud-progress") and "left" in page.inner_text("#hud-time")
            wait_js(page, "live === null", timeout=60000)
            drives += 1
            # between drives: no time left, no bar
            wait_js(page, "document.getElementById('hud-time').textContent === ''")
            assert not page.is_visible("#hud-progress")
        elif page.is_visible("#questionnaire"):
            assert page.inner_text("#q-intro") == "Please rate the support you just drove with."
            assert page.inner_text("#hud-time") == "" and not page.is_visible("#hud-progress")
            for q in ("Q1", "Q2", "Q3"):
                page.check(f"input[name={q}][value='5']")
            page.click("#btn-q")
            page.wait_for_timeout(500)
        elif page.is_visible("#final"):
            assert page.inner_text("#hud-time") == "" and not page.is_visible("#hud-progress")
            page.click("#btn-final")
            page.wait_for_timeout(500)
        else:
            page.wait_for_timeout(200)
    assert drives == 4     # practice and one drive per condition
    assert page.inner_text("#done-text") == "All done: thank you from the config."
    assert page.inner_text("#hud-time") == "" and not page.is_visible("#hud-progress")
    ctx.close()
    # one address for the view for the whole session; only the first load transferred it
    assert len(set(srcs)) == 1 and "/v/s/" in srcs[0]
    sizes = [got.get(r, 0) for r in viewer_ids]
    print("viewer page loads (bytes transferred):", sorted(sizes, reverse=True))
    assert len(viewer_ids) >= 2 and sorted(sizes)[-2] < 50_000, sizes


def test_refused_second_tab_and_a_bad_link(server, browser):
    ctx, a, _ = _subject_page(browser, server, "R01")
    a.wait_for_selector("#hud-conn.ok")
    b = ctx.new_page()
    b.goto(a.url)
    b.wait_for_selector("#refused.on", timeout=10000)
    b.wait_for_timeout(1500)
    assert not b.is_visible("#hud-conn")      # no red "reconnecting…" on a refused tab
    bad = ctx.new_page()
    resp = bad.goto(server.url + "/s/not-a-real-link")
    assert resp.status == 404 and "text/html" in resp.headers["content-type"]
    assert "This link does not work" in bad.inner_text("body")
    assert "detail" not in bad.content()
    ctx.close()


def test_default_study_fixes_the_view(tmp_path, browser):
    srv = Server(tmp_path, study_text="familiarisation_s = 8.0\nrun_s = 3.0\n")
    try:
        ctx, page, _ = _subject_page(browser, srv, "D01")
        page.click("#btn-consent")
        page.click("#btn-instructions")
        page.wait_for_selector("#run.on")
        assert not page.is_visible("#view-row")
        page.click("#btn-start")
        wait_js(page, "live && live.phase === 'running'", timeout=60000)
        page.evaluate("document.getElementById('chase').checked = true; "
                      "document.getElementById('chase').dispatchEvent(new Event('change'))")
        page.wait_for_timeout(800)
        assert page.evaluate("live.view") == "top" and page.evaluate("live.view_choice") is False
        ctx.close()
    finally:
        srv.stop()


# -- the dashboard ------------------------------------------------------------------------
def _dashboard(browser, server):
    ctx = browser.new_context(viewport={"width": 1280, "height": 1000})
    page = ctx.new_page()
    page.on("dialog", lambda d: d.accept("a reason from the test"))
    page.goto(f"{server.url}/login?token={TOKEN}")
    page.wait_for_url("**/dashboard")
    return ctx, page


def _row(dash, code):
    return dash.locator("#subjects tbody tr", has_text=code)


def test_dashboard_run_controls_plot_and_form(server, browser, tmp_path):
    ctx, dash = _dashboard(browser, server)
    dash.fill("#code", "C01")
    dash.fill("#age", "40")
    dash.fill("#gender", "f")
    dash.click("#add button[type=submit]")
    wait_js(dash, "[...document.querySelectorAll('#subjects td')].some(td => td.textContent === 'C01')")
    assert (dash.input_value("#code"), dash.input_value("#age"), dash.input_value("#gender")) == ("", "", "")
    row = _row(dash, "C01")
    for cls, enabled in (("w", True), ("p", False), ("r", False), ("a", False), ("rs", False)):
        assert row.locator(f"button.{cls}").is_enabled() is enabled, cls
    sctx = browser.new_context()
    page = sctx.new_page()
    page.goto(server.url + row.locator("a.sl").get_attribute("href"))
    page.click("#btn-consent")
    page.click("#btn-instructions")
    page.click("#btn-start")
    wait_js(page, "live && live.phase === 'running'", timeout=60000)
    page.keyboard.down("ArrowRight")
    dash.wait_for_timeout(2500)   # the table refreshes every 2 s
    row = _row(dash, "C01")
    for cls, enabled in (("p", True), ("r", False), ("a", True), ("rs", True)):
        assert row.locator(f"button.{cls}").is_enabled() is enabled, cls
    row.locator("button.w").click()
    row.locator("button.p").click()           # the dialog gets a reason
    wait_js(page, "live && live.phase === 'paused'")
    dash.wait_for_timeout(2500)
    row = _row(dash, "C01")
    assert row.locator("button.r").is_enabled() and not row.locator("button.p").is_enabled()
    assert "paused: experimenter" in row.inner_text()
    row.locator("button.r").click()
    wait_js(page, "live && live.phase === 'running'", timeout=30000)
    text = dash.inner_text("main")
    for bad in ("null", "undefined", "NaN"):
        assert bad not in text, bad
    assert "Abort" in dash.inner_text("#controls-help") and "Restart" in dash.inner_text("#controls-help")
    legend = dash.inner_text("#legend")
    assert "(m)" in legend and "(rad/s)" in legend
    dash.wait_for_timeout(1000)
    dash.locator("#plot").screenshot(path=str(tmp_path / "plot.png"))
    img = pixels.load(tmp_path / "plot.png")
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    blue = (b > 180) & (r < 100) & (g > 80) & (g < 150)    # d_m's line
    rows = np.flatnonzero(blue.any(axis=1))
    assert blue.sum() > 100, blue.sum()
    # the line stays inside the top panel (its frame is 2 px in; nothing clipped)
    assert rows.min() > 2 and rows.max() < img.shape[0] // 2
    page.keyboard.up("ArrowRight")
    sctx.close()
    ctx.close()


def test_replay_opens_seeks_and_plays(server, browser, tmp_path):
    # a finished run to replay: a scripted subject drives the practice to its end
    ctx, page, s = _subject_page(browser, server, "P01")
    page.click("#btn-consent")
    page.click("#btn-instructions")
    page.click("#btn-start")
    page.keyboard.down("ArrowRight")
    wait_js(page, "live && live.phase === 'running' && live.t > 6", timeout=60000)
    page.keyboard.up("ArrowRight")
    wait_js(page, "live === null", timeout=60000)
    ctx.close()
    dctx, dash = _dashboard(browser, server)
    run = next(r for r in api(server.url, "/api/x/studies/1/runs")
               if r["subject_id"] == s["id"] and r["status"] == "complete")
    wait_js(dash, f"[...document.querySelectorAll('#replay-run option')].some(o => o.value === '{run['id']}')")
    dash.select_option("#replay-run", str(run["id"]))
    dash.click("#replay-open")
    wait_js(dash, "!document.getElementById('replay-play').disabled")
    assert dash.inner_text("#replay-err") == ""
    dash.wait_for_timeout(4000)    # the viewer loads and shows the run's first sample
    start, _ = _scene_shot(dash, tmp_path / "r0.png", "#replay-view")
    # seek: drag the slider to where the arm was furthest out
    n = int(dash.get_attribute("#replay-k", "max"))
    rec = api(server.url, f"/api/x/runs/{run['id']}/samples")
    d_m = np.array(rec["rows"])[:, rec["columns"].index("d_m")]
    k = int(np.argmax(np.abs(d_m)))
    assert abs(d_m[k]) > 0.5 and 0 < k <= n
    dash.evaluate(f"const k = document.getElementById('replay-k'); k.value = {k}; "
                  "k.dispatchEvent(new Event('input'))")
    dash.wait_for_timeout(2500)
    assert dash.inner_text("#replay-err") == ""
    assert dash.inner_text("#replay-t") == f"{k * 0.04:.2f} s"
    later, _ = _scene_shot(dash, tmp_path / "r1.png", "#replay-view")
    # the tip is drawn where the run had it: off its start by d_m (top view: 1 m ≈ 20 px)
    moved = np.hypot(*(pixels.centroid(later, "tip") - pixels.centroid(start, "tip")))
    assert moved > 8 * abs(d_m[k]), (moved, d_m[k])
    # play from the start: the slider runs on by itself
    dash.evaluate("const k = document.getElementById('replay-k'); k.value = 0; "
                  "k.dispatchEvent(new Event('input'))")
    dash.click("#replay-play")
    dash.wait_for_timeout(1500)
    k1 = int(dash.input_value("#replay-k"))
    assert 10 < k1 < n and dash.inner_text("#replay-play") == "Pause", k1
    dash.click("#replay-play")
    k2 = int(dash.input_value("#replay-k"))
    dash.wait_for_timeout(600)
    assert int(dash.input_value("#replay-k")) == k2    # paused
    dctx.close()


def test_viewer_page_is_cacheable(server):
    code, body = http(server.url + "/viewer/")
    assert code == 200 and b"mantine-Notifications-root" in body
    import urllib.request
    r = urllib.request.urlopen(server.url + "/viewer/")
    etag, cc = r.headers["ETag"], r.headers["Cache-Control"]
    assert etag and "max-age=" in cc
    req = urllib.request.Request(server.url + "/viewer/", headers={"If-None-Match": etag})
    try:
        urllib.request.urlopen(req)
        status = 200
    except urllib.error.HTTPError as exc:
        status = exc.code
    assert status == 304


def test_dashboard_withdraw_gives_the_slot_to_the_next_subject(server, browser):
    ctx, dash = _dashboard(browser, server)
    dash.fill("#code", "X01")
    dash.click("#add button[type=submit]")
    wait_js(dash, "[...document.querySelectorAll('#subjects td')].some(td => td.textContent === 'X01')")
    before = {s["code"]: s for s in api(server.url, "/api/x/studies/1/subjects")}
    _row(dash, "X01").locator("button.wd").click()      # the dialog gets a reason
    wait_js(dash, "[...document.querySelectorAll('#subjects tr')].some(tr => "
                  "tr.textContent.includes('X01') && tr.textContent.includes('withdrawn'))")
    row = _row(dash, "X01")
    for cls in ("p", "r", "a", "rs", "wd"):
        assert not row.locator(f"button.{cls}").is_enabled(), cls
    dash.fill("#code", "X02")
    dash.click("#add button[type=submit]")
    wait_js(dash, "[...document.querySelectorAll('#subjects td')].some(td => td.textContent === 'X02')")
    after = {s["code"]: s for s in api(server.url, "/api/x/studies/1/subjects")}
    assert after["X02"]["slot"] == before["X01"]["slot"]
    assert after["X02"]["order"] == before["X01"]["order"]
    # the withdrawn subject's own page ends, and they cannot start a run
    page = ctx.new_page()
    page.goto(server.url + after["X01"]["link"])
    page.wait_for_selector("#done.on")
    code, _ = http(server.url + "/api/x/subjects/%d/withdraw" % after["X01"]["id"],
                   method="POST", data=b'{"reason": "twice"}', token=TOKEN)
    assert code == 409
    ctx.close()


def test_the_subject_is_told_when_a_drive_is_stopped_and_when_withdrawn(server, browser):
    """Issue 26 §2: after Abort or Restart the drive used to vanish and 'Ready when you are'
    came back unexplained; after Withdraw the done page sat under the condition's label."""
    ctx, page, s = _subject_page(browser, server, "N01")
    page.click("#btn-consent")
    page.click("#btn-instructions")
    for action in ("abort", "restart"):
        page.wait_for_selector("#run.on")
        wait_js(page, "!document.getElementById('btn-start').disabled", timeout=60000)
        page.click("#btn-start")
        wait_js(page, "live && ['countdown', 'running'].includes(live.phase)", timeout=60000)
        api(server.url, f"/api/x/subjects/{s['id']}/{action}", {"reason": "test"})
        wait_js(page, "live === null", timeout=30000)
        wait_js(page, "document.getElementById('ov-text').textContent.includes('repeated')")
        text = page.inner_text("#ov-text")
        assert text == "The experimenter stopped this drive. It will be repeated. " \
                       "Ready when you are.", text
        assert page.is_visible("#btn-start")
        for word in ("NC", "FISC", "LISC", "FI ", "LI "):
            assert word not in text
    # through the real route: the restarted attempt records its samples (issue 26 §1)
    from .conftest import wait_written
    wait_written(server.url)
    store = _store(server)
    try:
        runs = st.list_runs(store=store, subject_id=s["id"])
        done = {r.status: r for r in runs}
        for status in ("aborted", "restarted"):
            r = done[status]
            assert r.n_samples == len(st.get_samples(store=store, run_id=r.id)), r
    finally:
        store.close()
    api(server.url, f"/api/x/subjects/{s['id']}/withdraw", {"reason": "test"})
    page.reload()
    page.wait_for_selector("#done.on")
    assert page.inner_text("#hud-label") == "Driving study"
    assert "session has ended" in page.inner_text("#done-text")
    ctx.close()


def test_a_reload_while_the_experimenter_pauses_says_so(server, browser):
    """Issue 26 §5: a reload during the experimenter's pause showed "Loading the view…"
    (the viewer's reason) until Resume."""
    ctx, page, s = _subject_page(browser, server, "PZ1")
    _to_the_drive(page)
    api(server.url, f"/api/x/subjects/{s['id']}/pause", {"reason": "test"})
    wait_js(page, "document.getElementById('ov-text').textContent === 'Paused by the experimenter.'")
    page.reload()
    wait_js(page, "live && live.phase === 'paused'", timeout=15000)
    page.wait_for_timeout(1000)
    assert page.inner_text("#ov-text") == "Paused by the experimenter."
    api(server.url, f"/api/x/subjects/{s['id']}/resume", {})
    wait_js(page, "live && ['countdown', 'running'].includes(live.phase)", timeout=30000)
    api(server.url, f"/api/x/subjects/{s['id']}/abort", {"reason": "end of test"})
    ctx.close()


def test_the_dashboard_fits_its_window_and_plots_u_a_on_its_own_axis(server, browser, tmp_path):
    """Issue 26 §7: the analysis card's first line made the page scroll sideways (1,365 px
    in 1,280); the live plot drew u_a (a few mrad under NC) on the arm rates' ±0.8 axis, so
    the automation's steering looked absent."""
    ctx, dash = _dashboard(browser, server)
    wait_js(dash, "!document.getElementById('analyze').disabled")
    dash.click("#analyze")
    wait_js(dash, "document.getElementById('analysis').textContent.length > 0")
    dash.evaluate("document.getElementById('analysis').textContent += ' ' + 'x'.repeat(400)")
    assert dash.evaluate("document.documentElement.scrollWidth <= window.innerWidth")
    # a synthetic 20 s: u_a of ±5 mrad beside arm rates of ±0.8, read back from the canvas
    # in the same call (the dashboard's own timer redraws the plot)
    url = dash.evaluate("""(() => { const t = [], d_m = [], u_a = [], uh_a = [], uh_alpha = [];
      for (let i = 0; i <= 500; i++) { const s = i * 0.04; t.push(s);
        d_m.push(0.3 * Math.sin(s)); u_a.push(0.005 * Math.sin(2 * s));
        uh_a.push(0.8 * Math.sin(3 * s)); uh_alpha.push(0.4 * Math.cos(3 * s)); }
      drawPlot({t, d_m, u_a, uh_a, uh_alpha});
      return document.getElementById('plot').toDataURL('image/png'); })()""")
    import base64
    png = tmp_path / "plot.png"
    png.write_bytes(base64.b64decode(url.split(",", 1)[1]))
    from PIL import Image
    img = np.asarray(Image.open(png).convert("RGBA"), dtype=int)
    r, g, b, a = (img[..., i] for i in range(4))
    h, w = img.shape[:2]
    # the u_a curve (#222), drawn (the canvas is transparent where nothing is)
    dark = (r < 100) & (g < 100) & (b < 100) & (a > 128)
    dark[int(0.93 * h):, :] = False                      # not the time labels
    rows = np.flatnonzero(dark[:, int(0.07 * w):int(0.97 * w)].any(axis=1))
    assert rows.size, "no u_a curve drawn"
    spread = (rows.max() - rows.min()) / h
    print("u_a curve spans", rows.min(), "to", rows.max(), "of", h, "px")
    # on its own axis it fills most of its third of the plot (before: a flat line)
    assert spread > 0.18, spread
    ctx.close()


def test_the_slow_view_notice_hides_nothing_of_the_view(server, browser):
    """Issue 26 §10: the notice sat over the view's bottom-left corner in every drive."""
    ctx, page, _ = _subject_page(browser, server, "SV1")
    _to_the_drive(page, start=False)
    page.evaluate("document.getElementById('slow').classList.remove('invisible')")
    a, b = page.locator("#slow").bounding_box(), page.locator("#viewwrap").bounding_box()
    assert a["height"] > 0
    overlap_x = min(a["x"] + a["width"], b["x"] + b["width"]) - max(a["x"], b["x"])
    overlap_y = min(a["y"] + a["height"], b["y"] + b["height"]) - max(a["y"], b["y"])
    assert overlap_x <= 0 or overlap_y <= 0, (a, b)
    ctx.close()


def test_a_server_that_stops_mid_drive_shows_a_pause_at_once(tmp_path, browser):
    """Issue 26 §3: the scene froze with "0:13 left" and only the header badge said
    "reconnecting…"."""
    srv = Server(tmp_path, study_text="familiarisation_s = 30.0\nrun_s = 3.0\n")
    try:
        ctx, page, _ = _subject_page(browser, srv, "K01")
        _to_the_drive(page)
    finally:
        srv.stop()
    t0 = time.time()
    wait_js(page, "document.getElementById('ov-text').textContent.startsWith('Connection lost')",
            timeout=5000)
    print(f"overlay after {time.time() - t0:.2f} s")
    assert time.time() - t0 < 2.0
    assert page.is_visible("#overlay") and page.inner_text("#hud-time") == ""
    ctx.close()


def test_the_view_loads_without_a_content_security_error(server, browser):
    """Issue 26 §10: viser's client threw "Evaluating a string as JavaScript violates the
    following Content Security Policy directive … 'unsafe-eval'" at every load of the view.
    The view's frame allows it; the subject's own page still does not."""
    errors = []
    ctx, page, subj = _subject_page(browser, server, "CSP1")
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" and
            "Content Security" in m.text else None)
    _to_the_drive(page)
    page.wait_for_timeout(2000)
    assert not [e for e in errors if "Content Security" in e or "unsafe-eval" in e], errors
    code, _ = http(server.url + "/static/subject.js")
    assert code == 200
    import urllib.request
    with urllib.request.urlopen(page.url, timeout=10) as r:
        csp = r.headers["Content-Security-Policy"]
    assert "unsafe-eval" not in csp.replace("wasm-unsafe-eval", "")
    api(server.url, f"/api/x/subjects/{subj['id']}/abort", {"reason": "end of test"})
    ctx.close()
