"""One vocabulary of option names: every name or alias accepted anywhere is accepted everywhere
and maps to the same canonical value (refnlos.options).

"Anywhere" is the union of the names :mod:`refnlos.options` declares and the names each place
accepted before that module existed (``HISTORICAL``: the TOML loader's, imaging's, Flatland's
tables), so no spelling that used to work is lost. "Everywhere" is each place a name enters:
the options module, the scene model, the TOML loader, the API (``reconstruct``, ``render``),
the image writer, the Dr.Jit backend choice and the CLI parser. Run time: about 10 s (tiny
grids; one small render per capture mode and estimator name).
"""
from __future__ import annotations

import dataclasses
import tomllib

import numpy as np
import pytest
import tomli_w

import refnlos
from refnlos import options as O
from refnlos.capture import Capture
from refnlos.cli import build_parser
from refnlos.scene import builtin_scene, dumps_toml, loads_toml, validate_scene
from refnlos.scene.model import (CAMERA_MODELS, CAPTURE_MODES, ESTIMATORS, FILTERS, LENS_SHAPES,
                                 MATERIAL_TYPES, CaptureSettings, Lens, ReconstructionSettings)

#: Names accepted somewhere before refnlos/options.py (copied from the removed tables of
#: scene/toml_io.py, imaging/__init__.py and scene/flatland_json.py) → their meaning then.
HISTORICAL = {
    O.Camera: {"confocal": "confocal", "time-gated": "time-gated", "timegated": "time-gated",
               "time_gated": "time-gated", "transient": "time-gated",
               "steady-state": "steady-state", "steady_state": "steady-state",
               "steadystate": "steady-state", "conventional": "steady-state",
               "Time-gated": "time-gated", "Steady-state": "steady-state",
               "Transient": "time-gated", "Conventional": "steady-state", "Confocal": "confocal"},
    O.Filter: {"none": "none", "phasor": "phasor", "phasor-based": "phasor", "pf": "phasor",
               "laplacian": "laplacian", "log": "log", "laplacian_of_gaussian": "log",
               "phasor_based": "phasor", "phasor_fields": "phasor", "None": "none",
               "Laplacian": "laplacian", "Laplacian of Gaussian": "log", "LoG": "log",
               "Phasor-based": "phasor", "Phasor Fields": "phasor"},
    O.MaterialKind: {"diffuse": "diffuse", "lambertian": "diffuse", "mirror": "mirror",
                     "dielectric": "dielectric", "glass": "dielectric",
                     "rough_mirror": "rough_mirror", "roughmirror": "rough_mirror",
                     "rough_dielectric": "rough_dielectric",
                     "roughdielectric": "rough_dielectric", "RoughMirror": "rough_mirror",
                     "RoughDielectric": "rough_dielectric", "Diffuse": "diffuse",
                     "Mirror": "mirror", "Dielectric": "dielectric"},
    O.CaptureMode: {"single": "single", "confocal": "confocal", "exhaustive": "exhaustive",
                    "Non-confocal": "single", "Confocal": "confocal"},
    O.Estimator: {"vicinity": "vicinity", "connect": "connect", "deterministic": "deterministic"},
    O.ToneMap: {"linear": "linear", "log": "log", "sqrt": "sqrt"},
    O.Backend: {"llvm": "llvm", "cuda": "cuda", "LLVM": "llvm", "CUDA": "cuda"},
    O.Interpolation: {"linear": "linear", "nearest": "nearest"},
    O.PhasorMethod: {"fft": "fft", "direct": "direct"},
    O.LensShape: {s: s for s in ("biconvex", "biconcave", "meniscus", "plano_convex",
                                 "plano_concave")},
}


def accepted(option):
    """(name, canonical) of every accepted spelling, plus an odd-case spelling of each."""
    pairs = dict(HISTORICAL.get(option, {}))
    for name in option.names():
        pairs.setdefault(name, option.lookup(name))
    for c in option.values():
        pairs.setdefault(c.upper().replace("-", " "), c)   # "TIME GATED"
    return sorted(pairs.items())


def _cases(option):
    return [pytest.param(n, c, id=f"{option.__name__}:{n}") for n, c in accepted(option)]


# -- the options module itself ------------------------------------------------------------------
@pytest.mark.parametrize("option", list(HISTORICAL))
def test_every_historical_name_resolves_to_its_old_meaning(option):
    for name, meaning in accepted(option):
        assert option.lookup(name) == meaning, (option.__name__, name)
        assert option.canonical(name) == meaning


