"""Flatland's article configurations (REFERENCE §10) load into the documented scenes."""
import math
from pathlib import Path

import pytest

from refnlos.scene import (Diffuse, Mirror, Polyline, RoughMirror, Segment, builtin_scene,
                           load_flatland_json, load_scene, loads_flatland_json)

FIG = Path(__file__).resolve().parents[2] / "scenes" / "flatland" / "article_scenes"
FILES = sorted(FIG.glob("*/*.json"))


def test_all_configurations_present():
    assert len(FILES) == 37  # the configurations of Figs. 4-12 in the shared data set
    # all but fig5 start with a UTF-8 BOM: the loader takes both
    boms = [f.read_bytes().startswith(b"\xef\xbb\xbf") for f in FILES]
    assert sum(boms) == 36


@pytest.mark.parametrize("path", FILES, ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_loads(path):
    s = load_flatland_json(path)
    assert s.is_nlos and len(s.objects) >= 1
    assert s.capture.delta_t_m == 0.003 and s.capture.n_bins == 3333  # 9.999 / 0.003
    assert s.capture.estimator == "auto"  # Flatland names none: refnlos's default
    assert s.capture.capture_radius_m == 0.0035  # Flatland's radius < half spacing 7.8 mm
    assert s.wall.p0 == (1.2, -1.0) and s.wall.p1 == (1.2, 1.0)
    assert load_scene(path) == s


def f(fig, name):
    return load_flatland_json(FIG / fig / f"{name}.json")


def test_fig9_custom_segment():
    s = f("fig9", "Non-faceted 6cm")
    assert s.objects == (Segment((0.0, 0.8), (-1.5, 0.8), Diffuse(0.5)),)
    assert s.reconstruction.wavelength_m == pytest.approx(0.06)
    assert s.reconstruction.sigma_m == pytest.approx(0.06)
    for name, n in [("1.4cm-facets 2cm", 102), ("5cm-facets 10cm", 30)]:
        (poly,) = f("fig9", name).objects
        assert isinstance(poly, Polyline) and len(poly.points) == n + 1
        assert poly.points[0][0] == 0.0 and poly.points[-1][0] == pytest.approx(-1.5)
        assert max(p[1] for p in poly.points) == pytest.approx(0.8 + 1.5 / n / 2)


def test_fig6_confocal_bunny():
    s = f("fig6", "Confocal setup")
    assert s.capture.mode == "confocal" and s.spads.n_spads == 128
    pts = s.spads.positions()
    assert pts[0] == pytest.approx((1.2, -1 + 1 / 128)) and pts[-1] == pytest.approx((1.2, 1 - 1 / 128))
    # Flatland aims the confocal laser at the first SPAD: the file's look_at
    assert s.laser.target == pytest.approx(pts[0])
    assert s.laser.origin == pytest.approx((0.9498481561822126, -0.5))
    assert s.sensor.origin == s.laser.origin
    assert s.objects == builtin_scene("Bunny").objects
    assert s.capture.samples == 1_000_000 and s.reconstruction.wavelength_m == pytest.approx(0.06)
    assert f("fig6", "Non-confocal setup").capture.mode == "single"


def test_fig8_bounces_and_facets():
    s3, s4, sall = f("fig8", "3rd-bounce"), f("fig8", "4th-bounce"), f("fig8", "All bounces")
    assert (s3.capture.bounce_min, s3.capture.bounce_max) == (3, 3)
    assert (s4.capture.bounce_min, s4.capture.bounce_max) == (4, 4)
    assert (sall.capture.bounce_min, sall.capture.bounce_max) == (3, 11)
    assert s4.capture.samples == 5_011_872
    # "1.5385 cm" = 40 cm / 26 facets on each of the three segments; albedo 0.5 (Flatland's
    # modified scenes), not the built-in's 0.8
    assert [len(o.points) for o in s4.objects] == [27, 27, 27]
    assert all(o.material == Diffuse(0.5) for o in s4.objects)


def test_fig10_fig11_fig12_materials():
    (seg,) = f("fig10", "Low roughness").objects
    assert seg == Segment((0.0, 0.2), (0.0, -0.2), RoughMirror(roughness=0.2))
    assert f("fig10", "Mid roughness").objects[0].material == RoughMirror(roughness=0.4)
    assert f("fig10", "Perfect mirror").objects[0].material == Mirror()
    for name, n in [("10cm_rough", 4), ("2cm_mirror", 20), ("33mm_diff", 12)]:
        (poly,) = f("fig11", name).objects
        assert len(poly.points) == n + 1
        # vertical zig-zag of 45-degree facets: total length 0.4 * sqrt(2)
        length = sum(math.dist(a, b) for a, b in zip(poly.points, poly.points[1:]))
        assert length == pytest.approx(0.4 * math.sqrt(2), rel=1e-12)
    assert f("fig12", "Low roughness 1").wall.material == RoughMirror(roughness=0.2)
    assert f("fig12", "Mid roughness").wall.material == RoughMirror(roughness=0.4)
    assert f("fig12", "Low roughness 2").laser.target == pytest.approx((1.2, -0.25))
    assert f("fig12", "Diffuse").wall.material == Diffuse(0.5)


def test_fig4_fig5_fig7_settings():
    assert [f("fig4", n).reconstruction.filter for n in ("Laplacian", "LoG", "Phasor-based")] == \
        ["laplacian", "log", "phasor"]
    s = f("fig4", "Laplacian")
    assert s.spads.start == (1.2, -1.0) and s.spads.end == (1.2, 1.0)
    assert s.objects == builtin_scene("Rotated segment").objects
    s5 = f("fig5", "Three segments")
    assert s5.sensor.origin == pytest.approx((0.0, -0.6))  # capture.origin
    assert s5.objects == builtin_scene("Three segments").objects
    assert f("fig7", "Time-gated camera").reconstruction.camera == "time-gated"
    assert f("fig7", "Confocal camera").reconstruction.camera == "confocal"


def test_custom_box_and_steady_state_and_gate():
    text = """{"scene": {"name": "Custom", "x1": 0, "y1": 0, "x2": 0.4, "y2": 0,
                "box-width": 0.1, "hidden_mat": "Dielectric", "hidden_ior": 1.5,
                "wall_mat": "Diffuse", "feature_size": "10.0000 cm"},
     "light_source": {"spread": "Laser", "origin": [0, -0.6], "look_at": [1.2, 0]},
     "capture": {"method": "Non-confocal", "num_spads": 256, "spad_boundaries": [-0.5, 0.5],
                 "delta_t": 0.005, "max_time": 10, "bounces_saved": [3, 5],
                 "sample_count": "1000 light paths"},
     "reconstruction": {"resolution": "455x256",
                        "camera_model": {"type": "Steady-state", "add_mode": "Complex space"},
                        "instant": 12, "time": "0.06 m", "filter": {"type": "None"}}}"""
    s = loads_flatland_json(text)
    (poly,) = s.objects
    assert len(poly.points) == 2 * 5 and poly.material.ior == 1.5
    assert s.capture.n_bins == 2000 and s.capture.bounce_max == 5
    assert s.capture.capture_radius_m == pytest.approx(0.5 / 256)  # at most half the spacing
    assert s.reconstruction.camera == "steady-state" and s.reconstruction.filter == "none"
    assert s.reconstruction.gate_time_m == pytest.approx(0.06)
    assert s.reconstruction.resolution == (455, 256)
