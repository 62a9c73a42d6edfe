"""`refnlos studio` from the command line: prints the URL, serves the page, stops on Ctrl-C; a
busy port is a one-line error."""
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
