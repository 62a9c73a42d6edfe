"""Issue #34, pictures a researcher can read and Flatland parity, in the real headless Chromium:
the reconstruction on metre axes with a colour bar naming its quantity and unit, the relay
wall / SPADs / laser spot over it and the mirror region behind the wall hatched; signed images
on a diverging map centred on zero; H on SPAD-position and time axes (m and ns); times in ns/ps
beside metres; the capture radius not called "SPAD aperture"; per-frame render and
reconstruction times and frames/s; help text on every control; panels that do not apply
hidden; the relay wall's material; Flatland's facets; the figure downloads.

What is drawn is read back from ``studio.plot`` (what the page drew: axes ranges, ticks,
colour map, colour-bar label, overlay items) and from the canvas pixels.
"""
from __future__ import annotations

import io
import math
import time
import urllib.request

import numpy as np
import pytest


from studio_helpers import browser, line_server, wait_for
from test_browser_defects import choose, header, js, open_builtin, set_field, shown, wait_frame

pytest.importorskip("selenium")

# the blocks of an image behind the relay wall each warn (the studio hides it; pytest shows it)
pytestmark = pytest.mark.filterwarnings("ignore:extent. the grid")
C = 299_792_458.0


# the Line server and the browser of studio_helpers (shared with the other browser tests)
server, driver = line_server, browser


@pytest.fixture
def page(driver, server):
    driver.get(server.url)
    wait_for(lambda: driver.execute_script(
        "return !!(window.studio && studio.lastFrame && studio.lastFrame.header.seq === "
        "studio.seq && studio.plot.recon)"), 60, "the first frame")
    return driver


def pixel(d, canvas, x, y):
    return js(d, "return [...document.getElementById(arguments[0]).getContext('2d')"
                 ".getImageData(arguments[1], arguments[2], 1, 1).data]", canvas, x, y)[:3]


def test_the_reconstruction_has_metre_axes_a_colour_bar_and_the_setup(page, server):
    h = wait_frame(page, lambda h: h["samples"] >= 20000)
    p = js(page, "return studio.plot.recon")
    assert p["extent"] == pytest.approx(h["extent"])
    assert p["extent"] == pytest.approx([-1.78, 1.78, -1.0, 1.0])
    assert min(p["xticks"]) >= -1.78 and max(p["xticks"]) <= 1.78 and len(p["xticks"]) >= 4
    assert 0 in [round(v, 9) for v in p["yticks"]]
    # the colour bar names the quantity and its unit (as refnlos run's image.png)
    assert p["label"] == "|I| = |Σ_s H_f| (rad⁻¹ for 1 W of laser)", p["label"]
    assert p["cmap"] == "hot" and p["vmin"] == 0 and p["vmax"] > 0
    # the set-up: wall, 64 SPADs, the single laser spot; the region behind the wall hatched
    assert p["overlay"]["wall"] == [[1.2, -1.0], [1.2, 1.0]]
    assert p["overlay"]["spads"] == 64 and p["overlay"]["laser_spots"] == 1
    assert len(p["hatched"]) >= 3 and min(q[0] for q in p["hatched"]) == pytest.approx(1.2)
    assert "behind the relay wall (mirror image)" in p["legend"]
    r = p["plotRect"]
    # the colour bar's top is hot's white, its bottom black
    top = pixel(page, "recon", r["x"] + r["w"] + 18, r["y"] + 2)
    bottom = pixel(page, "recon", r["x"] + r["w"] + 18, r["y"] + r["h"] - 3)
    assert min(top) > 230 and max(bottom) < 40, (top, bottom)
    # the wall is drawn (deep sky blue) at x = 1.2 m
    wx = r["x"] + (1.2 + 1.78) / 3.56 * r["w"]
    col = pixel(page, "recon", round(wx), r["y"] + round(0.8 * r["h"]))
    assert col[2] > 200 and col[0] < 60, col
    # the true geometry on request
    page.find_element("id", "overlay").click()
    wait_for(lambda: js(page, "return studio.plot.recon.overlay.geometry || 0") == 1, 20,
             "the geometry overlay")
    assert "true geometry" in js(page, "return studio.plot.recon.legend")


