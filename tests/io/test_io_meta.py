"""scene_info text: exact JSON for refnlos, and the same values through PyYAML (tal's parser)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from refnlos.io import _meta

yaml = pytest.importorskip("yaml")

# BMP text only for the YAML side: PyYAML decodes JSON's surrogate-pair escapes of characters
# beyond U+FFFF as two lone surrogates (the JSON side stays exact for every character).
bmp_text = st.text(st.characters(blacklist_categories=("Cs",), max_codepoint=0xFFFF),
                   max_size=20)
scalars = (st.none() | st.booleans() | st.integers(-2 ** 70, 2 ** 70)
           | st.floats(allow_nan=False, allow_infinity=False) | bmp_text)
values = st.recursive(scalars, lambda kids: st.lists(kids, max_size=4)
                      | st.dictionaries(bmp_text, kids, max_size=4), max_leaves=20)


@settings(max_examples=150, deadline=None)
@given(values)
def test_json_and_yaml_read_the_same_value(v):
    text = _meta.dumps(v)
    assert _meta.loads(text) == v
    assert yaml.safe_load(text) == v


def test_float_forms_and_specials():
    text = _meta.dumps({"a": 1e-5, "b": 2e20, "c": 5.0, "n": float("nan"),
                        "i": -math.inf, "np": np.float32(0.5), "arr": np.arange(3),
                        "t": (1, 2), "emoji": "\U0001F600"})
    assert '"a": 1.0e-05' in text and '"b": 2.0e+20' in text
    back = _meta.loads(text)
    assert math.isnan(back["n"]) and back["i"] == -math.inf
    assert back["np"] == 0.5 and back["arr"] == [0, 1, 2] and back["t"] == [1, 2]
    assert back["emoji"] == "\U0001F600"
    assert yaml.safe_load(text)["a"] == 1e-5
    assert json.loads(text)["c"] == 5.0


def test_unknown_types_are_stored_as_text_with_a_warning():
    class Odd:
        def __str__(self):
            return "odd!"
    with pytest.warns(UserWarning, match="Odd value stored"):
        assert _meta.loads(_meta.dumps({"x": Odd()})) == {"x": "odd!"}
