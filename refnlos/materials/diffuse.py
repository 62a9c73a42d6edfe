"""Diffuse: the two-sided Lambertian reflector, f = albedo / 2 (2D, REFERENCE §3)."""
from __future__ import annotations

from dataclasses import dataclass

from . import kernel as _k
from .registry import MaterialType, Param


@dataclass(frozen=True)
class Diffuse:
    """Two-sided Lambertian reflector, BRDF f = albedo / 2 (2D)."""

    albedo: float = 0.5


def sample(K, v, u1, u2):
    """Cosine-distributed wo on the side of ``nf``; weight = albedo."""
    dr = K.dr
    s = dr.fma(2.0, u1, -1.0)
    c = dr.safe_sqrt(1.0 - s * s)
    return c * v.nf + s * _k.perp(K, v.nf), v.alb, None


def eval(K, v, i, o, n):
    dr = K.dr
    ok = (dr.dot(i, n) > 0) & (dr.dot(o, n) > 0)
    return dr.select(ok, 0.5 * v.alb, 0.0)


TYPE = MaterialType(
    name="diffuse", cls=Diffuse, aliases=("lambertian",), flatland_name="Diffuse",
    params=(Param("albedo", 0.5, lo=0.0, hi=1.0, what="an albedo in [0, 1]", example="0.5"),),
    sample=sample, eval=eval, albedo_param="albedo", colour="#4d4d4d")