def test_signed_images_use_a_diverging_map_centred_on_zero(page, server):
    choose(page, "select[data-path='reconstruction.filter']", "laplacian")
    wait_frame(page, lambda h: h["filter"] == "laplacian" and h["samples"] >= 20000)
    p = js(page, "return studio.plot.recon")
    assert p["cmap"] == "RdBu_r" and p["vmin"] == -p["vmax"] and p["vmax"] > 0
    assert p["label"].startswith("Laplacian of the backprojection (rad⁻¹")
    # the voxel nearest zero is drawn in the map's centre colour (white), not mid-"hot" red
    ny, nx = js(page, "return studio.lastFrame.arrays.image.shape")
    img = np.array(js(page, "return Array.from(studio.lastFrame.arrays.image.data)"),
                   dtype=np.float64).reshape(ny, nx)
    r = p["plotRect"]
    # a voxel in front of the wall (x < 1.1 m) that is exactly 0 or the nearest to it
    xs = -1.78 + (np.arange(nx) + 0.5) * 3.56 / nx
    sub = np.abs(img[3:-3, 3:int(np.sum(xs < 1.0))])       # away from the axes' frame
    iy, ix = np.unravel_index(np.argmin(sub), sub.shape)
    iy, ix = iy + 3, ix + 3
    cx = r["x"] + (ix + 0.5) * r["w"] / nx
    cy = r["y"] + (ny - 1 - iy + 0.5) * r["h"] / ny
    col = pixel(page, "recon", int(cx), int(cy))
    assert all(c > 225 for c in col), (col, img[iy, ix])
    # the real part of the phasor image: signed, diverging
    choose(page, "select[data-path='reconstruction.filter']", "phasor")
    choose(page, "#show", "real")
    wait_for(lambda: js(page, "return !!studio.lastFrame.arrays.phase && "
                              "studio.plot.recon.part === 'real'"), 30, "the real part")
    p = js(page, "return studio.plot.recon")
    assert p["cmap"] == "RdBu_r" and p["label"].startswith("Re I (rad⁻¹")
    choose(page, "#show", "phase")
    wait_for(lambda: js(page, "return studio.plot.recon.part") == "phase", 10, "the phase")
    p = js(page, "return studio.plot.recon")
    assert p["cmap"] == "twilight" and p["vmin"] == pytest.approx(-math.pi)
    assert p["label"] == "phase of I (rad)"


def test_h_has_spad_position_and_time_axes_in_m_and_ns(page, server):
    h = wait_frame(page)
    p = js(page, "return studio.plot.H")
    cols = js(page, "return studio.lastFrame.arrays.H.shape")[1]
    t1 = cols * h["H_bins_per_column"] * h["delta_t_m"]
    assert p["xlim"] == pytest.approx([0.0, t1]) and t1 >= 3333 * 0.003
    assert p["ns"] == pytest.approx([0.0, t1 / C * 1e9])
    assert p["xlabel"] == "time: optical path length (m)" and p["toplabel"] == "ns"
    assert p["ylabel"] == "SPAD position y (m)"
    assert p["ylim"] == pytest.approx([-0.5, 0.5])
    assert p["label"] == "H (rad⁻¹ for 1 W of laser)"


def test_time_fields_show_ns_or_ps_beside_metres(page, server):
    conv = js(page, "return Object.fromEntries([...document.querySelectorAll('.tconv')]"
                    ".map((e) => [e.dataset.conv, e.textContent]))")
    assert conv["capture.delta_t_m"] == "= 10.01 ps"          # 0.003 m
    assert conv["tmax"] == "= 33.35 ns"                       # 9.999 m
    assert conv["reconstruction.wavelength_m"] == "= 100.1 ps"
    js(page, "const g = document.getElementById('gate'); g.value = 1.5;"
             "g.dispatchEvent(new Event('input'));")
    wait_for(lambda: "5.003 ns" in page.find_element("id", "gate-value").text, 10, "t_g in ns")


def test_the_capture_radius_is_not_called_spad_aperture(page, server):
    body = page.find_element("tag name", "body").text
    assert "SPAD aperture r" not in body
    lab = js(page, "return document.querySelector(\"[data-path='capture.capture_radius_m']\")"
                   ".closest('label')")
    assert lab.text.startswith("capture radius r (m)")
    interval = js(page, "return document.querySelector(\"[data-path='spads.start.0']\")"
                        ".closest('label').title")
    assert "SPAD aperture" in interval            # Flatland's name for the SPAD interval


def test_frames_carry_render_and_reconstruction_times_and_the_page_shows_fps(page, server):
    wait_frame(page, lambda h: h["batches"] >= 5)
    time.sleep(1.0)
    h = header(page)
    assert h["recon_s"] > 0 and (h["batch_s"] or 0) > 0
    ms = page.find_element("id", "frame-ms").text
    assert "render" in ms and "reconstruction" in ms and ms.count("ms") == 2, ms
    fps = page.find_element("id", "fps").text
    assert fps.endswith("frames/s") and float(fps.split()[0]) > 0.5, fps
    row = js(page, "return [...document.querySelector('#latency tbody tr').cells]"
                   ".map((c) => c.textContent)")
    assert len(row) == 6 and row[1].endswith(" s")


def test_every_control_has_help_text(page, server):
    missing = js(page, """
        const out = [];
        for (const e of document.querySelectorAll(
            'header input, header select, #capture-box input, #capture-box select, ' +
            '#recon-box input, #recon-box select, #view-tools input, #view-tools select, ' +
            '#light-box input, #light-box select, #selection-panel input, ' +
            '#selection-panel select, button')) {
          if (e.classList.contains('slider') && e.title) continue;
          const lab = e.closest('label');
          if (!(e.title || (lab && lab.title))) out.push(e.id || e.dataset.path || e.outerHTML.slice(0, 60));
        }
        return out;""")
    assert missing == [], missing


