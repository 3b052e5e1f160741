"""nginx in front of the test workers: the configuration ``lisc proxy-config`` renders, on a
free port, run in the foreground by Debian's nginx and stopped at the end.

``make test`` installs Debian's ``nginx-light`` when it is missing; without it the fixtures
fail and say so (a missing proxy is not a skipped test)."""
from __future__ import annotations

import shutil
import socket
import subprocess
import tempfile
import time
from pathlib import Path

from app.proxy import nginx_config

__all__ = ["Nginx", "nginx_binary"]


def nginx_binary() -> str:
    found = shutil.which("nginx") or next((p for p in ("/usr/sbin/nginx",)
                                           if Path(p).is_file()), None)
    if found is None:
        raise RuntimeError("nginx is not installed: `make test` installs Debian's nginx-light; "
                           "or `apt-get install nginx-light`")
    return found


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Nginx:
    """``Nginx(["127.0.0.1:8001", …]).start()``; ``url``; ``stop()``."""

    def __init__(self, workers: list[str]):
        self.prefix = Path(tempfile.mkdtemp(prefix="lisc-nginx-"))
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.conf = self.prefix / "nginx.conf"
        self.conf.write_text(nginx_config(listen=f"127.0.0.1:{self.port}", workers=workers,
                                          prefix=str(self.prefix)))
        self.log = open(self.prefix / "nginx.log", "w")
        self.proc = None

    def start(self) -> "Nginx":
        self.proc = subprocess.Popen([nginx_binary(), "-p", str(self.prefix), "-c",
                                      str(self.conf), "-e", "stderr", "-g", "daemon off;"],
                                     stdout=self.log, stderr=subprocess.STDOUT)
        deadline = time.time() + 15
        while time.time() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"nginx exited: {(self.prefix / 'nginx.log').read_text()}")
            try:
                socket.create_connection(("127.0.0.1", self.port), 0.5).close()
                return self
            except OSError:
                time.sleep(0.1)
        raise RuntimeError("nginx did not start")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self.log.close()
        shutil.rmtree(self.prefix, ignore_errors=True)
