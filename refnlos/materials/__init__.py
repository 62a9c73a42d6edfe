"""Materials: one module per material type, registered once (:mod:`.registry`).

Adding a material: write its module (dataclass, parameters, ``sample``/``eval`` kernels, a
``TYPE = MaterialType(...)``), add it to :data:`BUILTIN` below (its kind id is its position),
and test it. Nothing else in refnlos names materials.

This package imports no Dr.Jit (the kernels get it from their context) and nothing above the
options module, so the scene model can use it.
"""
from . import dielectric, diffuse, mirror, rough_dielectric, rough_mirror
from .registry import (ALIASES, TYPES, MaterialType, Param, Vertex, by_kind, get, of,
                       register, registered, types, unregister)
from .dielectric import BK7_SELLMEIER_B, BK7_SELLMEIER_C, Dielectric
from .diffuse import Diffuse
from .mirror import Mirror
from .rough_dielectric import RoughDielectric
from .rough_mirror import RoughMirror

#: The built-in material types, in kind order (the one registration line of a new material).
BUILTIN = (diffuse, mirror, dielectric, rough_mirror, rough_dielectric)
for _m in BUILTIN:
    register(_m.TYPE)
del _m

__all__ = ["MaterialType", "Param", "Vertex", "register", "unregister", "registered", "get",
           "of", "by_kind", "types", "TYPES", "ALIASES", "BUILTIN", "Diffuse", "Mirror",
           "Dielectric", "RoughMirror", "RoughDielectric", "BK7_SELLMEIER_B", "BK7_SELLMEIER_C"]