def test_unknown_names_are_refused_with_the_allowed_list():
    with pytest.raises(ValueError, match=r"filter: 'gauss' is not one of 'none', 'laplacian'"):
        O.Filter.canonical("gauss")
    assert O.Camera.lookup(None) is None and O.Camera.lookup(3) is None
    assert O.Camera.lookup("confocal-ish") is None


def test_model_tables_come_from_the_options():
    assert CAMERA_MODELS == O.Camera.values() and FILTERS == O.Filter.values()
    assert CAPTURE_MODES == O.CaptureMode.values() and ESTIMATORS == O.Estimator.values()
    assert LENS_SHAPES == O.LensShape.values()
    assert tuple(MATERIAL_TYPES) == O.MaterialKind.values()
    from refnlos.io.images import TONES
    from refnlos.imaging.backprojection import CAMERAS, INTERPOLATIONS

    assert TONES == O.ToneMap.values() and CAMERAS == O.Camera.values()
    assert INTERPOLATIONS == O.Interpolation.values()


def test_flatland_names_mean_what_the_options_say():
    """The Flatland loader accepts exactly Flatland's spellings; each one maps to the refnlos
    name the options module gives it."""
    from refnlos.scene import flatland_json as F

    for table, option in ((F._CAMERAS, O.Camera), (F._FILTERS, O.Filter),
                          (F._METHODS, O.CaptureMode)):
        for name, canonical in table.items():
            assert option.lookup(name) == canonical, name
    for name in tuple(F._flatland_types()) + tuple(F._flatland_types(wall=True)):
        assert O.MaterialKind.lookup(name) is not None, name


# -- scene model and TOML loader ----------------------------------------------------------------
@pytest.fixture(scope="module")
def line_toml():
    return tomllib.loads(dumps_toml(builtin_scene("Line")))


def _load_edited(doc, table, key, value):
    d = {k: (dict(v) if isinstance(v, dict) else v) for k, v in doc.items()}
    if table is None:
        d[key] = value
    else:
        d[table][key] = value
    return loads_toml(tomli_w.dumps(d), source="<test>")


@pytest.mark.parametrize("name, canonical", _cases(O.Camera))
def test_camera_everywhere_in_scenes(line_toml, name, canonical):
    assert _load_edited(line_toml, "reconstruction", "camera", name).reconstruction.camera \
        == canonical
    s = ReconstructionSettings(camera=name)
    assert s.camera == canonical
    validate_scene(dataclasses.replace(builtin_scene("Line"), reconstruction=s))


@pytest.mark.parametrize("name, canonical", _cases(O.Filter))
def test_filter_everywhere_in_scenes(line_toml, name, canonical):
    assert _load_edited(line_toml, "reconstruction", "filter", name).reconstruction.filter \
        == canonical
    s = ReconstructionSettings(filter=name)
    assert s.filter == canonical
    validate_scene(dataclasses.replace(builtin_scene("Line"), reconstruction=s))


@pytest.mark.parametrize("option, key", [(O.CaptureMode, "mode"), (O.Estimator, "estimator")])
def test_capture_options_in_scenes(line_toml, option, key):
    for name, canonical in accepted(option):
        scene = _load_edited(line_toml, "capture", key, name)
        assert getattr(scene.capture, key) == canonical, name
        assert getattr(CaptureSettings(**{key: name}), key) == canonical, name


def test_material_and_lens_names_in_scenes(line_toml):
    from refnlos.scene.model import material_kind

    for name, canonical in accepted(O.MaterialKind):
        doc = dict(line_toml)
        doc["objects"] = [dict(line_toml["objects"][0], material={"type": name})]
        scene = loads_toml(tomli_w.dumps(doc), source="<test>")
        assert material_kind(scene.objects[0].material) == canonical, name
        doc["objects"] = [dict(line_toml["objects"][0], material=name)]
        scene = loads_toml(tomli_w.dumps(doc), source="<test>")
        assert material_kind(scene.objects[0].material) == canonical, name
    for name, canonical in accepted(O.LensShape):
        lens = {"type": "lens", "shape": name, "center": [0.0, 0.0], "aperture_m": 0.2,
                "thickness_m": 0.05}
        doc = dict(line_toml, objects=[lens])
        assert loads_toml(tomli_w.dumps(doc), source="<test>").objects[0].shape == canonical
        assert Lens(shape=name, center=(0, 0), aperture_m=0.2, thickness_m=0.05).shape \
            == canonical


