"""Issue #35, the studio's part: no file read by any spelling of a path-reading object, the
Host allow-list and the token on every binding, an answer to every message, one memory budget
shared by the tabs, fair turns between tabs, bounded download names, clear errors.

Independent expectations: the probes of the issue (a CSV with a secret row, a FIFO, /dev/zero,
``Host: evil.com:PORT`` with a matching Origin on a 0.0.0.0 binding, ``{"type": [1]}``, a
5000-digit number, a Flatland upload with a 5001-digit ``sample_count``, N_t = 10^7, 10^5
segments, 200 connect/close cycles, a tab at 8192 x 8192, a 100 000-character scene name,
``delta_t_m = 1e-300``), each with the behaviour the issue asks for.
"""
from __future__ import annotations

import base64
import contextlib
import http.client
import json
import os
import socket
import threading
import time

import numpy as np
import pytest

from refnlos import api
from refnlos.studio import StudioServer, decode_frame, scene_to_message
from refnlos.studio.protocol import (MessageError, ServerFileRefused, no_file_access,
                                     parse_message)

ws_client = pytest.importorskip("websockets.sync.client")

SPELLINGS = ["segments-csv", "Segments CSV", " segments_csv", "SEGMENTS_CSV", "segments csv",
             "Segments-Csv\t"]
SECRET = "0.123456789,0.987654321,SECRET-ROW-42,1"


def _rss() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@pytest.fixture
def server_files(tmp_path):
    """A CSV with the header and a secret row, a FIFO nobody writes, and a device file."""
    csv = tmp_path / "secret.csv"
    csv.write_text("x1,y1,x2,y2\n" + SECRET + "\n")
    fifo = tmp_path / "fifo.csv"
    os.mkfifo(fifo)
    return {"csv": str(csv), "fifo": str(fifo), "dev": "/dev/zero"}


def _with_object(obj, name="Line"):
    d = scene_to_message(api.load_scene(name))
    d["objects"].append(obj)
    return json.dumps({"type": "scene", "seq": 1, "scene": d})


def _in_thread(fn, timeout=5.0):
    """Run ``fn`` in a daemon thread: (result or exception, seconds, thread still alive)."""
    out = {}

    def run():
        try:
            out["v"] = fn()
        except BaseException as e:  # noqa: BLE001
            out["v"] = e
    t = threading.Thread(target=run, daemon=True)
    t0 = time.perf_counter()
    t.start()
    t.join(timeout)
    return out.get("v"), time.perf_counter() - t0, t.is_alive()


# --------------------------------------------------------------------------------------------
# 1. No file access, whatever the spelling
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("spelling", SPELLINGS)
@pytest.mark.parametrize("which", ["csv", "fifo", "dev"])
def test_path_reading_objects_are_refused_in_every_spelling(spelling, which, server_files):
    # Before: the loader normalised the type (case, '-', ' ', '_', surrounding space) while
    # the studio only lowercased it: the CSV loaded, its data row came back in the error, the
    # FIFO blocked the thread forever, /dev/zero was read without end.
    path = server_files[which]
    r0 = _rss()
    for raw in (_with_object({"type": spelling, "path": path}),
                json.dumps({"type": "upload", "seq": 1, "filename": "x.toml",
                            "text": f'[[objects]]\ntype = "{spelling}"\npath = "{path}"\n'})):
        v, dt, alive = _in_thread(lambda: parse_message(raw))
        assert not alive, f"{which}: the parse blocked"
        assert isinstance(v, MessageError), v
        msg = str(v)
        assert "reads a file on the server" in msg and "objects[" in msg
        assert "SECRET" not in msg and "0.123456789" not in msg and "\n" not in msg
        assert dt < 2.0
    assert _rss() - r0 < 50 << 20    # nothing of /dev/zero was read


