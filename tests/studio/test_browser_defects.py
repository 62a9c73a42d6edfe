"""Issue #34's studio defects, each reproduced in the real headless Chromium (Debian's chromium
driven by selenium + chromium-driver) the way a user meets it, with the behaviour the issue asks
for. Every test loads a fresh tab (a new session) of one server started on the Line.

The assertions read what the page shows (element texts and classes, ``window.studio``: the last
frame's header and float32 arrays, the page's scene) and, where the issue is about what the
server renders, the server's session. Timings have generous bounds (a shared 2-core machine);
the benchmark (``benchmarks/bench_studio.py``) measures them.
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import pytest


from studio_helpers import browser, line_server, wait_for

pytest.importorskip("selenium")

# the blocks of an image behind the relay wall each warn (the studio hides it; pytest shows it)
pytestmark = pytest.mark.filterwarnings("ignore:extent. the grid")

ROOT = Path(__file__).resolve().parents[2]


# the Line server and the browser of studio_helpers (shared with the other browser tests)
server, driver = line_server, browser


@pytest.fixture
def page(driver, server):
    """A fresh tab of the server (a new session), its first frame received."""
    driver.get(server.url)
    wait_for(lambda: driver.execute_script(
        "return !!(window.studio && studio.lastFrame && studio.lastFrame.header.seq === "
        "studio.seq)"), 60, "the first frame")
    return driver


def js(d, code, *args):
    return d.execute_script(code, *args)


def header(d):
    return js(d, "return studio.lastFrame && studio.lastFrame.header")


def wait_frame(d, pred=None, timeout=60, what="a frame of the current edit"):
    """The header of a frame of the page's current edit (``studio.seq``) passing ``pred``."""
    def ok():
        h, seq = js(d, "return [studio.lastFrame && studio.lastFrame.header, studio.seq]")
        return h if h and h["seq"] == seq and (pred is None or pred(h)) else None
    return wait_for(ok, timeout, what)


def set_field(d, selector, value):
    """Type ``value`` into a form field and commit it (a change event), as a user does."""
    js(d, "const e = document.querySelector(arguments[0]); e.focus(); e.value = arguments[1];"
          "e.dispatchEvent(new Event('input')); e.dispatchEvent(new Event('change')); e.blur();",
       selector, str(value))


def choose(d, selector, value):
    """Pick ``value`` in a menu (as a user does: the menu changes, a change event)."""
    ok = js(d, "const s = document.querySelector(arguments[0]);"
               "if (![...s.options].some((o) => o.value === arguments[1])) return false;"
               "s.value = arguments[1]; s.dispatchEvent(new Event('change')); return true;",
            selector, value)
    assert ok, f"{selector} has no option {value!r}"


def status_text(d):
    """Everything the page's status line shows (the connection and the render state)."""
    return js(d, "return [...document.querySelectorAll('#conn, #state')]"
                 ".map((e) => e.textContent).join(' | ')")


def shown(d, selector):
    els = d.find_elements("css selector", selector)
    return bool(els) and els[0].is_displayed()


def session_of(d, server):
    return server.sessions[js(d, "return studio.sid")]


def open_builtin(d, name):
    js(d, "const s = document.getElementById('builtin'); s.value = arguments[0];"
          "s.dispatchEvent(new Event('change'));", name)
    wait_for(lambda: js(d, "return studio.scene.name") == name, 30, name)


# -------------------------------------------------------------------------------------- 1
def test_1_estimator_menu_shows_auto_at_load_and_can_go_back_to_it(page, server):
    sel = "select[data-path='capture.estimator']"
    value, index, text = js(page, "const s = document.querySelector(arguments[0]);"
                                  "return [s.value, s.selectedIndex, s.selectedIndex >= 0 ? "
                                  "s.options[s.selectedIndex].text : null]", sel)
    assert page.execute_script("return studio.scene.capture.estimator") == "auto"
    assert value == "auto" and index >= 0 and text.startswith("auto"), (value, index, text)
    choose(page, sel, "connect")
    wait_frame(page)
    assert session_of(page, server).scene.capture.estimator == "connect"
    choose(page, sel, "auto")            # and back: the default is one of the choices
    wait_frame(page)
    assert session_of(page, server).scene.capture.estimator == "auto"


