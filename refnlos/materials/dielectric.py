"""Dielectric: the smooth Fresnel interface (a delta BSDF), optionally dispersive (Sellmeier).

``ior`` is the index inside the closed shape (outside is 1); with Sellmeier coefficients
(λ in µm) n²(λ) = 1 + Σ B_i λ² / (λ² − C_i), used by dispersive renders. The continuation
reflects or refracts with the Fresnel probability (weight 1, or 0 when the sampled direction
leaves on the wrong side of the geometric normal); the interface uses the interpolated shading
normal of the segment. :func:`interface` is shared with :mod:`.rough_dielectric`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Tuple

from . import kernel as _k
from .registry import MaterialType, Param

#: Schott BK7 Sellmeier coefficients (REFERENCE §3).
BK7_SELLMEIER_B = (1.03961212, 0.231792344, 1.01046945)
BK7_SELLMEIER_C = (0.00600069867, 0.0200179144, 103.560653)


@dataclass(frozen=True)
class Dielectric:
    """Smooth dielectric interface (Fresnel reflection / refraction).

    ``ior`` is the index of refraction inside the closed shape (outside is 1). When Sellmeier
    coefficients are given (``sellmeier_b``, ``sellmeier_c``, λ in µm) the index depends on the
    wavelength, n²(λ) = 1 + Σ B_i λ² / (λ² − C_i), and ``ior`` is ignored by dispersive renders.
    """

    ior: float = 1.5
    sellmeier_b: Optional[Tuple[float, float, float]] = None
    sellmeier_c: Optional[Tuple[float, float, float]] = None

    def ior_at(self, wavelength_um: float) -> float:
        """Index of refraction at ``wavelength_um`` (µm): Sellmeier when given, else ``ior``."""
        if self.sellmeier_b is None:
            return self.ior
        lam2 = wavelength_um * wavelength_um
        n2 = 1.0 + sum(b * lam2 / (lam2 - c) for b, c in zip(self.sellmeier_b, self.sellmeier_c))
        return math.sqrt(n2)


def sellmeier_ior(K, m, lam, ior):
    """n(λ) = √(1 + Σ B_i λ² / (λ² − C_i)) of material m (λ in µm) where it has Sellmeier
    coefficients (Tantalum's function returns n²; this is its square root), else ``ior``."""
    dr, g = K.dr, K.g
    l2 = lam * lam
    n2 = K.Float(1.0) + 0.0 * lam
    bsum = K.Float(0.0) + 0.0 * lam
    for i in range(3):
        b = dr.gather(K.Float, g.mat_sell, m * 6 + i)
        c = dr.gather(K.Float, g.mat_sell, m * 6 + 3 + i)
        n2 += b * l2 / (l2 - c)
        bsum += b
    return dr.select(bsum > 0, dr.sqrt(dr.maximum(n2, 1.0)), ior)


def interface(K, v):
    """The interface frame of a dielectric vertex: (nn, tn, eta, n_t) — the shading normal on
    the incoming side, its tangent, η = n_cur / n_t and the index on the far side."""
    dr, g = K.dr, K.g
    ior = dr.gather(K.Float, g.mat_ior, v.m)
    if dr.hint(v.lam is not None and K.f.get("has_dispersion", False), mode='scalar'):
        ior = sellmeier_ior(K, v.m, v.lam, ior)
    d = v.d
    entering = dr.dot(d, v.ng) < 0
    sn0 = dr.gather(K.Array2f, g.seg_n0, v.seg)
    sn1 = dr.gather(K.Array2f, g.seg_n1, v.seg)
    nsh = dr.normalize(dr.lerp(sn0, sn1, dr.clip(v.hit_u, 0.0, 1.0)))
    nn = dr.select(entering, nsh, -nsh)
    nn = dr.select(dr.dot(d, nn) < 0, nn, v.nf)
    n_t = dr.select(entering, ior, 1.0)
    return nn, _k.perp(K, nn), v.n_cur / n_t, n_t


def sample(K, v, u1, u2):
    dr = K.dr
    nn, tn, eta, n_t = interface(K, v)
    wd, refr = _k.fresnel_scatter(K, v.d, nn, eta, u2)
    side = dr.dot(wd, v.nf)
    okd = dr.select(refr, side < 0, side > 0)
    return wd, dr.select(okd, 1.0, 0.0), dr.select(refr, n_t, v.n_cur)


def _check(m):
    b, c = m.sellmeier_b, m.sellmeier_c
    if (b is None) != (c is None):
        missing = "sellmeier_c" if c is None else "sellmeier_b"
        return (missing, None, "is required when the other Sellmeier coefficients are given "
                               "(3 numbers each)")
    if b is not None:
        for lam in (0.38, 0.55, 0.78):
            try:
                n = m.ior_at(lam)
            except (ValueError, ZeroDivisionError, OverflowError, TypeError):
                n = float("nan")
            if not (isinstance(n, float) and math.isfinite(n) and n > 0):
                return ("sellmeier_c", c, f"the Sellmeier formula gives no real positive index "
                                          f"at {lam} µm (C_i are in µm², e.g. BK7's)")
    return None


def _sellmeier(m):
    if m.sellmeier_b is None:
        return None
    return tuple(m.sellmeier_b) + tuple(m.sellmeier_c or ())


TYPE = MaterialType(
    name="dielectric", cls=Dielectric, aliases=("glass",), flatland_name="Dielectric",
    is_delta=True, transmissive=True,
    params=(Param("ior", 1.5, lo=0.0, lo_open=True, what="a positive index of refraction",
                  example="1.5"),
            Param("sellmeier_b", None, kind="triple", what="3 numbers B1..B3"),
            Param("sellmeier_c", None, kind="triple", what="3 numbers C1..C3 (µm²)")),
    sample=sample, colour="#17becf", check=_check, sellmeier=_sellmeier,
    presets={"sellmeier": {"bk7": {"sellmeier_b": BK7_SELLMEIER_B,
                                   "sellmeier_c": BK7_SELLMEIER_C}}})