def test_the_scene_build_cannot_open_files(server_files):
    # The second layer: even the loader itself (given a path-reading object directly) opens
    # nothing inside no_file_access: every open is refused before the file is opened, so the
    # FIFO cannot block, /dev/zero cannot be read, and a missing file reads like a present one
    # (no existence oracle).
    from refnlos.scene.toml_io import scene_from_dict

    for path in (server_files["csv"], server_files["fifo"], "/dev/zero", "/etc/passwd",
                 "/no/such/file.csv"):
        def build(path=path):
            with no_file_access():
                return scene_from_dict({"objects": [{"type": "segments_csv", "path": path}]},
                                       source="x")
        v, dt, alive = _in_thread(build)
        assert not alive and dt < 2.0
        assert isinstance(v, ServerFileRefused) and str(v) == \
            "the studio opens no files on the server"
    # plain opens too, in this thread only; other threads are not affected
    with no_file_access():
        with pytest.raises(ServerFileRefused):
            open(server_files["csv"]).read()
        with pytest.raises(ServerFileRefused):
            os.open(server_files["csv"], os.O_RDONLY)
        v, _, _ = _in_thread(lambda: open(server_files["csv"]).read())
        assert SECRET in v
        # the built-in scene files and lazy imports stay readable
        assert api.load_scene("Bunny").name == "Bunny"
    assert open(server_files["csv"]).read().startswith("x1,y1")


def test_every_builtin_opens_and_inline_types_in_every_spelling_load():
    names = parse_message('{"type": "open", "seq": 1, "name": "Line"}')
    assert names["scene"] == api.load_scene("Line")
    out = parse_message(_with_object({"type": "Segment", "p0": [0.1, 0.5], "p1": [0.2, 0.5]}))
    assert out["scene"].objects[-1].p1 == (0.2, 0.5)
    out = parse_message(_with_object({"type": " Polygon ", "points": [[0, 1], [1, 1], [0, 2]]}))
    assert type(out["scene"].objects[-1]).__name__ == "Polygon"


def test_a_fifo_scene_does_not_block_the_server(server_files):
    # Before: 7 worker threads blocked on a FIFO stopped every tab server-wide.
    scene = api.load_scene("Line").with_capture(samples=20_000)
    srv = StudioServer(scene, "127.0.0.1", 0).start()
    try:
        threads0 = threading.active_count()
        with _connect(srv) as ws:
            json.loads(ws.recv(timeout=30))
            for i, sp in enumerate(SPELLINGS * 2):
                ws.send(_with_object({"type": sp, "path": server_files["fifo"]})
                        .replace('"seq": 1', f'"seq": {i + 1}'))
            answers = []
            while len(answers) < len(SPELLINGS) * 2:     # one answer each: an error, or an
                m = json.loads(ws.recv(timeout=10))       # edit superseded by a later one
                if m["type"] in ("error", "ack"):
                    answers.append(m)
            assert answers[-1]["type"] == "error"
            assert all("reads a file on the server" in m["message"] if m["type"] == "error"
                       else m["superseded"] for m in answers)
            assert [m["seq"] for m in answers] == list(range(1, len(SPELLINGS) * 2 + 1))
            ws.send(json.dumps({"type": "open", "seq": 99, "name": "Line"}))
            assert _next(ws, "scene", timeout=20)["seq"] == 99
            h, _ = _next(ws, "frame", timeout=60, pred=lambda f: f[0]["seq"] == 99)
            assert h["samples"] > 0
        # the bounded pools only (engine, parsing, the event loop's executor): no thread is
        # stuck on the FIFO
        from refnlos.studio.server import PARSE_WORKERS
        from refnlos.studio.session import POOL_WORKERS

        assert threading.active_count() <= threads0 + POOL_WORKERS + PARSE_WORKERS + 2
    finally:
        srv.stop()


# --------------------------------------------------------------------------------------------
# 2. Host allow-list on every binding, token beyond loopback
# --------------------------------------------------------------------------------------------

def _connect(srv, origin=None, path="/ws", host=None, **kw):
    """A websocket to the server on 127.0.0.1 whose Host header says ``host`` (default
    127.0.0.1:PORT): a DNS-rebinding page resolves its own name to this machine."""
    host = host or f"127.0.0.1:{srv.port}"
    sock = socket.create_connection(("127.0.0.1", srv.port), timeout=10)
    return ws_client.connect(f"ws://{host}{path}", sock=sock,
                             origin=origin or f"http://{host}", max_size=64 << 20,
                             open_timeout=10, proxy=None, **kw)


def _next(ws, want, timeout=60.0, pred=lambda m: True):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        raw = ws.recv(timeout=max(0.1, timeout - (time.monotonic() - t0)))
        if isinstance(raw, bytes):
            h, arrays = decode_frame(raw)
            if want == "frame" and pred((h, arrays)):
                return h, arrays
        else:
            m = json.loads(raw)
            if m["type"] == want and pred(m):
                return m
    raise AssertionError(f"no {want} message within {timeout} s")


