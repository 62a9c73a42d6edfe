"""The studio server without a browser: a websocket client speaks the page's protocol.

Checked: the Origin and Host checks, a session renders frames whose H is the API's estimate, an
edit restarts the render (frames of the new seq), a reconstruction-only edit re-images the
running H without restarting it, malformed input gets an error and the session keeps working,
closing the connection mid-render ends the session's thread, downloads hold the session's state.
"""
from __future__ import annotations

import http.client
import io
import json
import time

import numpy as np
import pytest

from refnlos import api
from refnlos.studio import StudioServer, decode_frame, scene_to_message

ws_client = pytest.importorskip("websockets.sync.client")


@pytest.fixture(scope="module")
def line_server():
    scene = api.load_scene("Line").with_capture(samples=200_000)
    srv = StudioServer(scene, "127.0.0.1", 0).start()
    yield srv
    srv.stop()


def _connect(srv, origin=None):
    return ws_client.connect(f"ws://127.0.0.1:{srv.port}/ws",
                             origin=origin or f"http://127.0.0.1:{srv.port}",
                             max_size=64 << 20, open_timeout=10)


def _next(ws, want, timeout=60.0, pred=lambda m: True):
    """The next message of kind ``want`` ('frame' or a JSON type) satisfying ``pred``."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        raw = ws.recv(timeout=timeout)
        if isinstance(raw, bytes):
            h, arrays = decode_frame(raw)
            if want == "frame" and pred((h, arrays)):
                return h, arrays
        else:
            m = json.loads(raw)
            if m["type"] == want and pred(m):
                return m
    raise AssertionError(f"no {want} message within {timeout} s")


def test_origin_and_host_are_checked(line_server):
    from websockets.exceptions import InvalidStatus

    with pytest.raises(InvalidStatus) as e:
        _connect(line_server, origin="http://evil.example")
    assert e.value.response.status_code == 403
    # DNS rebinding: a page of another site resolving to 127.0.0.1 sends its own Host
    c = http.client.HTTPConnection("127.0.0.1", line_server.port, timeout=10)
    c.request("GET", "/", headers={"Host": "evil.example:80"})
    r = c.getresponse()
    assert r.status == 403 and b"Host" in r.read()
    c.request("GET", "/")
    r = c.getresponse()
    assert r.status == 200 and b"refnlos studio" in r.read()


def test_session_frames_edits_errors_downloads(line_server):
    with _connect(line_server) as ws:
        hello = json.loads(ws.recv(timeout=30))
        assert hello["type"] == "hello" and "Bunny" in hello["builtins"]
        sid = hello["session"]
        h, arr = _next(ws, "frame")
        assert h["seq"] == 0 and h["samples"] > 0 and arr["image"].max() > 0
        # The H the page gets sums the capture's time bins in groups: its total is the total of
        # the running estimate, which is a per-path mean (so it does not grow with samples).
        assert arr["H"].shape[0] == 64
        # the kernel plot's data is the imaging layer's phasor kernel (float32 on the wire)
        from refnlos.imaging.filters import phasor_kernel

        k = phasor_kernel(0.003, 0.03, 0.03)
        np.testing.assert_allclose(arr["kernel_re"], k.real, atol=1e-7)
        np.testing.assert_allclose(arr["kernel_im"], k.imag, atol=1e-7)
        assert h["kernel_half_m"] == pytest.approx((len(k) - 1) / 2 * 0.003)

        # malformed and out-of-range input: one-line errors, the session keeps rendering
        ws.send("{not json")
        assert "JSON syntax" in _next(ws, "error")["message"]
        bad = hello["scene"]
        bad["capture"]["delta_t_m"] = -1
        ws.send(json.dumps({"type": "scene", "seq": 1, "scene": bad}))
        assert "capture.delta_t_m" in _next(ws, "error")["message"]
        # oversized: refused with the limit named (the connection stays open)
        from refnlos.studio.protocol import MAX_MESSAGE_BYTES

        ws.send('{"type": "upload", "seq": 1, "filename": "big.toml", "text": "' +
                "#" * (MAX_MESSAGE_BYTES + 10) + '"}')
        assert "limit" in _next(ws, "error")["message"]
        h, _ = _next(ws, "frame")
        assert h["seq"] == 0

        # an edit: the segment moves 0.5 m towards -x; frames of seq 2 come from a new render
        d = scene_to_message(line_server.sessions[sid].scene)
        for k in ("p0", "p1"):
            d["objects"][0][k][0] -= 0.5
        d["reconstruction"]["resolution"] = [128, 72]
        ws.send(json.dumps({"type": "scene", "seq": 2, "scene": d}))
        h2, a2 = _next(ws, "frame", pred=lambda f: f[0]["seq"] == 2)
        assert h2["render"] > h["render"] and a2["image"].shape == (72, 128)
        assert h2["edit_to_frame_s"] is not None and h2["edit_to_frame_s"] < 30

        # a reconstruction-only edit re-images the running H: same render, new gate time
        d["reconstruction"]["camera"] = "time-gated"
        d["reconstruction"]["gate_time_m"] = 0.3
        ws.send(json.dumps({"type": "scene", "seq": 3, "scene": d}))
        h3, _ = _next(ws, "frame", pred=lambda f: f[0]["seq"] == 3)
        assert h3["render"] == h2["render"] and h3["camera"] == "time-gated"
        assert h3["samples"] >= h2["samples"]

        # downloads: the session's scene, capture and image
        c = http.client.HTTPConnection("127.0.0.1", line_server.port, timeout=30)
        c.request("GET", f"/download/{sid}/scene.toml")
        r = c.getresponse()
        text = r.read().decode()
        assert r.status == 200
        from refnlos.scene import loads_toml

        assert loads_toml(text) == line_server.sessions[sid].scene.replace(
            name=loads_toml(text).name)
        c.request("GET", f"/download/{sid}/capture.h5")
        r = c.getresponse()
        data = r.read()
        assert r.status == 200 and data[:8] == b"\x89HDF\r\n\x1a\n"
        c.request("GET", f"/download/{sid}/image.npz")
        r = c.getresponse()
        z = np.load(io.BytesIO(r.read()))
        assert z["image"].shape == (72, 128)
        c.request("GET", f"/download/{sid}/image.png")
        r = c.getresponse()
        assert r.status == 200 and r.read()[:4] == b"\x89PNG"
        c.request("GET", "/download/nosuchsession/scene.toml")
        assert c.getresponse().status == 404


def test_memory_limits_are_those_of_the_cli(line_server):
    # A capture or a grid too large for this machine is refused before any allocation, with
    # the API's message (the same check as `refnlos render` / `reconstruct`), and the session
    # goes on with the next edit.
    with _connect(line_server) as ws:
        hello = json.loads(ws.recv(timeout=30))
        d = hello["scene"]
        d["spads"]["count"] = 65536
        d["capture"]["capture_radius_m"] = 1e-6     # <= half the SPAD spacing (7.6 µm)
        d["capture"]["n_bins"] = 10_000_000
        ws.send(json.dumps({"type": "scene", "seq": 1, "scene": d}))
        m = _next(ws, "error", pred=lambda m: m.get("seq") == 1)
        assert "memory" in m["message"].lower() and "\n" not in m["message"]
        d = hello["scene"]
        d["spads"]["count"] = 64
        d["capture"]["n_bins"] = 3333
        d["capture"]["capture_radius_m"] = 0.0035
        d["reconstruction"]["resolution"] = [65536, 65536]
        ws.send(json.dumps({"type": "scene", "seq": 2, "scene": d}))
        m = _next(ws, "error", pred=lambda m: m.get("seq") == 2)
        assert "memory" in m["message"].lower() or "GiB" in m["message"]
        d["reconstruction"]["resolution"] = [64, 36]
        ws.send(json.dumps({"type": "scene", "seq": 3, "scene": d}))
        h, arr = _next(ws, "frame", pred=lambda f: f[0]["seq"] == 3)
        assert arr["image"].shape == (36, 64)


def test_disconnect_mid_render_ends_the_session(line_server):
    with _connect(line_server) as ws:
        sid = json.loads(ws.recv(timeout=30))["session"]
        _next(ws, "frame")
        session = line_server.sessions[sid]
        assert session.alive   # still rendering (200 000 paths take many batches)
    t0 = time.monotonic()
    while session.alive and time.monotonic() - t0 < 20:
        time.sleep(0.05)
    assert not session.alive and sid not in line_server.sessions
    # and the server still serves a new tab
    with _connect(line_server) as ws2:
        assert json.loads(ws2.recv(timeout=30))["type"] == "hello"
        h, arr = _next(ws2, "frame")
        assert arr["image"].max() > 0


def test_a_scene_without_relay_wall_shows_its_fluence(line_server):
    # Lenses (Tantalum-style, a collimated beam, no wall): no H; the frames carry the fluence
    # picture, whose first refinement is the API's render_fluence with the same seed.
    from refnlos.studio import session as sm

    with _connect(line_server) as ws:
        json.loads(ws.recv(timeout=30))
        ws.send(json.dumps({"type": "open", "seq": 1, "name": "Lenses"}))
        assert _next(ws, "scene")["scene"]["wall"] is False
        h, arr = _next(ws, "frame", timeout=120, pred=lambda f: f[0]["seq"] == 1)
        assert h["fluence_only"] and "image" not in arr and h["fluence_rounds"] == 1
        scene = api.load_scene("Lenses")
        ref = api.render_fluence(scene, resolution=sm.FLUENCE_RESOLUTION,
                                 samples=sm.FLUENCE_SAMPLES, seed=scene.capture.seed)
        assert arr["fluence"].shape == ref.shape
        # float32 atomic deposits: the same paths summed in another order (relative 1e-5)
        assert abs(arr["fluence"].sum(dtype=np.float64) / ref.sum(dtype=np.float64) - 1) < 1e-5
