"""`refnlos studio` from the command line: prints the URL, serves the page, stops on Ctrl-C; a
busy port is a one-line error; beyond loopback the URL carries the token (printed once), the
Host allow-list takes --allow-host; bad --memory-budget / --token values are one-line errors."""
from __future__ import annotations

import http.client
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

from refnlos.studio.server import is_loopback

ROOT = Path(__file__).resolve().parents[2]


def _studio(*args):
    return subprocess.Popen([sys.executable, "-m", "refnlos", "studio", *args], cwd=str(ROOT),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONPATH=str(ROOT)))


def test_studio_prints_its_url_serves_and_stops_on_ctrl_c():
    p = _studio("Line", "--port", "0")
    try:
        line = p.stdout.readline()
        assert line.startswith("refnlos studio: Line at http://127.0.0.1:"), line
        port = int(line.split("http://127.0.0.1:")[1].split("/")[0])
        c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
        c.request("GET", "/")
        r = c.getresponse()
        assert r.status == 200 and b"studio.js" in r.read()
        c.request("GET", "/static/studio.js")
        assert c.getresponse().status == 200
    finally:
        p.send_signal(signal.SIGINT)
        rc = p.wait(timeout=20)
    assert rc == 0


def test_a_busy_port_is_a_one_line_error():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    port = s.getsockname()[1]
    try:
        p = _studio("Line", "--port", str(port))
        out, err = p.communicate(timeout=60)
    finally:
        s.close()
    assert p.returncode == 2
    assert f"--port {port}" in err and len(err.strip().splitlines()) == 1, err


def test_loopback_names():
    assert all(is_loopback(h) for h in ("127.0.0.1", "localhost", "::1", "127.0.0.2"))
    assert not any(is_loopback(h) for h in ("0.0.0.0", "192.168.1.4", "example.org", "::"))


def test_beyond_loopback_the_url_carries_a_token_printed_once():
    # `--host 0.0.0.0`: the Host allow-list stays on (the machine's names, --allow-host) and
    # every request needs the token, printed once in the URL as Jupyter does.
    p = _studio("Line", "--port", "0", "--host", "0.0.0.0", "--allow-host", "studio.example",
                "--memory-budget", "1GiB")
    try:
        line = p.stdout.readline()
        assert line.startswith("refnlos studio: Line at http://")
        assert "memory budget 1.0 GiB" in line
        url = line.split(" at ", 1)[1].split()[0]
        assert url.count("?token=") == 1
        port = int(url.split("://", 1)[1].split("/")[0].rsplit(":", 1)[1])
        token = url.split("?token=", 1)[1]
        assert len(token) >= 32
        c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
        c.request("GET", "/")
        r = c.getresponse()
        assert r.status == 403 and b"token" in r.read()
        c.request("GET", f"/?token={token}", headers={"Host": f"studio.example:{port}"})
        r = c.getresponse()
        r.read()
        assert r.status == 302 and "HttpOnly" in r.getheader("Set-Cookie")
        c.request("GET", f"/?token={token}", headers={"Host": f"evil.com:{port}"})
        r = c.getresponse()
        assert r.status == 403 and b"Host" in r.read()
    finally:
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=20)
    assert p.returncode == 0
    assert token not in out and "token" in err    # printed once (stdout's first line)


def test_bad_studio_options_are_one_line_errors():
    for args, needle in ((["--memory-budget", "lots"], "--memory-budget"),
                         (["--token", "short"], "--token")):
        p = _studio("Line", "--port", "0", *args)
        out, err = p.communicate(timeout=60)
        assert p.returncode == 2, err
        assert needle in err and len(err.strip().splitlines()) == 1, err
