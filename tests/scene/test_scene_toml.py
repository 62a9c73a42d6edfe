"""The refnlos TOML format: defaults, conveniences and a lossless round trip."""
import math

import pytest

from refnlos.scene import (BK7_SELLMEIER_B, BK7_SELLMEIER_C, AreaEmitter, BeamEmitter, Box,
                           CaptureSettings, Circle, ConeEmitter, Dielectric, Diffuse,
                           LaserDevice, LaserEmitter, Lens, Mirror, PointEmitter, Polygon,
                           Polyline, Prism, ReconstructionSettings, RelayWall, RoughDielectric,
                           RoughMirror, Scene, SceneBounds, SceneError, Segment, SensorDevice,
                           SpadArray, builtin_names, builtin_scene, dumps_toml, load_scene,
                           load_toml, loads_toml, save_toml)
from refnlos.scene.toml_io import SEGMENT_RUN
import tomllib


def rich_scene() -> Scene:
    """A scene that uses every shape, material and emitter type and non-default settings."""
    glass = Dielectric(ior=1.5168, sellmeier_b=BK7_SELLMEIER_B, sellmeier_c=BK7_SELLMEIER_C)
    objs = (
        Segment((0.0, 0.2), (0.0, -0.2), Diffuse(0.3)),
        Polyline(((0.1, 0.1), (0.2, 0.15), (0.3, 0.1)), Mirror(0.9)),
        Polygon(((-0.5, -0.5), (-0.4, -0.5), (-0.45, -0.4)), RoughMirror(0.3, 0.8)),
        Box(-0.9, -0.7, 0.1, 0.3, RoughDielectric(0.15, 1.33), rotation_deg=12.5),
        Circle((-0.95, 0.25), 0.4, Diffuse(0.5)),
        Prism((0.5, -0.6), 0.2, glass, rotation_deg=-30.0),
    ) + tuple(Lens(shape, (0.7, 0.6 - 0.25 * i), 0.2, 0.06 if "convex" in shape else 0.03,
                   0.3, 0.35, Dielectric(1.6), rotation_deg=5.0 * i)
              for i, shape in enumerate(("biconvex", "biconcave", "meniscus", "plano_convex",
                                          "plano_concave"))) \
        + tuple(Segment((0.3 + 0.01 * i, -0.1), (0.3 + 0.01 * i, -0.2), Diffuse(0.7))
                for i in range(SEGMENT_RUN + 2))
    emitters = (PointEmitter((0.1, 0.9), 2.0), ConeEmitter((0.2, 0.9), -90.0, 0.5, 1.5),
                BeamEmitter((-1.5, 0.0), 3.0, 0.2, 0.5), LaserEmitter((-1.5, 0.5), -10.0, 1.0),
                AreaEmitter((0.25, 0.89), (-0.25, 0.89), 3.0, True))
    return Scene(
        name='rich "scene"\twith\\escapes ✓', description="line 1\nline 2\x7f\x01",
        objects=objs, wall=RelayWall((1.2, -0.9), (1.2, 0.9), RoughMirror(0.5)),
        spads=SpadArray(points=((1.2, -0.1), (1.2, 0.0), (1.2, 0.1))),
        laser=LaserDevice((0.1, -0.7), (1.2, 0.05)), sensor=SensorDevice((0.2, -0.5)),
        capture=CaptureSettings(mode="exhaustive", delta_t_m=0.002, t_start_m=0.5, n_bins=1234,
                                bounce_min=2, bounce_max=7, first_and_last=False,
                                estimator="vicinity", capture_radius_m=0.004, samples=12345,
                                seed=987654321, laser_points=((1.2, -0.2), (1.2, 0.2))),
        reconstruction=ReconstructionSettings("time-gated", "log", (320, 180),
                                              (-1.0, 1.0, -0.8, 0.8), 1.25, 0.04, 0.05, 31, 2.0),
        emitters=emitters, bounds=SceneBounds((0.1, 0.0), (1.9, 1.1)))


def test_round_trip_rich_scene(tmp_path):
    s = rich_scene()
    text = dumps_toml(s)
    tomllib.loads(text)  # plain TOML
    assert 'type = "segments"' in text  # the run of equal-material segments is compacted
    s2 = loads_toml(text)
    assert s2 == s
    assert dumps_toml(s2) == text  # and the writer is deterministic
    p = tmp_path / "rich.toml"
    save_toml(s, p)
    assert load_toml(p) == s
    assert [q.name for q in tmp_path.iterdir()] == ["rich.toml"]  # no temporary left behind


@pytest.mark.parametrize("name", builtin_names())
def test_round_trip_builtins(name, tmp_path):
    s = builtin_scene(name)
    assert loads_toml(dumps_toml(s)) == s
    save_toml(s, tmp_path / "s.toml")
    assert load_scene(tmp_path / "s.toml") == s


