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


def excess_cdf_integral(e, r):
    """Φ(e) = ∫₀ᵉ P(r (sec φ − 1) ≤ x) dx, the integral of the CDF of a segment's excess delay
    e = τ − r (float64 arrays, e ≥ 0).

    With q = r / τ the CDF is P(τ' ≤ τ) = (2/π)(arccos q + q √(1 − q²)) (the mass of
    |φ| < arccos q under (2/π) cos² φ), and its integral from r is
    (2/π)(τ arccos q − q √(τ² − r²)); for large τ it tends to τ − 4r/π (the mean)."""
    import numpy as np

    e = np.maximum(np.asarray(e, dtype=np.float64), 0.0)
    tau = r + e
    q = r / tau
    return (2.0 / math.pi) * (tau * np.arccos(np.minimum(q, 1.0))
                              - q * np.sqrt(e * (2.0 * r + e)))


def excess_hat_masses(r, step_m, n):
    """The excess delay e = r (sec φ − 1) of a segment of in-plane length ``r`` as point masses
    at e = k · step_m, k = 0 … n − 1 (float64, shape (n,)): mass k is ∫ p(e) hat(e / step − k) de
    with the unit hat function, so the masses keep the total and the mean (linear
    interpolation of the density onto the grid); they are second differences of
    :func:`excess_cdf_integral`."""
    import numpy as np

    k = np.arange(n + 1, dtype=np.float64)
    phi = excess_cdf_integral(k * step_m, float(r))      # Φ(k step), k = 0 … n
    m = np.empty(n)
    m[0] = phi[1] / step_m
    m[1:] = (phi[2:] - 2.0 * phi[1:-1] + phi[:-2]) / step_m
    return np.maximum(m, 0.0)
