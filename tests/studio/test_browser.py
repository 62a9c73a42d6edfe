"""The studio in a real headless browser (Debian's chromium driven by selenium/chromium-driver).

Each test asserts on the data the page itself received (``window.studio``: the last frame's
float32 image and header), not on the server's state.
"""
from __future__ import annotations

import dataclasses
import math
import time

import pytest

from refnlos import api

from studio_helpers import make_driver, wait_for

pytest.importorskip("selenium")


def _seg_dist(p, a, b):
    ax, ay = a
    bx, by = b
    dx, dy = bx - ax, by - ay
    t = max(0.0, min(1.0, ((p[0] - ax) * dx + (p[1] - ay) * dy) / (dx * dx + dy * dy)))
    return math.hypot(p[0] - ax - t * dx, p[1] - ay - t * dy)


@pytest.fixture(scope="module")
def server():
    from refnlos.studio import StudioServer

    bunny = api.load_scene("Bunny")
    bunny = bunny.replace(reconstruction=dataclasses.replace(bunny.reconstruction,
                                                             resolution=(256, 144)))
    srv = StudioServer(bunny, "127.0.0.1", 0).start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def page(server):
    d = make_driver()
    d.get(server.url)
    yield d
    d.quit()


def frame_header(d):
    return d.execute_script("return studio.lastFrame && studio.lastFrame.header")


def wait_frames(d, min_samples=1, seq=None, timeout=60):
    """Wait until the page got a frame of the current edit (``seq``) with enough paths."""
    def ok():
        h = frame_header(d)
        want = d.execute_script("return studio.seq") if seq is None else seq
        return h if h and h["seq"] == want and h["samples"] >= min_samples else None
    return wait_for(ok, timeout, f"a frame with >= {min_samples} paths")


def test_page_loads_the_bunny_and_shows_a_reconstruction(page):
    h = wait_frames(page, min_samples=10_000)
    assert page.execute_script("return studio.scene.name") == "Bunny"
    shape = page.execute_script("return studio.lastFrame.arrays.image.shape")
    assert shape == [144, 256]
    assert page.execute_script("return studio.imageMax()") > 0
    # the brightest voxel the page received lies on the bunny or on its mirror image behind
    # the relay wall (x = 1.2; backprojection of a single capture cannot tell them apart),
    # within 3 voxels (3 x 3.56 m / 256 = 0.042 m) plus the phasor wavelength 0.03 m
    x, y = page.execute_script("return studio.peak()")
    segs = api.load_scene("Bunny").objects
    d_direct = min(_seg_dist((x, y), s.p0, s.p1) for s in segs)
    d_mirror = min(_seg_dist((2 * 1.2 - x, y), s.p0, s.p1) for s in segs)
    assert min(d_direct, d_mirror) < 0.072, (x, y, d_direct, d_mirror)
    # progress as the page shows it
    assert h["total"] == 1_000_000 and h["paths_per_s"] > 0
    assert "paths/s" in page.find_element("id", "stats").text


def test_dragging_a_segment_moves_the_brightest_region(page):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.support.ui import Select

    Select(page.find_element("id", "builtin")).select_by_visible_text("Line")
    wait_for(lambda: page.execute_script("return studio.scene.name") == "Line", 30, "Line")
    page.execute_script("""studio.scene.reconstruction.resolution = [256, 144];""")
    page.find_element("id", "grid")  # the grid menu follows the scene
    page.execute_script("document.getElementById('grid').value = '256x144';"
                        "document.getElementById('grid').dispatchEvent(new Event('change'));")
    wait_frames(page, min_samples=20_000)
    old = page.execute_script("return studio.peak()")
    seg0 = page.execute_script("return studio.scene.objects[0]")
    assert _seg_dist(old, seg0["p0"], seg0["p1"]) < 0.06    # the Line itself, before
    k = page.execute_script("return VIEW.k")                # SVG pixels per metre
    el = page.find_element("css selector", 'line.shape[data-idx="0"]')
    dx_m, dy_m = -0.5, 0.3
    chain = ActionChains(page).move_to_element(el).click_and_hold()
    for _ in range(5):   # a drag in steps, as a hand does
        chain.move_by_offset(round(dx_m * k / 5), round(-dy_m * k / 5))
    chain.release().perform()
    seg1 = page.execute_script("return studio.scene.objects[0]")
    moved = (seg1["p0"][0] - seg0["p0"][0], seg1["p0"][1] - seg0["p0"][1])
    assert abs(moved[0] - dx_m) < 3 / k and abs(moved[1] - dy_m) < 3 / k, moved
    wait_frames(page, min_samples=20_000)
    new = page.execute_script("return studio.peak()")
    # the brightest region follows the segment: close to its new place, far from the old one
    assert _seg_dist(new, seg1["p0"], seg1["p1"]) < 0.06, (old, new, seg1)
    assert _seg_dist(new, seg0["p0"], seg0["p1"]) > 0.3
    # undo puts it back
    page.find_element("id", "undo").click()
    assert page.execute_script("return studio.scene.objects[0]")["p0"] == seg0["p0"]