def _handshake_status(port, host, origin, path="/ws", cookie=None) -> int:
    """The status of a raw websocket handshake with these Host and Origin headers."""
    key = base64.b64encode(os.urandom(16)).decode()
    req = (f"GET {path} HTTP/1.1\r\nHost: {host}\r\nUpgrade: websocket\r\n"
           f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
           f"Origin: {origin}\r\n" + (f"Cookie: {cookie}\r\n" if cookie else "") + "\r\n")
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(req.encode())
        data = b""
        while b"\r\n" not in data:
            chunk = s.recv(4096)
            if not chunk:
                break
            data += chunk
    return int(data.split(b" ", 2)[1])


def _get(port, path="/", host=None, headers=None):
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    c.request("GET", path, headers=dict({"Host": host or f"127.0.0.1:{port}"}, **(headers or {})))
    r = c.getresponse()
    body = r.read()
    return r, body


@pytest.fixture(scope="module")
def wide_server():
    """A server bound to every interface (0.0.0.0), with one --allow-host name."""
    scene = api.load_scene("Line").with_capture(samples=20_000)
    srv = StudioServer(scene, "0.0.0.0", 0, allow_hosts=["studio.example.org"]).start()
    yield srv
    srv.stop()


def test_a_foreign_host_is_refused_beyond_loopback(wide_server):
    # Before: bound to 0.0.0.0 the Host check was off and a DNS-rebinding handshake
    # (Host: evil.com:PORT, matching Origin) got the websocket hello.
    port, tok = wide_server.port, wide_server.token
    evil = f"evil.com:{port}"
    assert _handshake_status(port, evil, f"http://{evil}") == 403
    assert _handshake_status(port, evil, f"http://{evil}", path=f"/ws?token={tok}") == 403
    r, body = _get(port, f"/?token={tok}", host=evil)
    assert r.status == 403 and b"Host" in body
    from websockets.exceptions import InvalidStatus

    with pytest.raises(InvalidStatus) as e:
        _connect(wide_server, host=evil, path=f"/ws?token={tok}")
    assert e.value.response.status_code == 403
    # the same request with this server's name and the token gets the hello
    with _connect(wide_server, path=f"/ws?token={tok}") as ws:
        assert json.loads(ws.recv(timeout=30))["type"] == "hello"
    for host in (socket.gethostname(), "studio.example.org", "localhost"):
        h = f"{host}:{port}"
        assert _handshake_status(port, h, f"http://{h}", path=f"/ws?token={tok}") == 101, host


def test_the_token_is_required_beyond_loopback_and_works(wide_server):
    port, tok = wide_server.port, wide_server.token
    assert tok and len(tok) >= 32 and wide_server.url.endswith(f"/?token={tok}")
    me = f"127.0.0.1:{port}"
    # no token, a wrong one: refused (page, static files, downloads, websocket)
    for path in ("/", "/static/studio.js", "/download/x/scene.toml"):
        r, body = _get(port, path)
        assert r.status == 403 and b"token" in body
    r, _ = _get(port, "/?token=" + "x" * len(tok))
    assert r.status == 403
    assert _handshake_status(port, me, f"http://{me}") == 403
    # the printed URL: the token goes into an HttpOnly cookie, out of the address bar
    r, _ = _get(port, f"/?token={tok}")
    assert r.status == 302 and r.getheader("Location") == "/"
    cookie = r.getheader("Set-Cookie")
    assert f"={tok}" in cookie and "HttpOnly" in cookie and "SameSite=Strict" in cookie
    jar = cookie.split(";")[0]
    r, body = _get(port, "/", headers={"Cookie": jar})
    assert r.status == 200 and b"studio.js" in body
    r, _ = _get(port, "/static/studio.js", headers={"Authorization": f"token {tok}"})
    assert r.status == 200
    assert _handshake_status(port, me, f"http://{me}", cookie=jar) == 101
    # a session's downloads with the token
    with _connect(wide_server, additional_headers={"Cookie": jar}) as ws:
        sid = json.loads(ws.recv(timeout=30))["session"]
        r, body = _get(port, f"/download/{sid}/scene.toml", headers={"Cookie": jar})
        assert r.status == 200 and b"[capture]" in body