# -- API: reconstruct and render ----------------------------------------------------------------
def _capture(n_spads=8, n_bins=200):
    s = np.stack([np.full(n_spads, 1.2), np.linspace(-0.5, 0.5, n_spads)], 1)
    H = np.random.default_rng(0).random((n_spads, n_bins)).astype(np.float32)
    return Capture(H=H, mode="single", spad_points=s,
                   spad_normals=np.tile([-1.0, 0.0], (n_spads, 1)),
                   laser_points=np.array([[1.2, 0.0]]), laser_normals=np.array([[-1.0, 0.0]]),
                   laser_origin=(0.0, -0.6), sensor_origin=(0.0, -0.6), delta_t_m=0.01)


@pytest.mark.parametrize("option, key", [(O.Camera, "camera"), (O.Filter, "filter"),
                                         (O.Interpolation, "interpolation"),
                                         (O.PhasorMethod, "phasor_method")])
def test_reconstruct_accepts_every_name(option, key):
    """``refnlos.reconstruct`` resolves each name to the canonical one; the image equals the
    canonical name's image bit for bit (same computation)."""
    cap = _capture()
    kw = dict(resolution=(6, 4), extent=(-0.5, 0.5, -0.5, 0.5), wavelength_m=0.04)
    ref = {c: refnlos.reconstruct(cap, **{key: c}, **kw) for c in option.values()}
    for name, canonical in accepted(option):
        rec = refnlos.reconstruct(cap, **{key: name}, **kw)
        got = rec.params[key] if key in rec.params else getattr(rec, key)
        assert got == canonical, name
        np.testing.assert_array_equal(rec.image, ref[canonical].image)


def test_reconstruct_laplacian_of_gaussian():
    """The case of issue #13: the TOML spelling works in the API."""
    cap = _capture()
    rec = refnlos.reconstruct(cap, filter="laplacian_of_gaussian", resolution=(6, 4))
    assert rec.filter == "log"


@pytest.mark.parametrize("option, key", [(O.CaptureMode, "mode"), (O.Estimator, "estimator")])
def test_render_accepts_every_name(option, key):
    scene = builtin_scene("Line")
    scene = dataclasses.replace(scene, capture=dataclasses.replace(scene.capture, n_bins=400))
    ref = {}
    for name, canonical in accepted(option):
        cap = refnlos.render(scene, samples=2000, seed=1, **{key: name})
        assert (cap.mode if key == "mode" else cap.metadata["estimator"]) == canonical, name
        if canonical in ref:  # same seed, same canonical option: the same capture
            np.testing.assert_array_equal(cap.H, ref[canonical])
        ref[canonical] = cap.H


@pytest.mark.parametrize("name, canonical", _cases(O.Backend))
def test_backend_names(name, canonical, monkeypatch):
    from refnlos.runtime.backend import resolve_backend

    assert resolve_backend(name) == canonical
    monkeypatch.setenv("REFNLOS_BACKEND", name)
    assert resolve_backend(None) == canonical


@pytest.mark.parametrize("name, canonical", _cases(O.ToneMap))
def test_tone_names(name, canonical):
    from refnlos.io.images import tone_map

    img = np.linspace(0, 1, 12, dtype=np.float32).reshape(3, 4) ** 3
    np.testing.assert_array_equal(tone_map(img, tone=name), tone_map(img, tone=canonical))


# -- CLI ------------------------------------------------------------------------------------------
_CLI = [(O.Camera, "--camera", "camera"), (O.Filter, "--filter", "filter"),
        (O.Interpolation, "--interpolation", "interpolation"), (O.ToneMap, "--tone", "tone"),
        (O.Backend, "--backend", "backend"), (O.CaptureMode, "--mode", "mode"),
        (O.Estimator, "--estimator", "estimator")]


@pytest.mark.parametrize("option, flag, dest", _CLI)
def test_cli_accepts_every_name(option, flag, dest):
    parser = build_parser()
    for command in (["run", "Line", "-o", "out"], ["live", "Line", "-o", "x.png"],
                    ["reconstruct", "c.h5", "-o", "x.png"], ["render", "Line", "-o", "c.h5"]):
        if flag not in parser._subparsers._group_actions[0].choices[command[0]]._option_string_actions:
            continue
        for name, canonical in accepted(option):
            args = parser.parse_args(command + [flag, name])
            assert getattr(args, dest) == canonical, (command[0], name)


def test_cli_refuses_unknown_names(capsys):
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(["reconstruct", "c.h5", "-o", "x.png", "--filter", "gauss"])
    assert e.value.code == 2
    assert "invalid choice: 'gauss'" in capsys.readouterr().err
