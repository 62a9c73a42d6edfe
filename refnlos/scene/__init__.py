"""Scenes: the plain-data model, loaders (refnlos TOML, Flatland JSON), built-ins, faceting.

>>> from refnlos.scene import load_scene
>>> scene = load_scene("Three segments")          # a built-in name
>>> scene = load_scene("scenes/bunny.toml")        # a refnlos TOML file
>>> scene = load_scene("fig6/Confocal setup.json") # a Flatland configuration

Every malformed input raises :class:`SceneError` naming the file, the field, the value and
the fix.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Union

from .builtin import builtin_names, builtin_path, builtin_scene, scenes_dir
from .errors import SceneError
from .facets import facet_count, facet_scene, facet_segment
from .flatland_json import load_flatland_json, loads_flatland_json
from .model import *  # noqa: F401,F403 - re-export the model classes
from .model import Scene
from .toml_io import dumps_toml, load_toml, loads_toml, save_toml
from .validate import validate_scene

__all__ = [
    # loaders / writers
    "load_scene", "load_toml", "loads_toml", "dumps_toml", "save_toml", "load_flatland_json",
    "loads_flatland_json", "builtin_names", "builtin_scene", "builtin_path", "scenes_dir",
    "validate_scene", "facet_count", "facet_segment", "facet_scene", "SceneError",
    # model
    "Point", "Diffuse", "Mirror", "Dielectric", "RoughMirror", "RoughDielectric", "Material",
    "MATERIAL_TYPES", "material_kind", "BK7_SELLMEIER_B", "BK7_SELLMEIER_C", "Segment",
    "Polyline", "Polygon", "Box", "Circle", "Lens", "LENS_SHAPES", "Prism", "Shape",
    "SHAPE_TYPES", "shape_kind", "PointEmitter", "ConeEmitter", "BeamEmitter", "LaserEmitter",
    "AreaEmitter", "Emitter", "EMITTER_TYPES", "RelayWall", "SpadArray", "LaserDevice",
    "LIGHT_SPREADS", "SensorDevice", "CAPTURE_MODES", "ESTIMATORS", "CaptureSettings",
    "CAMERA_MODELS",
    "FILTERS", "ReconstructionSettings", "SceneBounds", "Scene",
]


def load_scene(path_or_name: Union[str, "os.PathLike[str]"]) -> Scene:
    """Load a scene from a ``.toml`` file, a Flatland ``.json`` file or a built-in name.

    Raises
    ------
    SceneError : unknown suffix, missing file, unknown built-in name, or any invalid content.
    """
    if isinstance(path_or_name, os.PathLike):
        path_or_name = os.fspath(path_or_name)
    if not isinstance(path_or_name, str):
        raise SceneError("must be a file path or a built-in scene name", field="scene",
                         value=path_or_name, allowed=builtin_names())
    p = Path(path_or_name)
    suffix = p.suffix.lower()
    if suffix == ".toml":
        return load_toml(p)
    if suffix == ".json":
        return load_flatland_json(p)
    if p.is_file():
        raise SceneError("has an unknown suffix: scene files are .toml (refnlos) or .json "
                         "(Flatland)", file=str(p))
    return builtin_scene(path_or_name)