def test_loopback_keeps_the_host_check_and_needs_no_token():
    srv = StudioServer(api.load_scene("Line"), "127.0.0.1", 0)
    try:
        assert srv.token is None and srv.url == f"http://127.0.0.1:{srv.port}/"
        srv.start()
        r, _ = _get(srv.port, "/")
        assert r.status == 200
        r, _ = _get(srv.port, "/", host=f"evil.com:{srv.port}")
        assert r.status == 403
        # an explicit token is required on loopback too
    finally:
        srv.stop()
    srv = StudioServer(api.load_scene("Line"), "127.0.0.1", 0, token="t" * 24).start()
    try:
        assert _get(srv.port, "/")[0].status == 403
        assert _get(srv.port, "/?token=" + "t" * 24)[0].status == 302
    finally:
        srv.stop()
    with pytest.raises(ValueError, match="--token"):
        StudioServer(api.load_scene("Line"), "127.0.0.1", 0, token="short")


# --------------------------------------------------------------------------------------------
# 3. Every message gets an answer; the handler never dies
# --------------------------------------------------------------------------------------------

def _flatland_upload(sample_count_text):
    from pathlib import Path

    p = Path(__file__).resolve().parents[2] / \
        "scenes/flatland/article_scenes/fig7/Confocal camera.json"
    text = p.read_text(encoding="utf-8-sig").replace('"1000000 light paths"', sample_count_text)
    return json.dumps({"type": "upload", "seq": 5, "filename": "fig7.json", "text": text})


MALFORMED = [
    ('{"type": [1]}', "type"),
    ('{"type": {"a": 1}}', "type"),
    ('{"type": "scene", "seq": ' + "9" * 5000 + ', "scene": {}}', "5000 digits"),
    ('{"type": "view", "fluence": ' + "1" * 5000 + ', "phase": false}', "5000 digits"),
    ('{"type": "view", "fluence": ' + "1" * 5000 + '.5, "phase": false}', "characters"),
    (_flatland_upload('"' + "1" * 5001 + ' light paths"'), "5001 digits"),
    (_flatland_upload("1" * 5001), "5001 digits"),
    ('{"type": "open", "seq": 1, "name": ["Line"]}', "open.name"),
    ('{"type": "open", "seq": 1, "name": {"x": 1}}', "open.name"),
    ('{"type": "upload", "seq": 1, "filename": "a.toml", "text": "n = ' + "7" * 5001 + '"}',
     "5001 digits"),
    ('null', "JSON object"),
    ('"text"', "JSON object"),
    ("[" * 50_000, "nested"),
    ('{"type": "scene", "seq": 1, "scene": {"objects": [{"type": ["segment"]}]}}',
     "objects[0].type"),
    ('{"type": "scene", "seq": 1, "scene": {"objects": {"type": "segment"}}}', "objects"),
]


@pytest.mark.parametrize("raw, needle", MALFORMED)
def test_malformed_messages_are_one_line_errors(raw, needle):
    with pytest.raises(MessageError) as e:
        parse_message(raw)
    assert needle in str(e.value) and "\n" not in str(e.value)
    assert "set_int_max_str_digits" not in str(e.value)


def test_malformed_messages_then_a_valid_one_each_get_an_answer():
    # Before: {"type": [1]} raised TypeError out of the parser and the tab's handler died:
    # no reply to it nor to any later message.
    srv = StudioServer(api.load_scene("Line").with_capture(samples=20_000), "127.0.0.1", 0)
    srv.start()
    try:
        with _connect(srv) as ws:
            json.loads(ws.recv(timeout=30))
            for raw, _ in MALFORMED:
                ws.send(raw)
            ws.send(b"\xff\xfe\x00")
            answers = []
            while len(answers) < len(MALFORMED) + 1:
                raw = ws.recv(timeout=60)
                if isinstance(raw, str):
                    m = json.loads(raw)
                    if m["type"] in ("error", "ack", "scene"):
                        answers.append(m)
            from refnlos.studio.protocol import message_type

            assert answers[-1]["type"] == "error" and "UTF-8" in answers[-1]["message"]
            for (raw, needle), m in zip(MALFORMED, answers):
                if m["type"] == "ack":    # a scene edit superseded by a later one in the queue
                    assert m["superseded"] and message_type(raw) == "scene"
                else:
                    assert m["type"] == "error" and needle in m["message"], (needle, m)
            assert sum(m["type"] == "error" for m in answers) >= len(MALFORMED) - 2
            ws.send(json.dumps({"type": "open", "seq": 7, "name": "Line"}))
            assert _next(ws, "scene", timeout=30)["seq"] == 7
            h, arr = _next(ws, "frame", timeout=60, pred=lambda f: f[0]["seq"] == 7)
            assert h["samples"] > 0 and arr["image"].max() > 0
            # view and stop are acknowledged, superseded edits too
            ws.send('{"type": "view", "fluence": false, "phase": true}')
            assert _next(ws, "ack", timeout=30)["of"] == "view"
            ws.send('{"type": "stop"}')
            assert _next(ws, "ack", timeout=30)["of"] == "stop"
    finally:
        srv.stop()


