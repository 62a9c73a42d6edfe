"""Fuzzing: random and mutated TOML / JSON never raise anything but SceneError, and anything
that loads survives a TOML round trip."""
import copy
import json
from pathlib import Path

import pytest
import tomli_w
import tomllib
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from refnlos.scene import (Scene, SceneError, builtin_path, dumps_toml, loads_flatland_json,
                           loads_toml)
from refnlos.scene.flatland_json import flatland_scene_from_dict
from refnlos.scene.toml_io import scene_from_dict

from test_scene_toml import rich_scene  # noqa: E402  (same folder)

FIG = Path(__file__).resolve().parents[2] / "scenes" / "flatland" / "article_scenes"
SCENES = builtin_path("Line").parent
TOML_TEXTS = [dumps_toml(rich_scene())] + [
    (SCENES / f).read_text() for f in ("line.toml", "three_segments.toml", "bunny.toml",
                                        "lenses.toml", "cornell_box.toml")]
TOML_DICTS = [tomllib.loads(t) for t in TOML_TEXTS]
JSON_TEXTS = [(FIG / p).read_text(encoding="utf-8-sig") for p in (
    "fig9/1.4cm-facets 2cm.json", "fig11/2cm_rough.json", "fig6/Confocal setup.json",
    "fig8/4th-bounce.json", "fig12/Low roughness 1.json", "fig5/Three segments.json")]
JSON_DICTS = [json.loads(t) for t in JSON_TEXTS]

SPECIAL = st.sampled_from([
    0, 1, -1, 3, 64, 2 ** 70, 0.0, -0.0, 0.5, -0.003, 1e308, 1e-300, float("nan"), float("inf"),
    True, False, "", "3 cm", "0 m", "1e6 light paths", "10 light paths", "910x512", "Laser",
    "Confocal", "Non-confocal", "diffuse", "Diffuse", "RoughMirror", "segment", "polygon", "lens",
    "Line modified", "Custom", "Box modified", "Two boxes modified", "Circle", "bk7",
    "data/bunny_segments.csv", "../line.toml", [0.0, 0.0], [1.2, 0.0], [1.2, 0.1, 0.2], [],
    [[0.0, 0.0], [0.0, 0.0]], {"type": "diffuse"}, {"type": "segment"}])
SCALARS = st.one_of(SPECIAL, st.booleans(), st.integers(-10 ** 6, 10 ** 6),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12))
VALUES = st.recursive(SCALARS, lambda ch: st.lists(ch, max_size=4)
                      | st.dictionaries(st.text(max_size=8), ch, max_size=3), max_leaves=8)


def _slots(node, out):
    """Every (container, key) pair of a parsed document."""
    if isinstance(node, dict):
        for k, v in node.items():
            out.append((node, k))
            _slots(v, out)
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out.append((node, i))
            _slots(v, out)
    return out


@st.composite
def mutated(draw, docs):
    doc = copy.deepcopy(draw(st.sampled_from(docs)))
    for _ in range(draw(st.integers(1, 3))):
        slots = _slots(doc, [])
        if not slots:
            break
        container, key = draw(st.sampled_from(slots))
        op = draw(st.sampled_from(["replace", "replace", "delete", "add"]))
        # values are deep-copied: the SPECIAL lists/dicts are shared constants
        if op == "replace":
            container[key] = copy.deepcopy(draw(VALUES))
        elif op == "delete":
            del container[key]
        elif isinstance(container, dict):
            container[draw(st.text(min_size=1, max_size=10))] = copy.deepcopy(draw(VALUES))
        else:
            container.append(copy.deepcopy(draw(VALUES)))
    return doc


@st.composite
def edited_text(draw, texts):
    text = draw(st.sampled_from(texts))
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(text)))
        j = min(len(text), i + draw(st.integers(0, 6)))
        text = text[:i] + draw(st.text(max_size=6)) + text[j:]
    return text


def _check_toml_result(load):
    try:
        scene = load()
    except SceneError as e:
        assert str(e)  # renders
        return
    assert isinstance(scene, Scene)
    assert loads_toml(dumps_toml(scene)) == scene


def _check_json_result(load):
    try:
        scene = load()
    except SceneError as e:
        assert str(e)
        return
    assert isinstance(scene, Scene)
    assert loads_toml(dumps_toml(scene)) == scene


def _toml_dict(doc):
    _check_toml_result(lambda: scene_from_dict(doc, source="fuzz.toml", base_dir=SCENES))


def _toml_via_text(doc):
    try:
        text = tomli_w.dumps(doc)
    except (TypeError, ValueError):
        return
    _check_toml_result(lambda: loads_toml(text, base_dir=SCENES))


def _toml_text(text):
    _check_toml_result(lambda: loads_toml(text, source="fuzz.toml", base_dir=SCENES))


def _json_dict(doc):
    _check_json_result(lambda: flatland_scene_from_dict(doc, source="fuzz.json"))


def _json_text(text):
    _check_json_result(lambda: loads_flatland_json(text, source="fuzz.json"))


FAST = settings(max_examples=200, deadline=None, suppress_health_check=list(HealthCheck))
SLOW = settings(max_examples=10_000, deadline=None, suppress_health_check=list(HealthCheck))


@FAST
@given(mutated(TOML_DICTS))
def test_fuzz_toml_tree(doc):
    _toml_dict(doc)
    _toml_via_text(doc)


@FAST
@given(st.one_of(edited_text(TOML_TEXTS), st.text(max_size=200)))
def test_fuzz_toml_text(text):
    _toml_text(text)


@FAST
@given(mutated(JSON_DICTS))
def test_fuzz_json_tree(doc):
    _json_dict(doc)
    _json_text(json.dumps(doc))


@FAST
@given(st.one_of(edited_text(JSON_TEXTS), st.text(max_size=200)))
def test_fuzz_json_text(text):
    _json_text(text)


@pytest.mark.slow
@SLOW
@given(mutated(TOML_DICTS))
def test_fuzz_toml_tree_slow(doc):
    _toml_dict(doc)
    _toml_via_text(doc)


@pytest.mark.slow
@SLOW
@given(st.one_of(edited_text(TOML_TEXTS), st.text(max_size=400)))
def test_fuzz_toml_text_slow(text):
    _toml_text(text)


@pytest.mark.slow
@SLOW
@given(mutated(JSON_DICTS))
def test_fuzz_json_tree_slow(doc):
    _json_dict(doc)
    _json_text(json.dumps(doc))


@pytest.mark.slow
@SLOW
@given(st.one_of(edited_text(JSON_TEXTS), st.text(max_size=400)))
def test_fuzz_json_text_slow(text):
    _json_text(text)
