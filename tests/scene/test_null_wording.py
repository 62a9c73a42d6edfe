"""A JSON null (Python None) in a scene is reported in the file's words, "null", by the loader
itself (issue #34: the studio had to rewrite the loader's "None" / "NoneType")."""
import pytest

from refnlos.scene import SceneError
from refnlos.scene.errors import format_value
from refnlos.scene.toml_io import scene_from_dict


@pytest.mark.parametrize("data,field", [
    ({"capture": {"samples": None}}, "capture.samples = null"),
    ({"laser": {"origin": [None, 1.0]}}, "laser.origin = [null, 1.0]"),
    ({"objects": [{"type": "segment", "p0": [0, 0], "p1": [0, 1],
                   "material": {"type": "dielectric", "ior": None}}]}, "= null"),
])
def test_null_is_named_null(data, field):
    with pytest.raises(SceneError) as e:
        scene_from_dict(data)
    msg = str(e.value)
    assert field in msg and "None" not in msg, msg


def test_format_value():
    assert format_value(None) == "null"
    assert format_value({"a": None, "b": [None, True]}) == "{a = null, b = [null, true]}"
