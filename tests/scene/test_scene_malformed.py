"""Malformed scene files: every one is a SceneError whose message names the field."""
import json
from pathlib import Path

import pytest

from refnlos.scene import SceneError, load_scene, loads_flatland_json, loads_toml

BASE = """name = "t"
[capture]
delta_t_m = 0.003
[[objects]]
type = "segment"
p0 = [0.0, 0.2]
p1 = [0.0, -0.2]
"""


def seg(extra="", p0="[0.0, 0.2]", p1="[0.0, -0.2]", material=None):
    m = f"\nmaterial = {material}" if material else ""
    return f'[[objects]]\ntype = "segment"\np0 = {p0}\np1 = {p1}{m}\n{extra}'


# (TOML text, the field the message must name, another fragment it must contain)
TOML_CASES = [
    ("[capture]\ndelta_t_m = -0.003\n", "capture.delta_t_m = -0.003", "positive number of metres"),
    ("[capture]\ndelta_t_m = 0\n", "capture.delta_t_m", "positive"),
    ('[capture]\ndelta_t_m = "fast"\n', "capture.delta_t_m", "unit"),
    ('[capture]\ndelta_t_m = "3 parsecs"\n', "capture.delta_t_m", "allowed"),
    ("[capture]\ndelta_t_m = true\n", "capture.delta_t_m", "got a boolean"),
    ("[capture]\nn_bins = 0\n", "capture.n_bins", "number of time bins"),
    ("[capture]\nn_bins = 3.5\n", "capture.n_bins", "integer"),
    ("[capture]\nbounce_min = 5\nbounce_max = 3\n", "capture.bounce_min", "bounce_max = 3"),
    ("[capture]\nbounce_min = 0\n", "capture.bounce_min", "in [1, 1000]"),
    ('[capture]\nbounces = [3]\n', "capture.bounces", "[min, max]"),
    ('[capture]\nmode = "confocl"\n', "capture.mode", "did you mean 'confocal'?"),
    ('[capture]\nestimator = "montecarlo"\n', "capture.estimator", "allowed"),
    ("[capture]\ncapture_radius_m = 0.01\n", "capture.capture_radius_m",
     "half the SPAD spacing"),
    ("[capture]\ncapture_radius_m = 0.0\n", "capture.capture_radius_m", "positive"),
    ("[capture]\ndelta_t = 0.003\n", "capture.delta_t", "did you mean 'delta_t_m'?"),
    ("[capture]\nsamples = 0\n", "capture.samples", "positive number of light paths"),
    ('[capture]\nt_max_m = "-1 m"\n', "capture.t_max_m", "t_start_m"),
    ("[capture]\nseed = -1\n", "capture.seed", "non-negative"),
    ("capture = 5\n", "capture = 5", "must be a table"),
    ("objets = []\n", "objets", "did you mean 'objects'?"),
    ("format_version = 2\n", "format_version", "not supported"),
    ("name = 5\n", "name = 5", "must be a string"),
    (seg(p1="[0.0, 0.2]"), "objects[0].p1", "distinct end points"),
    (seg(p0="[0.0, nan]"), "objects[0].p0", "finite"),
    (seg(p0="[0.0, inf]"), "objects[0].p0", "finite"),
    (seg(p0="[0.0]"), "objects[0].p0", "point [x, y]"),
    (seg(p0='["0", 0.2]'), "objects[0].p0", "point [x, y]"),
    ('[[objects]]\ntype = "segment"\np0 = [0.0, 0.2]\n', "objects[0].p1", "required"),
    ('[[objects]]\ntype = "segmnet"\n', "objects[0].type", "did you mean 'segment'?"),
    ('[[objects]]\np0 = [0.0, 0.2]\n', "objects[0].type", "required"),
    ('[[objects]]\ntype = "segment"\np0 = [0, 0]\np1 = [1, 0]\ncolour = "red"\n',
     "objects[0].colour", "unknown key"),
    (seg(material='{ type = "difuse" }'), "objects[0].material.type", "did you mean 'diffuse'?"),
    (seg(material='{ albedo = 0.5 }'), "objects[0].material.type", "required"),
    (seg(material='"glas"'), "objects[0].material", "did you mean 'glass'?"),
    (seg(material='{ type = "diffuse", albedo = 1.5 }'), "objects[0].material.albedo",
     "[0, 1]"),
    (seg(material='{ type = "diffuse", albedo = 0.5, ior = 1.5 }'), "objects[0].material.ior",
     "unknown key"),
    (seg(material='{ type = "dielectric", ior = -1.0 }'), "objects[0].material.ior",
     "positive index"),
    (seg(material='{ type = "rough_mirror", roughness = 0.0 }'),
     "objects[0].material.roughness", "positive roughness"),
    (seg(material='{ type = "dielectric", sellmeier_b = [1.0, 0.2, 1.0] }'),
     "objects[0].material.sellmeier_c", "required"),
    (seg(material='{ type = "dielectric", sellmeier_b = [-3.0, 0.0, 0.0], '
                  'sellmeier_c = [0.0, 0.0, 0.0] }'),
     "objects[0].material.sellmeier_c", "Sellmeier"),
    ('[[objects]]\ntype = "polygon"\npoints = [[0, 0], [1, 0]]\n', "objects[0].points",
     "at least 3"),
    ('[[objects]]\ntype = "polyline"\npoints = [[0, 0], [1, 0], [1, 0]]\n',
     "objects[0].points[2]", "zero-length"),
    ('[[objects]]\ntype = "box"\nx_min = 0.0\nx_max = -0.2\ny_min = 0\ny_max = 1\n',
     "objects[0].x_max", "greater than x_min"),
    ('[[objects]]\ntype = "box"\nx_min = 0.0\nx_max = 0.2\ny_min = 0\n', "objects[0].y_max",
     "required"),
    ('[[objects]]\ntype = "circle"\ncenter = [0, 0]\nradius_m = -0.4\n', "objects[0].radius_m",
     "positive radius"),
    ('[[objects]]\ntype = "lens"\nshape = "convex"\ncenter = [0, 0]\naperture_m = 0.2\n'
     'thickness_m = 0.05\n', "objects[0].shape", "did you mean"),
    ('[[objects]]\ntype = "lens"\nshape = "biconvex"\ncenter = [0, 0]\naperture_m = 0.4\n'
     'thickness_m = 0.05\nradius_left_m = 0.1\n', "objects[0]", "half the aperture"),
    ('[[objects]]\ntype = "segments_csv"\npath = "no/such/file.csv"\n', "objects[0].path",
     "cannot read"),
    ('[[objects]]\ntype = "segments"\nsegments = [[0, 0, 1]]\n', "objects[0].segments[0]",
     "4 numbers"),
    ("wall = false\n", "wall", "at least one emitter"),
    ('wall = "none"\n', "wall", "false for a scene without"),
    ('[wall]\nmaterial = "mirror"\n', "wall.material", "diffuse or rough_mirror"),
    ("[wall]\np0 = [1.2, 0.0]\np1 = [1.2, 0.0]\n", "wall.p1", "positive length"),
    ('wall = false\n[[emitters]]\nposition = [0, 0]\n', "emitters[0].type", "required"),
    ('wall = false\n[[emitters]]\ntype = "beam"\nposition = [0, 0]\nwidth_m = 0\n',
     "emitters[0].width_m", "positive beam width"),
    ('wall = false\n[[emitters]]\ntype = "cone"\nposition = [0, 0]\nspread_rad = 7.0\n',
     "emitters[0].spread_rad", "(0, 2π]"),
    ("[spads]\nstart = [1.0, -0.5]\n", "spads.start", "not on the relay wall"),
    ("[spads]\ncount = 0\n", "spads.count", "SPAD count"),
    ("[spads]\ncount = 3\npoints = [[1.2, 0.0]]\n", "spads.count", "explicit points"),
    ("[spads]\npoints = []\n", "spads.points", "at least 1"),
    ("[laser]\norigin = [1.0, 1.0]\ntarget = [1.0, 1.0]\n", "laser.target", "direction"),
    ('[reconstruction]\ncamera = "pinhole"\n', "reconstruction.camera", "allowed"),
    ('[reconstruction]\nfilter = "gauss"\n', "reconstruction.filter", "allowed"),
    ("[reconstruction]\nresolution = [910]\n", "reconstruction.resolution", "[width, height]"),
    ("[reconstruction]\nextent = [1.0, -1.0, -1.0, 1.0]\n", "reconstruction.extent",
     "x1 > x0"),
    ("[bounds]\nhalf_size = [0.0, 1.0]\n", "bounds.half_size", "positive"),
    ("[materials]\nglass = 5\n", "materials.glass", "material table"),
]


