"""Mirror: the perfect specular reflector (a delta BSDF), weight = reflectance."""
from __future__ import annotations

from dataclasses import dataclass

from .registry import MaterialType, Param


@dataclass(frozen=True)
class Mirror:
    """Perfect specular reflector, wo = (-wi.x, wi.y) in the local frame, weight = reflectance."""

    reflectance: float = 1.0


def sample(K, v, u1, u2):
    d, ng = v.d, v.ng
    return d - 2.0 * K.dr.dot(d, ng) * ng, v.alb, None


TYPE = MaterialType(
    name="mirror", cls=Mirror, flatland_name="Mirror", is_delta=True,
    params=(Param("reflectance", 1.0, lo=0.0, hi=1.0, what="a reflectance in [0, 1]",
                  example="1.0"),),
    sample=sample, albedo_param="reflectance", colour="#1f77b4")