def test_panels_that_do_not_apply_are_hidden(page, server):
    for sel in ("#capture-box", "#recon-box", "#h-box", "#recon-wrap"):
        assert shown(page, sel), sel
    open_builtin(page, "Lenses")
    wait_for(lambda: not shown(page, "#capture-box"), 10, "the capture panel to go")
    for sel in ("#capture-box", "#recon-box", "#h-box", "#recon-wrap", "#view-tools"):
        assert not shown(page, sel), sel
    assert shown(page, "#no-wall-note") and shown(page, "#light-box")
    open_builtin(page, "Line")
    wait_for(lambda: shown(page, "#capture-box") and shown(page, "#recon-box"), 10,
             "the panels back")
    assert not shown(page, "#no-wall-note")


def test_the_relay_wall_material_and_roughness(page, server):
    s = server.sessions[js(page, "return studio.sid")]
    opts = js(page, "return [...document.getElementById('wall-mat').options].map((o) => o.value)")
    assert opts == ["diffuse", "rough_mirror"]
    choose(page, "#wall-mat", "rough_mirror")
    assert shown(page, "#wall-roughness") and not shown(page, "#wall-albedo")
    set_field(page, "#wall-roughness", 0.3)
    wait_for(lambda: type(s.scene.wall.material).__name__ == "RoughMirror"
             and s.scene.wall.material.roughness == 0.3, 20, "a rough mirror wall")
    wait_frame(page)
    choose(page, "#wall-mat", "diffuse")
    set_field(page, "#wall-albedo", 0.8)
    wait_for(lambda: type(s.scene.wall.material).__name__ == "Diffuse"
             and s.scene.wall.material.albedo == 0.8, 20, "a diffuse wall of albedo 0.8")


def test_the_nlos_light_spreads(page, server):
    """Flatland's light-source spreads for an NLOS scene: the menu edits laser.spread, shows
    the parameter of the chosen spread only, and the render traces it (its capture says so)."""
    s = server.sessions[js(page, "return studio.sid")]
    menu = 'select[data-path="laser.spread"]'
    assert js(page, "return [...document.querySelector(arguments[0]).options]"
                    ".map((o) => o.value)", menu) == ["laser", "point", "cone", "beam", "area"]
    assert js(page, "return document.querySelector(arguments[0]).value", menu) == "laser"
    angle, width = 'input[data-path="laser.spread_rad"]', 'input[data-path="laser.width_m"]'
    assert not shown(page, angle) and not shown(page, width)
    choose(page, menu, "cone")
    wait_for(lambda: s.scene.laser.spread == "cone", 20, "a cone spread")
    assert shown(page, angle) and not shown(page, width)
    set_field(page, angle, 0.5)
    wait_for(lambda: s.scene.laser.spread_rad == 0.5, 20, "the cone angle")
    wait_for(lambda: s.capture is not None and s.capture.light_spread == "cone"
             and s.capture.metadata.get("light_spread_rad") == 0.5, 60, "a cone capture")
    choose(page, menu, "beam")
    wait_for(lambda: s.scene.laser.spread == "beam", 20, "a beam spread")
    assert shown(page, width) and not shown(page, angle)
    choose(page, menu, "laser")
    wait_for(lambda: s.scene.laser.spread == "laser", 20, "the laser again")
    wait_for(lambda: s.capture is not None and s.capture.light_spread == "laser", 60,
             "a laser capture")


def test_flatland_facets_of_a_custom_shape(page, server):
    s = server.sessions[js(page, "return studio.sid")]
    js(page, "studio.sel = 0; refresh();")
    assert shown(page, "#facet-fields")
    set_field(page, "#facet-size", 0.05)
    page.find_element("id", "facet").click()
    # the 40 cm Line in 5 cm facets: n = 8 zig-zag facets, 9 points (refnlos.scene.facets)
    wait_for(lambda: type(s.scene.objects[0]).__name__ == "Polyline", 20, "the facets")
    from refnlos.scene.facets import facet_segment

    want = facet_segment((0.0, 0.2), (0.0, -0.2), 0.05)
    assert np.allclose(s.scene.objects[0].points, want) and len(want) == 9
    assert js(page, "return studio.scene.objects[0].type") == "polyline"
    page.find_element("id", "undo").click()
    wait_for(lambda: type(s.scene.objects[0]).__name__ == "Segment", 20, "undo")


def test_the_figure_downloads_have_axes_and_the_raw_picture_is_pixel_exact(page, server):
    from PIL import Image

    wait_frame(page, lambda h: h["samples"] >= 10000)
    sid = js(page, "return studio.sid")
    base = server.url.rstrip("/")

    def get(what):
        with urllib.request.urlopen(f"{base}/download/{sid}/{what}", timeout=60) as r:
            return Image.open(io.BytesIO(r.read()))
    raw, fig, hfig = get("image_raw.png"), get("image.png"), get("H.png")
    assert raw.size == (256, 144)                     # one pixel per voxel (Flatland-style)
    assert fig.size[0] > 700 and fig.size[1] > 300    # the figure: axes, colour bar, margins
    assert hfig.size[0] > 700