# -------------------------------------------------------------------------------------- 2
def test_2_steady_state_is_coarsened_cancellable_and_shows_that_it_runs(page, server,
                                                                        monkeypatch):
    from refnlos.studio import session as session_module

    js(page, "const g = document.getElementById('grid'); g.value = '910x512';"
             "g.dispatchEvent(new Event('change'));")
    wait_frame(page, lambda h: h["camera"] == "confocal")
    # the steady-state camera at 910 x 512 (~130 s per image here: it sums all 3333 gates)
    # gives an image within seconds, on a coarser grid, and says so
    choose(page, "select[data-path='reconstruction.camera']", "steady-state")
    wait_frame(page, lambda h: h["camera"] == "steady-state", timeout=30,
               what="a steady-state frame")
    ny, nx = js(page, "return studio.lastFrame.arrays.image.shape")
    assert nx * ny < 910 * 512
    note = page.find_element("id", "recon-notice")
    assert note.is_displayed() and "steady-state" in note.text and "910×512" in note.text, \
        note.text
    # a steady-state image that takes seconds: the page shows that it is being computed, and
    # Stop interrupts it at once
    monkeypatch.setattr(session_module, "STEADY_FRAME_S", 8.0, raising=False)
    set_field(page, "[data-path='capture.seed']", 5)       # a new render
    wait_for(lambda: shown(page, "#busy"), 30, "the busy indicator")
    assert "imag" in page.find_element("id", "busy").text
    time.sleep(0.3)
    t0 = time.monotonic()
    page.find_element("id", "stop").click()
    wait_for(lambda: "stopped" in status_text(page) and not shown(page, "#busy"), 10,
             "the stop")
    stop_s = time.monotonic() - t0
    assert stop_s < 1.5, stop_s          # ~0.2 s (benchmark); generous for a loaded machine
    # the confocal camera answers at once (was 138 s after the steady-state camera)
    t0 = time.monotonic()
    choose(page, "select[data-path='reconstruction.camera']", "confocal")
    wait_frame(page, lambda h: h["camera"] == "confocal", timeout=20)
    assert time.monotonic() - t0 < 3.0


