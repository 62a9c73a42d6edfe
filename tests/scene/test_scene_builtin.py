"""Built-in scenes carry the geometry of REFERENCE §10."""
import math
import shutil

import numpy as np
import pytest

from refnlos.scene import (AreaEmitter, BeamEmitter, Box, Circle, Dielectric, Diffuse, Lens,
                           LENS_SHAPES, Mirror, Polygon, Prism, SceneError, Segment,
                           builtin_names, builtin_path, builtin_scene, load_scene)
from refnlos.scene.builtin import FLATLAND_BUILTINS
from refnlos.scene.geometry import flatten_scene

RHO = Diffuse(0.5)


def test_names():
    names = builtin_names()
    assert names[:8] == list(FLATLAND_BUILTINS)
    assert {"Lenses", "Prism", "Cornell box"} <= set(names)


@pytest.mark.parametrize("name, objects", [
    ("Line", (Segment((0.0, 0.2), (0.0, -0.2), RHO),)),
    ("Circle", (Circle((-0.95, 0.25), 0.4, RHO),)),
    ("Box", (Box(-0.2, 0.0, -0.2, 0.2, RHO),)),
    ("Three segments", (Segment((0.0, 0.2), (0.0, -0.2), Diffuse(0.8)),
                        Segment((0.0, 0.2), (0.2, 0.54641), Diffuse(0.8)),
                        Segment((-0.2, -0.54641), (0.0, -0.2), Diffuse(0.8)))),
    ("Infinity mirror", (Segment((0.4, 0.2), (0.4, -0.2), RHO),)),
    ("Rotated segment", (Segment((0.5355, 0.2349), (0.3645, -0.2349), RHO),)),
    ("Two boxes", (Box(0.125, 0.25, 0.1, 0.4, RHO),
                   Polygon(((-0.325, -0.25), (-0.25, -0.5), (-0.325, -0.75), (-0.575, -0.325)),
                           RHO))),
])
def test_flatland_geometry(name, objects):
    s = builtin_scene(name)
    assert s.objects == objects
    assert s.name == name and s.is_nlos
    # Flatland's NLOS setup (REFERENCE §4)
    assert s.wall.p0 == (1.2, -1.0) and s.wall.p1 == (1.2, 1.0) and s.wall.material == RHO
    assert s.laser.origin == (0.0, -0.6) and s.sensor.origin == (0.0, -0.6)
    assert s.spads.n_spads == 64 and s.capture.n_bins == 3333


def test_three_segment_wings_are_40cm_at_60_degrees():
    _, a, b = builtin_scene("three segments").objects
    for s in (a, b):
        d = np.subtract(s.p1, s.p0)
        assert np.hypot(*d) == pytest.approx(0.4, abs=1e-5)
        assert math.degrees(math.atan2(d[1], d[0])) == pytest.approx(60.0, abs=1e-3)


def test_bunny():
    s = builtin_scene("Bunny")
    assert len(s.objects) == 779
    assert all(isinstance(o, Segment) and o.material == RHO for o in s.objects)
    x0, x1, y0, y1 = flatten_scene(s).bbox()
    assert (round(x0, 3), round(x1, 3), round(y0, 3), round(y1, 3)) == (0.378, 0.9, -0.398, 0.402)
    assert s.laser.origin == pytest.approx((0.9498, -0.5), abs=1e-4)
    assert s.sensor.origin == s.laser.origin
    # every CSV row is one segment, in order
    rows = np.loadtxt(builtin_path("Bunny").parent / "data" / "bunny_segments.csv",
                      delimiter=",", skiprows=1)
    assert np.array_equal(rows, [[*o.p0, *o.p1] for o in s.objects])


def test_tantalum_scenes():
    lenses = builtin_scene("lenses")
    assert lenses.wall is None and not lenses.is_nlos
    assert sorted(o.shape for o in lenses.objects if isinstance(o, Lens)) == sorted(LENS_SHAPES)
    assert isinstance(lenses.emitters[0], BeamEmitter)
    prism = builtin_scene("PRISM")
    p = prism.objects[0]
    assert isinstance(p, Prism) and p.material.sellmeier_b is not None
    # dispersion: BK7 is more refractive in the blue than in the red (n_F > n_C)
    assert p.material.ior_at(0.4861) - p.material.ior_at(0.6563) == pytest.approx(0.00805, abs=2e-4)
    cornell = builtin_scene("cornell_box")
    kinds = {type(o.material) for o in cornell.objects}
    assert {Diffuse, Mirror, Dielectric} <= kinds
    light = cornell.emitters[0]
    assert isinstance(light, AreaEmitter)
    # it emits downwards: the left normal of p0 -> p1
    d = np.subtract(light.p1, light.p0)
    assert (-d[1], d[0])[1] < 0


def test_every_builtin_flattens():
    for name in builtin_names():
        soup = flatten_scene(builtin_scene(name))
        assert len(soup) > 0 and np.all(soup.lengths_m > 0)


def test_case_insensitive_and_errors():
    assert builtin_scene("three_segments") == builtin_scene("Three Segments")
    assert load_scene("line") == builtin_scene("Line")
    with pytest.raises(SceneError) as e:
        builtin_scene("Bunnie")
    assert "did you mean 'Bunny'?" in str(e.value) and "'Cornell box'" in str(e.value)


def test_scenes_dir_env(tmp_path, monkeypatch):
    shutil.copy(builtin_path("Line"), tmp_path / "line.toml")
    (tmp_path / "line.toml").write_text((tmp_path / "line.toml").read_text()
                                        .replace("0.2]", "0.3]", 1))
    monkeypatch.setenv("REFNLOS_SCENES_DIR", str(tmp_path))
    assert builtin_scene("Line").objects[0].p0 == (0.0, 0.3)
    with pytest.raises(SceneError, match="REFNLOS_SCENES_DIR"):
        builtin_scene("Bunny")