def test_defaults_are_flatlands():
    s = loads_toml("")
    # REFERENCE §4
    assert s.wall == RelayWall((1.2, -1.0), (1.2, 1.0), Diffuse(0.5))
    assert s.wall.normal == pytest.approx((-1.0, 0.0))
    assert s.spads.n_spads == 64 and s.spads.positions()[0] == pytest.approx((1.2, -0.5 + 0.5 / 64))
    assert s.laser.origin == (0.0, -0.6) and s.sensor.origin == (0.0, -0.6)
    c = s.capture
    assert (c.delta_t_m, c.n_bins, c.bounce_min, c.bounce_max, c.capture_radius_m,
            c.samples) == (0.003, 3333, 3, 11, 0.0035, 1_000_000)
    assert c.t_max_m == pytest.approx(9.999)
    assert s.bounds.half_size == (1.79, 1.0)
    assert s.reconstruction.resolution == (910, 512)


def test_conveniences():
    s = loads_toml("""
name = "conv"
[materials]
glass = { type = "dielectric", sellmeier = "bk7" }
[laser]
origin = [0.2, -0.5]
[spads]
count = 256
start = [1.2, -0.5]
end = [1.2, 0.5]
[capture]
delta_t_m = "10.007 ps"
t_max_m = "3 m"
bounces = [3, 3]
[reconstruction]
camera = "Time-gated"
filter = "Phasor-based"
wavelength_m = "6 cm"
[[objects]]
type = "box"
center = [0.0, 0.0]
size = [0.2, 0.4]
material = "mirror"
[[objects]]
type = "prism"
center = [0.5, 0.0]
side_m = "30 cm"
material = "glass"
""")
    assert s.sensor.origin == (0.2, -0.5)  # sensor follows the laser when not placed
    assert s.capture.delta_t_m == pytest.approx(0.003, rel=1e-4)
    assert s.capture.n_bins == math.ceil(3.0 / s.capture.delta_t_m - 1e-9)
    assert (s.capture.bounce_min, s.capture.bounce_max) == (3, 3)
    # 256 SPADs over 1 m: the default radius shrinks to half the spacing
    assert s.capture.capture_radius_m == pytest.approx(0.5 / 256)
    assert s.reconstruction.camera == "time-gated" and s.reconstruction.filter == "phasor"
    assert s.reconstruction.wavelength_m == pytest.approx(0.06)
    assert s.objects[0] == Box(-0.1, 0.1, -0.2, 0.2, Mirror())
    glass = s.objects[1].material
    assert glass.sellmeier_b == BK7_SELLMEIER_B
    # Schott BK7: n_d = 1.5168 at the helium d line 587.56 nm
    assert glass.ior_at(0.5875618) == pytest.approx(1.5168, abs=1e-4)
    assert s.objects[1].side_m == pytest.approx(0.3)


def test_t_max_and_n_bins_must_agree():
    with pytest.raises(SceneError, match="capture.t_max_m"):
        loads_toml("[capture]\nn_bins = 100\nt_max_m = 9.999\n")
    s = loads_toml("[capture]\nn_bins = 3333\nt_max_m = 9.999\n")
    assert s.capture.n_bins == 3333


def test_segments_csv_relative_to_file(tmp_path):
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "s.csv").write_text("x1,y1,x2,y2\n0,0,0.1,0\n0.1,0,0.1,0.1\n\n")
    (tmp_path / "s.toml").write_text('[[objects]]\ntype = "segments_csv"\npath = "d/s.csv"\n'
                                     'material = "mirror"\n')
    s = load_toml(tmp_path / "s.toml")
    assert s.name == "s"  # defaults to the file stem
    assert s.objects == (Segment((0.0, 0.0), (0.1, 0.0), Mirror()),
                         Segment((0.1, 0.0), (0.1, 0.1), Mirror()))
    (tmp_path / "d" / "s.csv").write_text("x1,y1,x2,y2\n0,0,0,0\n")
    with pytest.raises(SceneError, match=r"objects\[0\]\.path.*line 2"):
        load_toml(tmp_path / "s.toml")


def test_documented_example_loads():
    from pathlib import Path
    import re
    from refnlos.scene import builtin_path
    doc = (Path(__file__).resolve().parents[2] / "docs" / "scene_format.md").read_text()
    example = doc.split("## A complete example", 1)[1]
    text = re.search(r"```toml\n(.*?)```", example, re.S).group(1)
    s = loads_toml(text, source="docs", base_dir=builtin_path("Bunny").parent)
    assert s.name == "Two materials" and s.spads.n_spads == 128
    assert len(s.objects) == 2 + 779
    box = s.objects[1]
    assert (box.x_min, box.x_max, box.y_min, box.y_max) == pytest.approx((-0.6, -0.4, 0.25, 0.35))
    assert box.rotation_deg == 30.0 and box.material == RoughDielectric(0.1, 1.5)
    assert s.wall.material == RoughMirror(0.5, 1.0) and s.capture.bounce_max == 11
    assert loads_toml(dumps_toml(s)) == s
