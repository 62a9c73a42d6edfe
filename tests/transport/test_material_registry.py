"""A material added through the registry alone (refnlos.materials): a toy type registered in the
test renders, loads from TOML and validates like a built-in one, with no other file touched.

- ``grey``: a Lambertian reflector parameterised by its absorptance a (albedo rule 1 − a),
  reusing the diffuse kernels. Independent expectation: the same BSDF as Diffuse(1 − a), so with
  the same seed the same paths and H equal to the last bit (connect, vicinity and the
  deterministic quadrature, which evaluates the BSDF).
- ``black``: an absorber (non-delta, f = 0, sampled weight 0). Expectation: a scene whose hidden
  geometry is all black has H ≡ 0 exactly (every recorded path has a hidden vertex), while the
  same scene in Diffuse has H > 0 (a control that the test can fail).

Run time: about 5 s (a few small renders, each compiling its kernel).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import pytest

from refnlos import render
from refnlos.materials import MaterialType, Param, diffuse, registered
from refnlos.scene import builtin_scene, dumps_toml, loads_toml, validate_scene
from refnlos.scene.errors import SceneError
from refnlos.scene.model import Diffuse, material_kind


@dataclass(frozen=True)
class Grey:
    absorptance: float = 0.5


@dataclass(frozen=True)
class Black:
    pass


def _black_sample(K, v, u1, u2):
    wo, _, _ = diffuse.sample(K, v, u1, u2)
    return wo, K.Float(0.0) * v.alb, None


def _black_eval(K, v, i, o, n):
    return K.Float(0.0) * v.alb


GREY = MaterialType(
    name="grey", cls=Grey, sample=diffuse.sample, eval=diffuse.eval, colour="#999999",
    params=(Param("absorptance", 0.5, lo=0.0, hi=1.0, what="an absorptance in [0, 1]",
                  example="0.5"),),
    albedo_of=lambda m: 1.0 - m.absorptance)
BLACK = MaterialType(name="black", cls=Black, params=(), sample=_black_sample, eval=_black_eval)


@pytest.fixture(scope="module")
def toys():
    with registered(GREY), registered(BLACK):
        yield


def _with(scene, material):
    return dataclasses.replace(
        scene, objects=tuple(dataclasses.replace(o, material=material) for o in scene.objects))


def _H(scene, estimator, samples=4000):
    return np.asarray(render(scene, estimator=estimator, samples=samples, seed=3, threads=1,
                             reproducible=True).H, np.float32)


@pytest.mark.parametrize("estimator", ["connect", "vicinity", "deterministic"])
def test_grey_renders_as_the_diffuse_it_equals(toys, estimator):
    sc = builtin_scene("Three segments")
    h_grey = _H(_with(sc, Grey(0.25)), estimator)
    h_diff = _H(_with(sc, Diffuse(0.75)), estimator)
    assert h_diff.sum() > 0
    assert np.array_equal(h_grey, h_diff)


def test_black_absorber_records_nothing(toys):
    sc = builtin_scene("Three segments")
    assert _H(_with(sc, Diffuse(0.8)), "connect").sum() > 0
    for est in ("connect", "vicinity", "deterministic"):
        assert not np.any(_H(_with(sc, Black()), est)), est


def test_toy_material_is_a_name_everywhere(toys):
    from refnlos.options import MaterialKind
    from refnlos.plot.scene import MATERIAL_COLORS

    assert MaterialKind.canonical("Grey") == "grey" and MATERIAL_COLORS["grey"] == "#999999"
    sc = _with(builtin_scene("Line"), Grey(0.3))
    text = dumps_toml(sc)
    assert 'type = "grey", absorptance = 0.3' in text
    back = loads_toml(text, source="<test>")
    assert back.objects[0].material == Grey(0.3) and material_kind(back.objects[0].material) == "grey"
    with pytest.raises(SceneError, match=r"objects\[0\]\.material\.absorptance"):
        validate_scene(_with(builtin_scene("Line"), Grey(1.5)))
    # Not allowed on the relay wall? It is non-delta with an eval, so it is.
    validate_scene(dataclasses.replace(sc, wall=dataclasses.replace(sc.wall, material=Grey(0.5))))


def test_kernels_compile_only_the_materials_a_scene_uses():
    """Specialisation through the registry: the specialised kernel of a diffuse scene compiles
    the diffuse type alone; the general kernel (specialise=False) compiles every registered
    type; a mixed scene compiles exactly its types (the relay wall's included)."""
    from refnlos.materials import types
    from refnlos.runtime.backend import types as backend_types
    from refnlos.scene.model import Mirror, RoughMirror
    from refnlos.transport.scene_data import prepare
    from refnlos.transport.tracer import Kernel

    T = backend_types(None)
    kw = dict(mode="single", estimator="connect", bounce_min=3, bounce_max=3, delta_t_m=0.01,
              t_start_m=0.0, n_bins=10, first_and_last=True, capture_radius_m=0.01)
    sc = builtin_scene("Three segments")
    assert [t.name for t in Kernel(T, prepare(sc, "single"), **kw).materials] == ["diffuse"]
    general = Kernel(T, prepare(sc, "single"), specialise=False, **kw)
    assert [t.name for t in general.materials] == [t.name for t in types()]
    mixed = dataclasses.replace(sc, objects=(
        dataclasses.replace(sc.objects[0], material=Mirror()),) + sc.objects[1:],
        wall=dataclasses.replace(sc.wall, material=RoughMirror(0.3)))
    k = Kernel(T, prepare(mixed, "single"), **kw)
    assert [t.name for t in k.materials] == ["diffuse", "mirror", "rough_mirror"]
    assert k.wall_type.name == "rough_mirror"
    assert [t.name for t in k.materials if not t.is_delta] == ["diffuse", "rough_mirror"]


def test_capture_metadata_names_the_compiled_and_left_out_branches():
    """Independent expectation: the Line is all diffuse, so with specialisation only the diffuse
    branch is compiled and every other material type of the registry is left out; the general
    kernel (specialise=False) leaves out none of them."""
    import refnlos
    from refnlos import materials

    sc = refnlos.load_scene("Line")
    cap = refnlos.render(sc, samples=500, estimator="connect")
    flags = {t.flag for t in materials.types()}
    assert cap.metadata["kernel_features"] == ["has_diffuse"]
    assert flags - {"has_diffuse"} <= set(cap.metadata["kernel_left_out"])
    gen = refnlos.render(sc, samples=500, estimator="connect", specialise=False)
    assert flags <= set(gen.metadata["kernel_features"])
    assert not flags & set(gen.metadata["kernel_left_out"])
