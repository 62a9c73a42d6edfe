"""Materials: one module per material type, registered once (:mod:`.registry`).

Adding a material: write its module (dataclass, parameters, ``sample``/``eval`` kernels, a
``TYPE = MaterialType(...)``), add its module name to :data:`BUILTIN` below (its kind id is its
position), and test it. Nothing else in refnlos needs to name it: the scene model
(``MATERIAL_TYPES``), TOML reading/writing, validation, Flatland import (if it has a
``flatland_name``), ``refnlos.options.MaterialKind``, the scene arrays and feature flags, the
tracer, the deterministic estimator, fluence pictures, temporal delays and scene plots read the
registry. A type can also be registered at run time (:func:`register`, :func:`registered`).

This package imports no Dr.Jit (the kernels get it from their context) and nothing above the
options module, so the scene model can use it.
"""
from importlib import import_module

from .registry import (ALIASES, TYPES, MaterialType, Param, Vertex, by_kind, get, of,
                       register, registered, types, unregister)
from .dielectric import BK7_SELLMEIER_B, BK7_SELLMEIER_C, Dielectric
from .diffuse import Diffuse
from .mirror import Mirror
from .rough_dielectric import RoughDielectric
from .rough_mirror import RoughMirror

#: The built-in material modules, in kind order (the one registration line of a new material:
#: its module name here; the module defines ``TYPE``).
BUILTIN = ("diffuse", "mirror", "dielectric", "rough_mirror", "rough_dielectric")
for _name in BUILTIN:
    register(import_module(f"{__name__}.{_name}").TYPE)
del _name

__all__ = ["MaterialType", "Param", "Vertex", "register", "unregister", "registered", "get",
           "of", "by_kind", "types", "TYPES", "ALIASES", "BUILTIN", "Diffuse", "Mirror",
           "Dielectric", "RoughMirror", "RoughDielectric", "BK7_SELLMEIER_B", "BK7_SELLMEIER_C"]