# -------------------------------------------------------------------------------------- 3
def _dist_to_segment(p, a, b):
    dx, dy = b[0] - a[0], b[1] - a[1]
    t = max(0.0, min(1.0, ((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / (dx * dx + dy * dy)))
    return math.hypot(p[0] - a[0] - t * dx, p[1] - a[1] - t * dy)


def test_3_dragging_a_wall_end_takes_the_spads_and_laser_spot_along(page, server):
    from selenium.webdriver.common.action_chains import ActionChains

    n_err = js(page, "return studio.errors.length")
    h = page.find_element("css selector", "[data-handle='wall-end:p1']")
    ActionChains(page).move_to_element(h).click_and_hold().move_by_offset(15, 0) \
        .move_by_offset(15, 0).move_by_offset(10, 0).release().perform()
    wall = js(page, "return studio.scene.wall")
    assert wall["p1"][0] > 1.35, wall               # the wall end moved (tilted wall)
    spads = js(page, "return spadPositions(studio.scene.spads)")
    for p in spads + [js(page, "return studio.scene.spads.start"),
                      js(page, "return studio.scene.spads.end")]:
        assert _dist_to_segment(p, wall["p0"], wall["p1"]) < 1e-7, (p, wall)
    target = js(page, "return studio.scene.laser.target")
    assert _dist_to_segment(target, wall["p0"], wall["p1"]) < 2e-3, (target, wall)
    wait_frame(page, timeout=30)
    time.sleep(0.5)
    assert js(page, "return studio.errors.length") == n_err, js(page, "return studio.errors")
    s = session_of(page, server)
    assert tuple(s.scene.wall.p1) == pytest.approx(tuple(wall["p1"]))
    # an error, then undo: the error bar goes away with the undone edit
    set_field(page, "[data-path='capture.samples']", -5)
    wait_for(lambda: shown(page, "#error"), 20, "the error")
    page.find_element("id", "undo").click()
    wait_for(lambda: not shown(page, "#error"), 5, "the error bar to go")
    wait_frame(page, timeout=30)
    assert not shown(page, "#error")


# -------------------------------------------------------------------------------------- 4
def test_4_a_rejected_value_does_not_stick(page, server):
    s = session_of(page, server)
    samples0 = s.scene.capture.samples
    set_field(page, "[data-path='capture.samples']", -5)
    err = wait_for(lambda: shown(page, "#error") and page.find_element("id", "error-text").text,
                   20, "the error")
    assert "capture.samples" in err
    assert "bad" in page.find_element("css selector", "[data-path='capture.samples']") \
        .get_attribute("class")
    wait_for(lambda: shown(page, "#recon-stale"), 5, "the stale mark")
    n_err = js(page, "return studio.errors.length")
    # another field: accepted, rendered with the last valid samples
    set_field(page, "[data-path='capture.seed']", 7)
    wait_for(lambda: s.scene.capture.seed == 7, 20, "the seed edit to reach the server")
    assert s.scene.capture.samples == samples0
    wait_frame(page)
    time.sleep(0.5)
    assert js(page, "return studio.errors.length") == n_err, js(page, "return studio.errors")
    # the field fixed: the error and the marks go
    set_field(page, "[data-path='capture.samples']", 30000)
    wait_for(lambda: s.scene.capture.samples == 30000, 20, "the fixed samples")
    wait_frame(page)
    wait_for(lambda: not shown(page, "#error") and not shown(page, "#recon-stale"), 5,
             "the error and stale mark to go")
    assert "bad" not in page.find_element("css selector", "[data-path='capture.samples']") \
        .get_attribute("class")
    # rejected, then undone: the same
    set_field(page, "[data-path='capture.samples']", -7)
    wait_for(lambda: shown(page, "#error"), 20, "the error")
    page.find_element("id", "undo").click()
    wait_for(lambda: not shown(page, "#error"), 5, "the error bar to go")
    inp = page.find_element("css selector", "[data-path='capture.samples']")
    assert inp.get_attribute("value") == "30000" and "bad" not in inp.get_attribute("class")


# -------------------------------------------------------------------------------------- 5
def _slide(d, key, pos):
    js(d, "const r = document.querySelector(`input.slider[data-slider-for='${arguments[0]}']`);"
          "r.value = arguments[1]; r.dispatchEvent(new Event('input'));"
          "r.dispatchEvent(new Event('change'));", key, pos)
    time.sleep(0.15)


def test_5_coupled_settings_stay_valid(page, server):
    n_err = js(page, "return studio.errors.length")
    s = session_of(page, server)
    # 256 SPADs with the default capture radius (0.0035 m > half the 0.0039 m spacing)
    page.find_element("xpath", "//*[@id='spad-buttons']/button[text()='256']").click()
    wait_for(lambda: s.scene.spads.count == 256, 20, "256 SPADs at the server")
    half = 0.5 * s.scene.spads.spacing_m
    assert s.scene.capture.capture_radius_m <= half * (1 + 1e-9)
    # the radius slider's end is a valid radius (was 0.05 m)
    _slide(page, "capture.capture_radius_m", 1000)
    wait_frame(page)
    r = js(page, "return studio.scene.capture.capture_radius_m")
    assert 0.5 * half < r <= half * (1 + 1e-9), (r, half)
    page.find_element("xpath", "//*[@id='spad-buttons']/button[text()='64']").click()
    _slide(page, "capture.capture_radius_m", 1000)
    wait_frame(page)
    half64 = 0.5 * 1.0 / 64
    r = js(page, "return studio.scene.capture.capture_radius_m")
    assert 0.5 * half64 < r <= half64 * (1 + 1e-9), r
    wait_for(lambda: s.scene.capture.capture_radius_m == r, 20, "the radius at the server")
    time.sleep(0.3)
    assert js(page, "return studio.errors.length") == n_err, js(page, "return studio.errors")


# -------------------------------------------------------------------------------------- 6
def test_6_the_gate_is_labelled_shown_and_never_changes_the_camera_silently(page, server):
    set_field(page, "[data-path='capture.samples']", 40000)
    wait_frame(page, lambda h: h["samples"] >= 20000, what="20 000 paths")
    peak0 = js(page, "return studio.imageMax()")
    label = page.find_element("id", "gate-label").text
    assert "confocal" in label and "time-gated" in label, label
    choose(page, "select[data-path='reconstruction.camera']", "time-gated")
    js(page, "const g = document.getElementById('gate'); g.value = 1.5;"
             "g.dispatchEvent(new Event('input'));")
    wait_frame(page, lambda h: h["camera"] == "time-gated")
    title = page.find_element("id", "recon-title").text
    assert "t_g = 1.500 m" in title and "ns" in title, title
    # back to the confocal camera: its gate goes back to 0 (the focused image), visibly
    choose(page, "select[data-path='reconstruction.camera']", "confocal")
    wait_frame(page, lambda h: h["camera"] == "confocal")
    assert js(page, "return studio.scene.reconstruction.gate_time_m") == 0
    note = page.find_element("id", "recon-notice")
    assert note.is_displayed() and "t_g" in note.text, note.text
    assert js(page, "return studio.imageMax()") > 0.3 * peak0   # not a black image


# -------------------------------------------------------------------------------------- 7
def test_7_the_status_line_follows_the_next_render(page, server):
    set_field(page, "[data-path='capture.samples']", 20000)
    wait_for(lambda: "done" in status_text(page), 60, "the render to finish")
    set_field(page, "[data-path='capture.samples']", 400000)
    seen = 0
    t0 = time.monotonic()
    while time.monotonic() - t0 < 20 and seen < 5:
        h, seq, text = js(page, "return [studio.lastFrame.header, studio.seq, "
                                "[...document.querySelectorAll('#conn, #state')]"
                                ".map((e) => e.textContent).join(' | ')]")
        if h["seq"] == seq and h["samples"] < h["total"]:
            seen += 1
            assert "done" not in text, text
            assert "render" in text, text
        time.sleep(0.05)
    assert seen >= 1


# -------------------------------------------------------------------------------------- 8
def test_8_converting_an_area_emitter_keeps_its_direction(page, server):
    open_builtin(page, "Cornell box")
    em = js(page, "return studio.scene.emitters[0]")
    assert em["type"] == "area"
    (x0, y0), (x1, y1) = em["p0"], em["p1"]
    normal = math.degrees(math.atan2(x1 - x0, -(y1 - y0)))   # left normal of p1 - p0
    choose(page, "select[data-path='emitters.0.type']", "beam")
    beam = js(page, "return studio.scene.emitters[0]")
    d = (beam["direction_deg"] - normal + 180) % 360 - 180
    assert abs(d) < 1e-6, (beam, normal)
    # the beam points into the scene box (the Cornell box's light faces the room)
    b = js(page, "return studio.scene.bounds")
    a = math.radians(beam["direction_deg"])
    p = (beam["position"][0] + 0.05 * math.cos(a), beam["position"][1] + 0.05 * math.sin(a))
    assert all(abs(p[i] - b["center"][i]) < b["half_size"][i] for i in (0, 1)), (p, b)


# -------------------------------------------------------------------------------------- 9
def test_9_ten_million_time_bins_are_refused_at_once_and_the_tab_goes_on(page, server):
    s = session_of(page, server)
    budget0 = server.budget.used
    t0 = time.monotonic()
    set_field(page, "[data-path='capture.n_bins']", 10_000_000)
    err = wait_for(lambda: shown(page, "#error") and page.find_element("id", "error-text").text,
                   20, "the error")
    assert time.monotonic() - t0 < 3.0
    assert "capture" in err and "10000000" in err, err
    assert "bad" in page.find_element("css selector", "[data-path='capture.n_bins']") \
        .get_attribute("class")
    assert s.scene.capture.n_bins == 3333 and server.budget.used <= budget0 + (64 << 20)
    set_field(page, "[data-path='capture.seed']", 3)     # the tab goes on
    wait_for(lambda: s.scene.capture.seed == 3, 20, "the next edit")
    wait_frame(page)


# ------------------------------------------------------------------------------ also fix
def test_ior_errors_name_json_values_not_python_ones(page, server, tmp_path):
    src = json.loads((ROOT / "scenes/flatland/article_scenes/fig10/Diffuse.json")
                     .read_text(encoding="utf-8-sig"))
    src["scene"] = {"name": "Line modified", "hidden_mat": "Dielectric", "hidden_ior": None,
                    "feature_size": "40 cm", "wall_mat": "Diffuse"}
    f = tmp_path / "glass.json"
    f.write_text(json.dumps(src))
    page.find_element("id", "upload").send_keys(str(f))
    err = wait_for(lambda: page.find_element("id", "error-text").text, 30, "the error")
    assert "hidden_ior" in err and "None" not in err and "NoneType" not in err, err
    assert "null" in err, err
    # an emptied IOR field is an error on that field, not a silent 1.5
    page.find_element("css selector", "[data-add='circle']").click()
    choose(page, "#mat-type", "dielectric")
    wait_frame(page)
    set_field(page, "#mat-ior", "")
    wait_for(lambda: "bad" in page.find_element("id", "mat-ior").get_attribute("class"), 5,
             "the IOR field marked")
    assert js(page, "return studio.scene.objects[studio.scene.objects.length - 1]"
                    ".material.ior") == 1.5
    assert "IOR" in page.find_element("id", "error-text").text or \
        "ior" in page.find_element("id", "error-text").text


def test_an_uploaded_flatland_file_named_like_a_builtin_is_not_shown_as_it(page, server):
    f = ROOT / "scenes/flatland/article_scenes/fig10/Diffuse.json"   # its scene is "Line"
    open_builtin(page, "Bunny")
    page.find_element("id", "upload").send_keys(str(f))
    wait_for(lambda: js(page, "return studio.scene.name") == "Line", 30, "the upload")
    shown_name = js(page, "const s = document.getElementById('builtin');"
                          "return s.options[s.selectedIndex].text")
    assert "Diffuse.json" in shown_name and shown_name != "Line", shown_name


def test_t_max_below_t_start_and_a_huge_extent_are_refused(page, server):
    s = session_of(page, server)
    set_field(page, "#tmax", -1)
    wait_for(lambda: shown(page, "#error"), 10, "the t_max error")
    assert "t_max" in page.find_element("id", "error-text").text
    assert "bad" in page.find_element("id", "tmax").get_attribute("class")
    assert js(page, "return studio.scene.capture.n_bins") == 3333
    set_field(page, "#tmax", 9.999)
    wait_for(lambda: not shown(page, "#error"), 10, "the error to go")
    set_field(page, "[data-path='reconstruction.extent.0']", -1e6)
    err = wait_for(lambda: shown(page, "#error") and page.find_element("id", "error-text").text,
                   20, "the extent error")
    assert "reconstruction.extent" in err, err
    time.sleep(0.3)
    assert s.scene.reconstruction.extent[0] == -1.78


def test_the_bunny_can_be_grabbed_inside_its_outline(page, server):
    from selenium.webdriver.common.action_chains import ActionChains

    open_builtin(page, "Bunny")
    wait_frame(page)
    rows = js(page, "return studio.scene.objects[0].segments")
    pts = [(r[0], r[1]) for r in rows] + [(r[2], r[3]) for r in rows]
    k = js(page, "return VIEW.k")
    cx = sum(p[0] for p in pts) / len(pts)
    cy = sum(p[1] for p in pts) / len(pts)
    # a point inside the outline, at least 10 px from every segment
    best = None
    for dx in range(-20, 21, 2):
        for dy in range(-20, 21, 2):
            q = (cx + dx / k, cy + dy / k)
            dmin = min(_dist_to_segment(q, (r[0], r[1]), (r[2], r[3])) for r in rows) * k
            if dmin >= 10 and (best is None or dmin > best[1]):
                best = (q, dmin)
    assert best is not None
    q = best[0]
    sx, sy = js(page, "return [px(arguments[0]), py(arguments[1])]", q[0], q[1])
    svg = page.find_element("id", "scene")
    w, hgt = svg.size["width"], svg.size["height"]
    before = rows[0][:]
    ActionChains(page).move_to_element_with_offset(svg, sx - w / 2, sy - hgt / 2) \
        .click_and_hold().move_by_offset(-10, 0).move_by_offset(-20, 0).release().perform()
    after = js(page, "return studio.scene.objects[0].segments[0]")
    assert after[0] == pytest.approx(before[0] - 30 / k, abs=3 / k), (before, after)


def test_paths_per_second_after_a_finished_render_is_the_tracing_rate(page, server):
    set_field(page, "[data-path='capture.samples']", 300000)
    rates = []
    wait_frame(page, lambda h: h["samples"] >= 40000)
    for _ in range(10):
        rates.append(header(page)["paths_per_s"])
        time.sleep(0.1)
    confocal = sorted(rates)[len(rates) // 2]
    # the steady-state camera's images take far longer than a batch: the rate counts the
    # tracing, not the imaging in between
    js(page, "const g = document.getElementById('grid'); g.value = '910x512';"
             "g.dispatchEvent(new Event('change'));")
    choose(page, "select[data-path='reconstruction.camera']", "steady-state")
    set_field(page, "[data-path='capture.samples']", 30000)
    wait_for(lambda: "done" in status_text(page), 120, "the render to finish")
    final = header(page)["paths_per_s"]
    stats = page.find_element("id", "stats").text
    assert final > 0.4 * confocal, (final, confocal)
    assert f"{round(final):,}" in stats, stats