def test_tab_protocol_answers_each_message_exactly_once():
    from refnlos.studio.server import TabProtocol

    class Stub:
        def __init__(self):
            self.calls = []

        def submit_scene(self, seq, scene, received_at=None):
            self.calls.append(("scene", seq))

        def set_view(self, fluence, phase):
            self.calls.append(("view", fluence, phase))

        def stop(self):
            raise RuntimeError("a bug in the session")   # still answered, handler alive

    replies = []
    tab = TabProtocol(Stub(), replies.append)
    msgs = [raw for raw, _ in MALFORMED] + [
        '{"type": "open", "seq": 3, "name": "Line"}', '{"type": "stop"}',
        '{"type": "view", "fluence": true, "phase": false}', _with_object(
            {"type": "segment", "p0": [0.1, 0.5], "p1": [0.2, 0.5]})]
    for raw in msgs:
        tab.handle(raw)
    tab.handle(msgs[-1], superseded=True)
    assert len(replies) == len(msgs) + 1
    assert [r["type"] for r in replies[len(MALFORMED):]] == ["scene", "error", "ack", "ack",
                                                              "ack"]
    assert replies[len(MALFORMED) + 1]["message"].startswith("message: the server could not")
    assert replies[-1] == {"type": "ack", "seq": 1, "of": "scene", "superseded": True}
    assert tab.session.calls == [("scene", 3), ("view", True, False), ("scene", 1)]


# --------------------------------------------------------------------------------------------
# 4. One memory budget for all tabs, checked before allocating, returned afterwards
# --------------------------------------------------------------------------------------------

def _line_msg(seq, **capture):
    d = scene_to_message(api.load_scene("Line"))
    d["capture"].update(capture)
    d["reconstruction"]["resolution"] = [64, 36]
    return json.dumps({"type": "scene", "seq": seq, "scene": d})


def test_ten_million_bins_are_refused_at_once_and_the_budget_is_shared():
    srv = StudioServer(api.load_scene("Line").with_capture(samples=20_000), "127.0.0.1", 0,
                       memory_budget=400 << 20).start()
    try:
        with _connect(srv) as a:
            json.loads(a.recv(timeout=30))
            _next(a, "frame")
            r0 = _rss()
            # N_t = 10^7 (64 x 10^7 entries: the studio's per-tab H limit) and N_t = 10^6
            # (6.4e7 entries, ~7 GiB planned: the budget): refused before any allocation
            for seq, n_bins, needle in ((1, 10 ** 7, "per tab"), (2, 10 ** 6, "budget")):
                t0 = time.perf_counter()
                a.send(_line_msg(seq, n_bins=n_bins))
                m = _next(a, "error", timeout=30, pred=lambda m, s=seq: m.get("seq") == s)
                assert time.perf_counter() - t0 < 5.0
                assert "memory" in m["message"] and needle in m["message"], m["message"]
                assert "\n" not in m["message"]
            assert "400.0 MiB" in m["message"] and "GiB" in m["message"]
            assert _rss() - r0 < 100 << 20
            # a render of ~230 MiB planned (N_t = 30 000: ~120 bytes per entry of H in all)
            # fits; a second tab's same render does not while the first holds its share, and
            # does once the first has closed
            a.send(_line_msg(3, n_bins=30_000, samples=10 ** 9))
            _next(a, "frame", timeout=60, pred=lambda f: f[0]["seq"] == 3)
            held = srv.budget.used
            assert 150 << 20 < held < 400 << 20, held
            with _connect(srv) as b:
                json.loads(b.recv(timeout=30))
                _next(b, "frame", timeout=60)
                b.send(_line_msg(4, n_bins=30_000, samples=10 ** 9))
                m = _next(b, "error", timeout=30, pred=lambda m: m.get("seq") == 4)
                assert "other tabs hold" in m["message"] and "budget" in m["message"]
                a.close()
                t0 = time.monotonic()
                while srv.budget.used > (100 << 20) and time.monotonic() - t0 < 20:
                    time.sleep(0.05)
                b.send(_line_msg(5, n_bins=30_000, samples=10 ** 9))
                h, arr = _next(b, "frame", timeout=60, pred=lambda f: f[0]["seq"] == 5)
                assert arr["H"].shape[0] == 64
        t0 = time.monotonic()
        while srv.budget.used and time.monotonic() - t0 < 20:
            time.sleep(0.05)
        assert srv.budget.used == 0     # every tab closed: nothing held
    finally:
        srv.stop()