@pytest.mark.parametrize("text, field, fragment", TOML_CASES)
def test_malformed_toml(text, field, fragment):
    with pytest.raises(SceneError) as e:
        loads_toml(text, source="bad.toml")
    msg = str(e.value)
    assert msg.startswith("bad.toml: ")
    assert field in msg, msg
    assert fragment in msg, msg
    assert e.value.field is not None and e.value.field.startswith(field.split(" ")[0])


def test_enough_cases():
    assert len(TOML_CASES) >= 25 and len(JSON_CASES) >= 15


@pytest.mark.parametrize("text, line", [
    ("name = \n", 1),
    ('name = "a"\nname = "b"\n', 2),
    ("[capture]\ndelta_t_m = 0.003\n[capture]\n", 3),
    ("[[objects]\n", 1),
    ('name = "unterminated\n', 1),
])
def test_toml_syntax_errors_name_the_line(text, line):
    with pytest.raises(SceneError) as e:
        loads_toml(text, source="syn.toml")
    assert e.value.line == line
    assert str(e.value).startswith(f"syn.toml:{line}: TOML syntax error")


def test_not_utf8_and_missing_file(tmp_path):
    with pytest.raises(SceneError, match="UTF-8"):
        loads_toml(b"name = \"\xff\"\n")
    with pytest.raises(SceneError, match="cannot read"):
        load_scene(tmp_path / "nope.toml")
    with pytest.raises(SceneError, match="not a built-in scene.*did you mean 'Bunny'"):
        load_scene("bunyn")
    (tmp_path / "x.yaml").write_text("a: 1")
    with pytest.raises(SceneError, match="unknown suffix"):
        load_scene(tmp_path / "x.yaml")


