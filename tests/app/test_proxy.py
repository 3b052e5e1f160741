"""The reverse proxy's configuration (``lisc proxy-config``): what it routes by, what it
refuses to render, and that Debian's nginx accepts it (``nginx -t``)."""
import subprocess

import pytest

from app.cli import main
from app.proxy import ProxyConfigError, nginx_config
from tests.proxy import nginx_binary


def test_the_rendered_config_is_valid_nginx(tmp_path):
    text = nginx_config(listen="127.0.0.1:18000", workers=["127.0.0.1:8001", "10.0.0.2:8001",
                                                           "[::1]:8003"], prefix=str(tmp_path))
    # a subject's page, API, socket and view go by their token; the rest by one fixed key
    assert '"~^/(?:s|api/s|ws/s|v/s)/(?<token>[A-Za-z0-9_-]+)" $token;' in text
    assert "hash $lisc_route consistent;" in text and "default experimenter;" in text
    assert text.count("max_fails=1 fail_timeout=5s;") == 3
    assert "proxy_next_upstream error timeout;" in text
    conf = tmp_path / "nginx.conf"
    conf.write_text(text)
    r = subprocess.run([nginx_binary(), "-t", "-p", str(tmp_path), "-c", str(conf), "-e",
                        "stderr"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0 and "test is successful" in r.stderr, r.stderr


@pytest.mark.parametrize("kw, field", [
    ({"workers": []}, "--worker"),
    ({"workers": ["127.0.0.1"]}, "--worker"),
    ({"workers": ["127.0.0.1:8001; include /etc/passwd"]}, "--worker"),
    ({"workers": ["127.0.0.1:8001", "127.0.0.1:8001"]}, "--worker"),
    ({"listen": "0.0.0.0:99999"}, "--listen"),
    ({"prefix": "relative/dir"}, "--prefix"),
    ({"prefix": "/tmp/a;b"}, "--prefix"),
])
def test_a_value_that_cannot_go_into_the_config_is_named(kw, field):
    args = {"listen": "0.0.0.0:8000", "workers": ["127.0.0.1:8001"], "prefix": "/tmp/p", **kw}
    with pytest.raises(ProxyConfigError, match=f"^{field}:"):
        nginx_config(**args)


def test_the_cli_writes_it_and_names_a_bad_field(tmp_path, capsys):
    out = tmp_path / "lisc-nginx.conf"
    assert main(["proxy-config", "--worker", "127.0.0.1:8001", "--worker", "127.0.0.1:8002",
                 "--prefix", str(tmp_path), "--out", str(out)]) == 0
    assert "server 127.0.0.1:8002 max_fails=1" in out.read_text()
    assert main(["proxy-config", "--worker", "localhost"]) == 2
    assert "--worker: expected host:port" in capsys.readouterr().err


def test_serve_refuses_a_worker_on_an_sqlite_file(tmp_path, capsys):
    assert main(["serve", "--db", str(tmp_path / "x.db"), "--worker", "a"]) == 2
    assert "--worker: workers share a PostgreSQL database" in capsys.readouterr().err
    assert not (tmp_path / "x.db").exists()
    assert main(["serve", "--db", str(tmp_path / "x.db"), "--worker", "a b"]) == 2
    assert "expected 1-40 letters" in capsys.readouterr().err


def test_https_at_the_proxy_is_valid_nginx(tmp_path):
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
                    "-subj", "/CN=localhost", "-keyout", str(key), "-out", str(cert)],
                   check=True, capture_output=True, timeout=60)
    text = nginx_config(listen="0.0.0.0:8443", workers=["127.0.0.1:8001"],
                        prefix=str(tmp_path), tls_cert=str(cert), tls_key=str(key))
    assert "listen 0.0.0.0:8443 ssl;" in text and f"ssl_certificate {cert};" in text
    conf = tmp_path / "nginx.conf"
    conf.write_text(text)
    r = subprocess.run([nginx_binary(), "-t", "-p", str(tmp_path), "-c", str(conf), "-e",
                        "stderr"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    with pytest.raises(ProxyConfigError, match="^--tls-cert: --tls-cert and --tls-key"):
        nginx_config(listen="0.0.0.0:8443", workers=["127.0.0.1:8001"], prefix=str(tmp_path),
                     tls_cert=str(cert))