def test_a_hundred_thousand_segments_under_a_memory_cap():
    # Before: a studio scene of 10^5 segments (a 3.6 MB message) got the server OOM-killed.
    # Under a 256 MiB budget it is refused before its set-up (4 KiB per segment planned) and
    # the tab goes on.
    srv = StudioServer(api.load_scene("Line").with_capture(samples=20_000), "127.0.0.1", 0,
                       memory_budget=256 << 20).start()
    try:
        rng = np.random.default_rng(3)
        c = rng.uniform([-1.0, 0.5], [0.5, 2.0], size=(100_000, 2))
        rows = np.concatenate([c, c + rng.uniform(0.005, 0.02, size=(100_000, 2))], axis=1)
        d = scene_to_message(api.load_scene("Line"))
        d["objects"] = [{"type": "segments", "segments": np.round(rows, 5).tolist()}]
        msg = json.dumps({"type": "scene", "seq": 1, "scene": d})
        assert len(msg) > 3_000_000
        with _connect(srv) as ws:
            json.loads(ws.recv(timeout=30))
            _next(ws, "frame")
            r0 = _rss()
            t0 = time.perf_counter()
            ws.send(msg)
            m = _next(ws, "error", timeout=60, pred=lambda m: m.get("seq") == 1)
            assert "100000 segments" in m["message"] and "budget" in m["message"]
            assert time.perf_counter() - t0 < 30
            assert _rss() - r0 < 300 << 20
            ws.send(_line_msg(2))
            h, _ = _next(ws, "frame", timeout=60, pred=lambda f: f[0]["seq"] == 2)
            assert h["samples"] > 0
    finally:
        srv.stop()


def test_memory_is_returned_after_a_finished_render():
    # A render of a 64 x 300 000 H (~1.4 GiB planned) runs to its end in a tab that then
    # closes: the process gives the memory back (RSS within 150 MiB of before), and the
    # budget holds nothing.
    srv = StudioServer(api.load_scene("Line").with_capture(samples=4000), "127.0.0.1", 0,
                       memory_budget=4 << 30).start()
    try:
        with _connect(srv) as ws:    # warm: kernels compiled, caches filled
            json.loads(ws.recv(timeout=30))
            ws.send(_line_msg(1, n_bins=3000, samples=4000))
            _next(ws, "status", timeout=60, pred=lambda m: m["state"] == "done"
                  and m["seq"] == 1)
        time.sleep(0.5)
        r0 = _rss()
        samples, done = [r0], threading.Event()

        def sample():
            while not done.is_set():
                samples.append(_rss())
                time.sleep(0.005)
        threading.Thread(target=sample, daemon=True).start()
        with _connect(srv) as ws:
            json.loads(ws.recv(timeout=30))
            ws.send(_line_msg(1, n_bins=300_000, samples=4000))
            _next(ws, "status", timeout=120, pred=lambda m: m["state"] == "done"
                  and m["seq"] == 1)
            kept = _rss()
        done.set()
        peak = max(samples)
        t0 = time.monotonic()
        while (srv.budget.used or _rss() - r0 > 150 << 20) and time.monotonic() - t0 < 20:
            time.sleep(0.1)
        after = _rss()
        print(f"RSS before {r0 >> 20} MiB, peak {peak >> 20} MiB, render done (capture kept) "
              f"{kept >> 20} MiB, after the tab closed {after >> 20} MiB")
        assert peak - r0 > 150 << 20          # the render did allocate
        assert after - r0 < 150 << 20 and srv.budget.used == 0
    finally:
        srv.stop()


def test_budget_ledger_and_sizes():
    from refnlos.studio.budget import MemoryBudget, StudioMemoryError, parse_size

    b = MemoryBudget(1000)
    assert b.reserve("a", [("x", 600)], "a") == 600
    with pytest.raises(StudioMemoryError, match="other tabs hold 600 B"):
        b.reserve("b", [("y", 500)], "b")
    assert b.held("b") == 0 and b.left_for("b") == 400
    b.reserve("a", [("x", 100)], "a")          # shrinking always fits
    assert b.reserve("b", [("y", 500)], "b") == 500 and b.used == 600
    b.release("a")
    b.release("b")
    assert b.used == 0
    assert parse_size("4GiB") == 4 << 30 and parse_size("512 MB") == 512_000_000
    assert parse_size("2g") == 2_000_000_000
    for bad in ("x", "-1G", "0", "10KiB", "150%"):
        with pytest.raises(ValueError, match="--memory-budget"):
            parse_size(bad)


