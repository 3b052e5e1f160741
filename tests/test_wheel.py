"""A wheel built from the repository, installed into a fresh venv, serves every page (issue
16 §5): the pages are package data, not files found beside a source checkout."""
import json
import os
import shutil
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest


pytestmark = pytest.mark.e2e   # a real server process or a real browser

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "wheel-test-token-0123456789"


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True,
                           check=True).stdout.decode().split("\0")
    for f in filter(None, files):     # the tracked files only: no build/ left from before
        if (ROOT / f).is_file():
            (src / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / f, src / f)
    dist = tmp / "dist"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps",
                    "--no-build-isolation", "-w", str(dist), str(src)], check=True,
                   capture_output=True)
    wheel = next(dist.glob("lisc-*.whl"))
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = venv / "bin" / "python"
    subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index",
                    str(wheel)], check=True, capture_output=True)
    # the dependencies (numpy, fastapi, viser, …) from the test venv, not lisc itself: a
    # plain path entry does not run that venv's .pth files (its editable lisc finder)
    site = next((venv / "lib").glob("python3*/site-packages"))
    deps = [p for p in sys.path if p.endswith("site-packages")]
    (site / "deps.pth").write_text("\n".join(deps) + "\n")
    return tmp, venv


def test_the_installed_package_is_the_wheel(installed):
    tmp, venv = installed
    r = subprocess.run([str(venv / "bin" / "python"), "-c",
                        "import app, study, controllers, app.pages as p; "
                        "print(app.__file__); print(p.STATIC)"],
                       cwd=tmp, capture_output=True, text=True, check=True)
    app_file, static = r.stdout.split()
    assert app_file.startswith(str(venv)) and static.startswith(str(venv))
    assert {f.name for f in Path(static).iterdir()} >= {
        "subject.html", "subject.js", "dashboard.html", "dashboard.js", "login.html",
        "login.js", "socket-worker.js", "style.css"}


def test_the_wheel_serves_every_page(installed):
    tmp, venv = installed
    sock = __import__("socket").socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    vsock = __import__("socket").socket()
    vsock.bind(("127.0.0.1", 0))
    vport = vsock.getsockname()[1]
    vsock.close()
    log = open(tmp / "serve.log", "w")
    p = subprocess.Popen([str(venv / "bin" / "lisc"), "serve", "--port", str(port), "--db",
                          str(tmp / "data" / "lisc.db"), "--viewer-port", str(vport)],
                         cwd=tmp, env={**os.environ, "LISC_TOKEN": TOKEN}, stdout=log,
                         stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.time() + 60
        while True:
            try:
                urllib.request.urlopen(url + "/login", timeout=2)
                break
            except OSError:
                assert p.poll() is None, (tmp / "serve.log").read_text()
                assert time.time() < deadline, "the installed server did not start"
                time.sleep(0.3)

        def get(path, token=None):
            req = urllib.request.Request(url + path, headers={"Authorization":
                                                              f"Bearer {token}"} if token else {})
            try:
                with urllib.request.urlopen(req, timeout=10) as r:
                    return r.status, r.headers.get("content-type", ""), r.read()
            except urllib.error.HTTPError as exc:
                return exc.code, exc.headers.get("content-type", ""), exc.read()
        req = urllib.request.Request(url + "/api/x/studies/1/subjects", method="POST",
                                     data=b'{"code": "W1"}',
                                     headers={"Authorization": f"Bearer {TOKEN}",
                                              "Content-Type": "application/json"})
        link = json.loads(urllib.request.urlopen(req, timeout=10).read())["link"]
        pages = {"/login": "text/html", link: "text/html", "/viewer/": "text/html",
                 "/static/subject.js": "javascript", "/static/dashboard.js": "javascript",
                 "/static/login.js": "javascript", "/static/socket-worker.js": "javascript",
                 "/static/style.css": "text/css", "/static/dashboard.html": "text/html"}
        for path, kind in pages.items():
            code, ctype, body = get(path)
            assert code == 200 and kind in ctype and len(body) > 100, (path, code, ctype)
        code, ctype, body = get("/s/not-a-link")
        assert code == 404 and b"This link does not work" in body
        req = urllib.request.Request(url + f"/login?token={TOKEN}")
        opener = urllib.request.build_opener(urllib.request.HTTPCookieProcessor())
        with opener.open(req, timeout=10) as r:
            assert r.status == 200 and b"dashboard" in r.read()
    finally:
        p.terminate()
        p.wait(15)
        log.close()