def test_a_malformed_upload_shows_an_error_and_the_studio_keeps_working(page, tmp_path):
    bad = tmp_path / "broken.toml"
    bad.write_text('name = "x"\n[capture]\ndelta_t_m = -0.003\n')
    seq0 = page.execute_script("return studio.seq")
    page.find_element("id", "upload").send_keys(str(bad))
    err = wait_for(lambda: page.find_element("id", "error-text").text, 30, "the error")
    assert "broken.toml" in err and "capture.delta_t_m" in err
    assert page.find_element("id", "error").is_displayed()
    assert page.execute_script("return studio.scene.name") == "Line"   # scene unchanged
    # still working: an edit (32 SPADs) renders
    page.find_element("xpath", "//*[@id='spad-buttons']/button[text()='32']").click()
    h = wait_frames(page, min_samples=1)
    assert h["seq"] > seq0
    assert page.execute_script("return studio.lastFrame.arrays.H.shape")[0] == 32


def test_editor_operations_reach_the_server(page):
    """Add, material, rotate, delete, undo/redo, SPAD count, gate time, fluence: each edit is
    the scene the server then renders (a frame of that edit, no error)."""
    from selenium.webdriver.support.ui import Select

    js = page.execute_script
    n_err = js("return studio.errors.length")
    n0 = js("return studio.scene.objects.length")
    page.find_element("css selector", "[data-add='circle']").click()
    wait_frames(page)
    assert js("return studio.scene.objects.length") == n0 + 1
    circ = js("return studio.scene.objects[studio.scene.objects.length - 1]")
    assert circ["type"] == "circle" and circ["radius_m"] == 0.1
    Select(page.find_element("id", "mat-type")).select_by_value("dielectric")
    js("const i = document.getElementById('mat-ior'); i.value = '1.3';"
       "i.dispatchEvent(new Event('change'));")
    mat = js("return studio.scene.objects[studio.scene.objects.length-1].material")
    assert mat == {"type": "dielectric", "ior": 1.3}, mat
    wait_frames(page)
    # rotate the Line's segment by 15° about its midpoint (the page's rotation, checked here
    # against the rotation matrix)
    js("studio.sel = 0; refresh();")
    s0 = js("return studio.scene.objects[0]")
    page.find_element("id", "rot-ccw").click()
    s1 = js("return studio.scene.objects[0]")
    cx, cy = (s0["p0"][0] + s0["p1"][0]) / 2, (s0["p0"][1] + s0["p1"][1]) / 2
    a = math.radians(15)
    for k in ("p0", "p1"):
        dx, dy = s0[k][0] - cx, s0[k][1] - cy
        want = (cx + math.cos(a) * dx - math.sin(a) * dy, cy + math.sin(a) * dx + math.cos(a) * dy)
        assert math.dist(want, s1[k]) < 1e-12
    wait_frames(page)
    page.find_element("id", "delete").click()     # deletes the selected segment
    assert js("return studio.scene.objects.length") == n0
    page.find_element("id", "undo").click()
    assert js("return studio.scene.objects[0]") == s1
    page.find_element("id", "redo").click()
    assert js("return studio.scene.objects.length") == n0
    page.find_element("id", "undo").click()
    wait_frames(page)
    # SPADs: 128 rows in the H the page gets
    page.find_element("xpath", "//*[@id='spad-buttons']/button[text()='128']").click()
    wait_frames(page)
    assert js("return studio.lastFrame.arrays.H.shape")[0] == 128
    # a gate-time scrub re-images the running H: same render, time-gated camera
    render = frame_header(page)["render"]
    Select(page.find_element("css selector", "[data-path='reconstruction.camera']")) \
        .select_by_visible_text("time-gated")
    js("const g = document.getElementById('gate'); g.value = 1.5;"
       "g.dispatchEvent(new Event('input'));")
    h = wait_frames(page)
    assert h["render"] == render and h["camera"] == "time-gated"
    assert js("return studio.scene.reconstruction.gate_time_m") == 1.5
    # the fluence view: frames carry a fluence picture of the scene's bounds
    page.find_element("id", "fluence").click()
    wait_for(lambda: js("return !!(studio.lastFrame.arrays.fluence && studio.fluenceURL)"), 60,
             "a fluence picture")
    assert js("return studio.errors.length") == n_err