# --------------------------------------------------------------------------------------------
# 5. Fairness: bounded threads, clean-up of closed tabs, a fresh tab's first frame
# --------------------------------------------------------------------------------------------

def _server_threads() -> int:
    """Threads of this process but the websocket clients' own (recv_events, keepalive)."""
    return sum(1 for t in threading.enumerate()
               if "(recv_events)" not in t.name and "(keepalive)" not in t.name)


def test_two_hundred_connect_close_cycles_leave_no_threads():
    # Before: every tab had a thread, and a closed tab's thread ran its queued first batch:
    # 200 cycles left 413 threads for ~60 s and a fresh tab waited 12.5 s (here, before the
    # fix: 217 threads at most, 176 right after the cycles, a fresh tab's first frame 14.8 s).
    srv = StudioServer(api.load_scene("Bunny"), "127.0.0.1", 0).start()
    try:
        with _connect(srv) as ws:   # warm up (kernels compiled)
            json.loads(ws.recv(timeout=30))
            _next(ws, "frame", timeout=120)
        time.sleep(0.5)
        base = _server_threads()
        t0 = time.perf_counter()
        most = 0
        for burst in range(10):     # 10 bursts of 20 tabs opened together, then closed
            with contextlib.ExitStack() as stack:
                tabs = [stack.enter_context(_connect(srv)) for _ in range(20)]
                for ws in tabs:
                    json.loads(ws.recv(timeout=30))
                if burst % 3 == 0:
                    _next(tabs[0], "frame", timeout=60)
                most = max(most, _server_threads())
            most = max(most, _server_threads())
        cycles_s = time.perf_counter() - t0
        t0 = time.monotonic()
        while srv.sessions and time.monotonic() - t0 < 20:
            time.sleep(0.05)
        settle_s = time.monotonic() - t0
        after = _server_threads()
        t1 = time.perf_counter()
        with _connect(srv) as ws:
            json.loads(ws.recv(timeout=30))
            _next(ws, "frame", timeout=60)
        fresh_s = time.perf_counter() - t1
        print(f"server threads: {base} before, at most {most} during 200 cycles "
              f"({cycles_s:.1f} s), {after} {settle_s:.1f} s after; a fresh tab's first frame "
              f"{fresh_s:.2f} s")
        # bounded whatever the number of tabs: the engine pool (started before), the parse
        # pool and the event loop's default executor (session clean-up)
        from refnlos.studio.server import PARSE_WORKERS

        bound = base + PARSE_WORKERS + min(32, (os.cpu_count() or 1) + 4)
        assert not srv.sessions
        assert most <= bound and after <= bound
        assert srv.pool.threads <= 2
        assert fresh_s < 5.0
    finally:
        srv.stop()


def test_a_fresh_tab_is_not_held_up_by_a_busy_tab():
    # Before: a tab at 8192 x 8192 delayed another tab's first frame from 0.1 s to 14.6 s.
    # Now that grid is refused (the studio's per-tab limit) and the largest one allowed
    # (2048 x 2048, 1e9 paths, never done) only costs a fresh tab a few steps of it.
    import dataclasses

    bunny = api.load_scene("Bunny")
    srv = StudioServer(bunny.replace(reconstruction=dataclasses.replace(
        bunny.reconstruction, resolution=(256, 144))), "127.0.0.1", 0).start()
    try:
        def first_frame_s():
            t0 = time.perf_counter()
            with _connect(srv) as ws:
                json.loads(ws.recv(timeout=30))
                _next(ws, "frame", timeout=120)
            return time.perf_counter() - t0
        first_frame_s()                         # warm up
        idle = min(first_frame_s(), first_frame_s())
        with _connect(srv) as busy:
            hello = json.loads(busy.recv(timeout=30))
            d = hello["scene"]
            d["capture"]["samples"] = 10 ** 9
            d["reconstruction"]["resolution"] = [8192, 8192]
            busy.send(json.dumps({"type": "scene", "seq": 1, "scene": d}))
            m = _next(busy, "error", timeout=30, pred=lambda m: m.get("seq") == 1)
            assert "voxels" in m["message"] and "studio" in m["message"]
            d["reconstruction"]["resolution"] = [2048, 2048]
            busy.send(json.dumps({"type": "view", "fluence": True, "phase": True}))
            busy.send(json.dumps({"type": "scene", "seq": 2, "scene": d}))
            for _ in range(2):
                _next(busy, "frame", timeout=120, pred=lambda f: f[0]["seq"] == 2)
            loaded = [first_frame_s() for _ in range(3)]
            h, _ = _next(busy, "frame", timeout=120, pred=lambda f: f[0]["seq"] == 2)
            assert h["samples"] > 0     # the busy tab went on too
        print(f"a fresh tab's first frame: idle {idle:.2f} s, beside a busy 2048x2048 tab "
              f"{', '.join(f'{x:.2f}' for x in loaded)} s")
        assert np.median(loaded) < idle + 3.0
    finally:
        srv.stop()


