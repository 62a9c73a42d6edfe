"""Built-in scenes: Flatland's set (REFERENCE §10) and a few Tantalum-style scenes.

They are TOML files (and the data they reference) found, in this order, in

1. the folder named by the environment variable ``REFNLOS_SCENES_DIR``;
2. ``refnlos/_scenes/`` inside the installed package (a wheel: ``setup.py`` copies the
   checkout's ``scenes/`` there at build time);
3. the checkout's top-level ``scenes/`` folder (``Path(refnlos.__file__).parents[1] /
   "scenes"``; the source of truth, used by editable installs and from a checkout).

>>> from refnlos.scene import builtin_scene
>>> len(builtin_scene("bunny").objects)
779
"""
from __future__ import annotations

import functools
import os
import re
from pathlib import Path
from typing import Dict, List

from .errors import SceneError, did_you_mean
from .model import Scene

__all__ = ["BUILTIN_FILES", "FLATLAND_BUILTINS", "builtin_names", "builtin_scene",
           "builtin_path", "scenes_dir"]

#: Display name → file in the scenes folder.
BUILTIN_FILES: Dict[str, str] = {
    "Line": "line.toml",
    "Circle": "circle.toml",
    "Box": "box.toml",
    "Three segments": "three_segments.toml",
    "Infinity mirror": "infinity_mirror.toml",
    "Rotated segment": "rotated_segment.toml",
    "Two boxes": "two_boxes.toml",
    "Bunny": "bunny.toml",
    "Lenses": "lenses.toml",
    "Prism": "prism.toml",
    "Cornell box": "cornell_box.toml",
}
#: The NLOS scenes of Looking Around Flatland, in its menu order.
FLATLAND_BUILTINS = ("Line", "Circle", "Box", "Three segments", "Infinity mirror",
                     "Rotated segment", "Two boxes", "Bunny")


def _package_dir() -> Path:
    return Path(__file__).resolve().parents[1]


def scenes_dir() -> Path:
    """The folder holding the built-in scene files: ``$REFNLOS_SCENES_DIR`` if set, else the
    copy inside the installed package (``refnlos/_scenes``), else the checkout's ``scenes/``."""
    env = os.environ.get("REFNLOS_SCENES_DIR")
    if env:
        return Path(env)
    packaged = _package_dir() / "_scenes"
    if packaged.is_dir():
        return packaged
    return _package_dir().parent / "scenes"


def builtin_names() -> List[str]:
    """Names of the built-in scenes (Flatland's first, then the Tantalum-style ones)."""
    return list(BUILTIN_FILES)


def _key(name: str) -> str:
    return re.sub(r"[\s_\-]+", " ", name.strip().lower())


def _resolve(name: str) -> str:
    if not isinstance(name, str):
        raise SceneError("must be a string", field="builtin scene name", value=name,
                         allowed=builtin_names())
    table = {_key(n): n for n in BUILTIN_FILES}
    table.update({_key(Path(f).stem): n for n, f in BUILTIN_FILES.items()})
    k = _key(name)
    if k in table:
        return table[k]
    guess = did_you_mean(name, builtin_names())
    raise SceneError("is not a built-in scene", field="builtin scene name", value=name,
                     allowed=builtin_names(), fix=f"did you mean '{guess}'?" if guess else None)


def builtin_path(name: str) -> Path:
    """The TOML file of the built-in scene ``name`` (case-insensitive; ``"three_segments"``
    and ``"Three segments"`` both work)."""
    canonical = _resolve(name)
    d = scenes_dir()
    p = d / BUILTIN_FILES[canonical]
    if not p.is_file():
        raise SceneError(f"the built-in scene file is missing from {str(d)!r} (set "
                         "REFNLOS_SCENES_DIR to the refnlos 'scenes' folder)", file=str(p))
    return p


@functools.lru_cache(maxsize=64)
def _load_cached(path: str, mtime_ns: int) -> Scene:
    from .toml_io import load_toml

    return load_toml(path)


def builtin_scene(name: str) -> Scene:
    """Load the built-in scene ``name`` (see :func:`builtin_names`).

    Raises
    ------
    SceneError : an unknown name (the message lists the built-in names) or a missing file.
    """
    p = builtin_path(name)
    return _load_cached(str(p), p.stat().st_mtime_ns)