def test_two_tabs_render_independently_and_closing_one_stops_its_render(page, server):
    first = page.current_window_handle
    before = set(server.sessions)
    page.switch_to.new_window("tab")
    page.get(server.url)
    wait_frames(page, min_samples=1)
    assert page.execute_script("return studio.scene.name") == "Bunny"
    two = set(server.sessions) - before
    assert len(two) == 1
    sid2 = two.pop()
    s2 = server.sessions[sid2]
    page.switch_to.window(first)
    # tab 1 (Line) edits and renders on its own: tab 2's session is not touched
    render2 = s2.render_id
    page.find_element("xpath", "//*[@id='spad-buttons']/button[text()='64']").click()
    wait_frames(page, min_samples=1)
    assert page.execute_script("return studio.lastFrame.arrays.H.shape")[0] == 64
    assert page.execute_script("return studio.scene.name") == "Line"
    assert s2.render_id == render2 and s2.scene.name == "Bunny"
    # close tab 2 mid-render (the Bunny has 1e6 paths to go): its session ends
    page.switch_to.window([w for w in page.window_handles if w != first][0])
    assert s2.alive and frame_header(page)["samples"] < 1_000_000
    page.close()
    page.switch_to.window(first)
    wait_for(lambda: not s2.alive and sid2 not in server.sessions, 20, "tab 2's session to end")
    page.find_element("xpath", "//*[@id='spad-buttons']/button[text()='16']").click()
    wait_frames(page, min_samples=1)   # the server survived: tab 1 still renders
    assert page.execute_script("return studio.lastFrame.arrays.H.shape")[0] == 16


def _slide(page, key, pos):
    """Move the range slider of the field ``key`` (data-path or id) to ``pos`` of 0..1000, as a
    drag ends: an input event, then change."""
    page.execute_script(
        "const r = document.querySelector(`input.slider[data-slider-for='${arguments[0]}']`);"
        "r.value = arguments[1]; r.dispatchEvent(new Event('input'));"
        "r.dispatchEvent(new Event('change'));", key, pos)
    time.sleep(0.15)   # past the 60 ms throttle: the last value has been sent


def test_flatland_controls_sliders_exhaustive_mode_and_emitter_spread(page, server):
    """Flatland's sliders (log and linear maps, checked against the map computed here), the
    exhaustive capture mode and the emitter spread reach the server's session."""
    from selenium.webdriver.support.ui import Select

    js = page.execute_script
    n_err = js("return studio.errors.length")
    page.find_element("xpath", "//*[@id='spad-buttons']/button[text()='16']").click()
    Select(page.find_element("css selector", "[data-path='reconstruction.camera']")) \
        .select_by_visible_text("confocal")   # (the editor test left a time-gated camera)
    wait_frames(page)
    sid = js("return studio.sid")
    # samples: log slider over [1e3, 1e9]; the middle is sqrt(1e3 * 1e9) = 1e6
    _slide(page, "capture.samples", 500)
    assert js("return studio.scene.capture.samples") == 1_000_000
    assert wait_frames(page)["total"] == 1_000_000
    # bounce range: linear [1, 30] for the maximum; its end is 30
    _slide(page, "capture.bounce_max", 1000)
    wait_frames(page)
    assert server.sessions[sid].scene.capture.bounce_max == 30
    # max time captured: log [0.3, 30] m; at 3/4: 0.3 * 100**0.75 = 9.487 -> 9.49 m = N_t * Δt
    _slide(page, "tmax", 750)
    dt = js("return studio.scene.capture.delta_t_m")
    assert js("return studio.scene.capture.n_bins") == round(9.49 / dt)
    h = wait_frames(page)
    cols = js("return studio.lastFrame.arrays.H.shape")[1]
    assert cols * h["H_bins_per_column"] >= round(9.49 / dt) > (cols - 1) * h["H_bins_per_column"]
    # exhaustive capture: H[l, s, t] for 16 laser spots x 16 SPADs, imaged
    Select(page.find_element("css selector", "[data-path='capture.mode']")) \
        .select_by_visible_text("exhaustive")
    wait_frames(page)
    assert server.sessions[sid].capture.H.shape == (16, 16, round(9.49 / dt))
    assert js("return studio.imageMax()") > 0
    # emitter spread (a scene without relay wall): Lenses' beam becomes a cone, spread slider
    page.execute_script("const s = document.getElementById('builtin'); s.value = 'Lenses';"
                        "s.dispatchEvent(new Event('change'));")
    wait_for(lambda: js("return studio.scene.name") == "Lenses", 30, "Lenses")
    Select(page.find_element("css selector", "[data-path='emitters.0.type']")) \
        .select_by_visible_text("cone")
    assert js("return studio.scene.emitters[0].spread_rad") == pytest.approx(0.3 * math.pi)
    _slide(page, "emitters.0.spread_rad", 500)   # linear [0.01, 6.283]: 3.1465 to 3 digits
    wait_frames(page)
    em = server.sessions[sid].scene.emitters[0]
    assert type(em).__name__ == "ConeEmitter" and em.spread_rad == 3.15
    assert js("return studio.errors.length") == n_err, js("return studio.errors")