def test_the_pool_shares_engine_time_fairly():
    # Two always-busy sessions whose steps cost 10 ms and 100 ms get about the same engine
    # time; a session that becomes ready waits at most about one step of the others.
    from refnlos.studio.session import EnginePool

    pool = EnginePool(workers=1)

    class Fake:
        _count = 0

        def __init__(self, cost):
            Fake._count += 1
            self._order, self._vtime, self._rewake, self._closed = Fake._count, 0.0, False, False
            self._waited = 0.0
            self.cost, self.used, self.first = cost, 0.0, None
            self.t_ready = time.perf_counter()

        def _urgent(self):
            return self.first is None

        def _step(self):
            if self.first is None:
                self.first = time.perf_counter() - self.t_ready
            time.sleep(self.cost)
            self.used += self.cost
            return True

        def _error(self, e):
            raise AssertionError(e)

        def _finish(self):
            pass

    a, b = Fake(0.01), Fake(0.1)
    pool.wake(a)
    pool.wake(b)
    time.sleep(1.5)
    c = Fake(0.01)
    pool.wake(c)
    time.sleep(1.0)
    pool.shutdown()
    time.sleep(0.2)
    assert 0.5 < a.used / b.used < 2.0, (a.used, b.used)
    assert c.first < 0.5, c.first
    assert pool.threads <= 1


# --------------------------------------------------------------------------------------------
# 8. Download names, errors of extreme values
# --------------------------------------------------------------------------------------------

def test_a_long_scene_name_gives_a_short_download_name():
    srv = StudioServer(api.load_scene("Line").with_capture(samples=20_000), "127.0.0.1", 0)
    srv.start()
    try:
        with _connect(srv) as ws:
            hello = json.loads(ws.recv(timeout=30))
            d = hello["scene"]
            d["name"] = "Ω/../" + "n" * 100_000
            ws.send(json.dumps({"type": "scene", "seq": 1, "scene": d}))
            _next(ws, "frame", timeout=60, pred=lambda f: f[0]["seq"] == 1)
            r, body = _get(srv.port, f"/download/{hello['session']}/scene.toml")
            cd = r.getheader("Content-Disposition")
            assert r.status == 200 and len(cd) < 200
            assert cd == 'attachment; filename="' + "n" * 80 + '_scene.toml"'
            assert body.count(b"n" * 1000) > 0   # the scene itself keeps its name
    finally:
        srv.stop()
    from refnlos.studio.server import download_name

    assert download_name("../../etc/passwd", "image.png") == "etc_passwd_image.png"
    assert download_name("..", "capture.h5") == "scene_capture.h5"


def test_a_tiny_time_bin_is_a_field_error_not_a_division_by_zero():
    # Before: delta_t_m = 1e-300 passed and the render failed with "float division by zero"
    # (the engine's 1/Δt is infinite in float32; its own fix is the scene loader's).
    d = scene_to_message(api.load_scene("Line"))
    d["capture"]["delta_t_m"] = 1e-300
    with pytest.raises(MessageError) as e:
        parse_message(json.dumps({"type": "scene", "seq": 1, "scene": d}))
    assert "capture.delta_t_m = 1e-300" in str(e.value) and "division" not in str(e.value)
    # and an arithmetic error the engine raises anyway is shown as the fields to change
    from types import SimpleNamespace

    from refnlos.studio.session import Session

    sent = []
    fake = SimpleNamespace(scene=api.load_scene("Line"), seq=4, _emit_json=sent.append)
    Session._error(fake, ZeroDivisionError("float division by zero"))
    assert sent[0]["seq"] == 4 and "capture.delta_t_m = 0.003" in sent[0]["message"]
    assert "division" not in sent[0]["message"]