# ---------------------------------------------------------------- Flatland JSON
FIG = Path(__file__).resolve().parents[2] / "scenes" / "flatland" / "article_scenes"


def _cfg(**changes):
    base = json.loads((FIG / "fig11" / "2cm_rough.json").read_text(encoding="utf-8-sig"))
    for path, value in changes.items():
        d = base
        keys = path.split("__")
        for k in keys[:-1]:
            d = d[k]
        if value is KeyError:
            del d[keys[-1]]
        else:
            d[keys[-1]] = value
    return json.dumps(base)


JSON_CASES = [
    (_cfg(capture__delta_tt=0.003), "capture.delta_tt", "did you mean 'delta_t'?"),
    (_cfg(reconstruction__filter__wl="3 furlongs"), "reconstruction.filter.wl", "unit"),
    (_cfg(reconstruction__filter__wl=KeyError), "reconstruction.filter.wl", "required"),
    (_cfg(scene__feature_size="abc"), "scene.feature_size", "length"),
    (_cfg(scene__feature_size="0 cm"), "scene.feature_size", "positive"),
    (_cfg(scene=KeyError), "scene", "required"),
    (_cfg(light_source__spread="Point", capture__method="Confocal"), "light_source.spread",
     "Non-confocal"),
    (_cfg(light_source__spread="Torch"), "light_source.spread", "Laser"),
    (_cfg(light_source__origin=[0, "a"]), "light_source.origin", "point"),
    (_cfg(capture__method="Confocl"), "capture.method", "did you mean 'Confocal'?"),
    (_cfg(capture__num_spads=0), "capture.num_spads", "SPAD count"),
    (_cfg(capture__num_spads=64.5), "capture.num_spads", "number of SPADs"),
    (_cfg(capture__bounces_saved=[5, 3]), "capture.bounces_saved", "min <= max"),
    (_cfg(capture__bounces_saved=[0, 3]), "capture.bounces_saved", "bounce 1"),
    (_cfg(capture__sample_count="many"), "capture.sample_count", "light paths"),
    (_cfg(capture__delta_t=-0.003), "capture.delta_t", "positive"),
    (_cfg(capture__spad_boundaries=[-2, 2]), "capture.spad_boundaries", "relay wall"),
    (_cfg(reconstruction__resolution="910*512"), "reconstruction.resolution", "WIDTHxHEIGHT"),
    (_cfg(reconstruction__camera_model__type="Pinhole"), "reconstruction.camera_model.type",
     "allowed"),
    (_cfg(reconstruction__instant=-1), "reconstruction.instant", "time-bin index in [0, 3332]"),
    (_cfg(reconstruction__time="1 m"), "reconstruction.time", "instant"),
    (_cfg(scene__name="Circle modified"), "scene.name", "cannot be modified"),
    (_cfg(scene__name="Bunyn"), "scene.name", "did you mean 'Bunny'?"),
    (_cfg(scene__hidden_mat="Glass"), "scene.hidden_mat", "allowed"),
    (_cfg(scene__hidden_roughness=KeyError), "scene.hidden_roughness", "required"),
    (_cfg(scene__hidden_ior=1.5), "scene.hidden_ior", "only used with"),
    (_cfg(scene__wall_mat="Mirror"), "scene.wall_mat", "allowed"),
    (_cfg(scene__x1=0.0), "scene.x1", "only used by 'Custom'"),
    (_cfg(superimpose_geometry="yes"), "superimpose_geometry", "true or false"),
    ('{"scene": {"name": "Line"}, }', None, "JSON syntax error"),
    ('{"scene": {"name": NaN}}', None, "NaN is not a number"),
    ("[1, 2]", None, "must be a JSON object"),
]


