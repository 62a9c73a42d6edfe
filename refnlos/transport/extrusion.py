"""Extruded (z-invariant 3D, line-source) delays: the per-segment OPL kernel p_r (REFERENCE §7).

A z-invariant 3D scene lit by a line source along z (a thin emitter strip on the wall) and
sensed at points z = 0 is exactly the flatland path integral when every 2D segment of length r
gets the 3D length τ = r / cos φ, with the elevation φ drawn independently per segment from

    p(φ) = (2/π) cos² φ,   φ ∈ (−π/2, π/2),

i.e. τ has the density  p_r(τ) = 4 r³ / (π τ³ √(τ² − r²)),  τ > r,  mean 4r/π.

Derivation: with z = r tan φ the 3D geometry term of a z-invariant Lambertian segment,
(r cos θ₁ / R)(r cos θ₂ / R) / R², R² = r² (1 + tan² φ), integrated over dz = r sec² φ dφ, is
(cos θ₁ cos θ₂ / r) cos² φ dφ; the z-integral over φ gives π/2, which the (2/π) radiance rule of
the extruded scene cancels (steady state = flatland). The z-offsets of successive segments have
a unit Jacobian, so the φ are independent.

Sampler (exact, no rejection): t = tan φ has the density (2/π)(1 + t²)⁻², i.e. √3 t is
Student-t with 3 degrees of freedom. Bailey's polar method (1994) draws a Student-t variate
with ν dof as T = U √(ν (W^(−2/ν) − 1) / W) from a uniform point (U, V) of the unit disc,
W = U² + V². In polar coordinates (W ~ U(0, 1], U = √W cos 2πu₁) this is
T = cos(2πu₁) √(ν (W^(−2/ν) − 1)), so t = T / √ν with ν = 3 and

    1 / cos φ = √(1 + t²) = √(1 + cos²(2π u₁) (W^(−2/3) − 1)),   W = 1 − u₂ ∈ (0, 1].

Two uniforms per segment; the result is ≥ 1 and finite for every float32 input.
"""
from __future__ import annotations

import math

from ..runtime.backend import drjit as _drjit

dr = _drjit()

#: Mean of sec φ under p(φ) = (2/π) cos² φ (E[τ] = MEAN_SEC · r).
MEAN_SEC = 4.0 / math.pi


def sec_phi(u1, u2):
    """1 / cos φ for φ ~ (2/π) cos² φ on (−π/2, π/2), from two uniforms in [0, 1)."""
    c = dr.cos((2.0 * math.pi) * u1)
    w = 1.0 - u2                                   # (0, 1]
    t2 = c * c * (dr.exp((-2.0 / 3.0) * dr.log(w)) - 1.0)
    return dr.sqrt(1.0 + dr.maximum(t2, 0.0))


def sample_sec_phi(rng):
    """:func:`sec_phi` from two draws of the PCG32 ``rng``."""
    u1 = rng.next_float32()
    u2 = rng.next_float32()
    return sec_phi(u1, u2)