@pytest.mark.parametrize("text, field, fragment", JSON_CASES)
def test_malformed_flatland_json(text, field, fragment):
    with pytest.raises(SceneError) as e:
        loads_flatland_json("\ufeff" + text, source="bad.json")
    msg = str(e.value)
    assert msg.startswith("bad.json")
    if field is not None:
        assert f": {field}" in msg, msg
    assert fragment in msg, msg


def test_json_syntax_error_line():
    with pytest.raises(SceneError) as e:
        loads_flatland_json('{\n"scene": {\n"name": "Line",\n}\n}', source="j.json")
    assert e.value.line == 4 and str(e.value).startswith("j.json:4: JSON syntax error")


# == #35: values that reached the engine or a file they should not ============================
def test_tiny_time_bin_is_a_field_error():
    """delta_t_m = 1e-300 divided by zero in the float32 quadrature (1/Δt overflows to inf):
    now refused below 1e-6 m (3.3 fs) naming the field; the bound itself loads."""
    with pytest.raises(SceneError, match=r"capture.delta_t_m = 1e-300: is below the smallest "
                                         r"time bin, 1e-06 m"):
        loads_toml(BASE.replace("0.003", "1e-300"))
    assert loads_toml(BASE.replace("0.003", "1e-6")).capture.delta_t_m == 1e-6


def test_segments_file_is_read_only_when_regular_and_never_echoed(tmp_path):
    """segments_csv reads regular files only, without blocking (a FIFO stalled the reader, a
    device was read without end), and a bad row is never echoed (a secret row came back in the
    error, #35)."""
    import os
    import time

    def scene(path):
        return f'[[objects]]\ntype = "segments_csv"\npath = "{path}"\n'

    secret = tmp_path / "secret.csv"
    secret.write_text("x1,y1,x2,y2\nTOP-SECRET-ROW,1,2\n")
    with pytest.raises(SceneError) as e:
        loads_toml(scene(secret))
    assert "TOP-SECRET" not in str(e.value) and "line 2 of secret.csv" in str(e.value)
    fifo = tmp_path / "f.csv"
    os.mkfifo(fifo)
    for path in (fifo, "/dev/zero"):
        t0 = time.perf_counter()
        with pytest.raises(SceneError, match="not a regular file"):
            loads_toml(scene(path))
        assert time.perf_counter() - t0 < 2.0
    big = tmp_path / "big.csv"
    with open(big, "wb") as f:
        f.truncate((64 << 20) + 1)              # sparse: 64 MiB + 1 byte
    with pytest.raises(SceneError, match="larger than 64 MiB"):
        loads_toml(scene(big))


def test_flatland_counts_of_thousands_of_digits_are_scene_errors():
    """int() of more than 4300 digits raised a plain ValueError out of the Flatland loader."""
    from refnlos.scene.units import parse_light_paths, parse_resolution

    with pytest.raises(SceneError, match="count of light paths"):
        parse_light_paths("9" * 5001 + " light paths", field="sample_count")
    with pytest.raises(SceneError, match="resolution"):
        parse_resolution("9" * 5001 + "x512", field="resolution")
    assert parse_light_paths("1000000 light paths") == 1_000_000
