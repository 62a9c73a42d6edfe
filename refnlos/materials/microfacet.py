"""2D microfacet model of the rough materials: Tantalum's sech² distribution made physical.

Tantalum samples the microfacet angle θm with density ∝ sech²(θm / 2σ²), truncated to the normals
visible from wi, and weights the sample by 1 (no masking, no D/pdf factor), which is neither
reciprocal nor energy-bounded (REFERENCE §3). refnlos keeps the *shape* of the distribution and
builds a proper 2D microfacet BSDF around it:

- Normal distribution D(θm) = c · sech²(θm / 2σ²) on (−π/2, π/2), with c chosen so that the
  projected area is one, ∫ D(θm) cos θm dθm = 1.
- Smith masking for a 1D height field: G1(θ) = 1 / (1 + Λ(θ)) with
  Λ(θ) = (1/a) ∫_{atan a}^{π/2} (sin θ' − a cos θ') D(θ') dθ', a = cot |θ| (Smith 1967 written in
  the microfacet angle; the slope density is P(s) = D cos³ θm). The uncorrelated
  G2(i, o) = G1(i) G1(o) is symmetric.
- BSDF (reflection): f(i, o) = R · G1(i) G1(o) D(θh) |i·h| / (2 |i·n| |o·n|), θh = (θi + θo)/2
  (the 2D Jacobian dθh/dθo = 1/2 replaces 3D's 1/(4 |o·h|)). It is reciprocal by construction.
- Sampling: the distribution of *visible* normals p(θm | i) = G1(i) max(0, i·m) D(θm) / |i·n|,
  inverted by a tabulated CDF. With o the mirror direction about m, the Monte Carlo weight is
  f |o·n| / p(θo) = R · G1(o) ≤ R: bounded, and E[weight] = R (1 − masking loss).
  Rough dielectrics choose reflection/refraction about m with the Fresnel factor of i·m and carry
  the same weight G1(o) (flux-conserving particle transport).

Tables (per distinct roughness): G1 on 1025 angles in [0, π/2], and the VNDF inverse CDF on
65 × 257 nodes (θi ≥ 0; negative θi by symmetry) stored as v = tanh(θm / 2σ²) (Tantalum's
sampling variable, in which the inverse CDF is nearly linear), interpolated bilinearly and mapped
back with θm = 2σ² atanh(v). The sampled density
therefore matches the analytic VNDF only up to the interpolation error (≈1e-4 relative on
E[weight]); everything else is analytic.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

N_G1 = 1025
N_THETA_I = 65
N_U = 257
_N_FINE = 8193
_trapz = getattr(np, "trapezoid", None) or np.trapz


@dataclass
class MicrofacetTables:
    roughness: np.ndarray   # (K,)
    norm: np.ndarray        # (K,) c of D = c sech²(θ/2σ²)
    g1: np.ndarray          # (K, N_G1) G1 at θ = linspace(0, π/2, N_G1)
    vndf: np.ndarray        # (K, N_THETA_I, N_U) tanh(θm/2σ²) at θi = linspace(0, π/2, N_THETA_I), u = linspace(0, 1, N_U)


def d_unnormalised(theta_m, roughness):
    """sech²(θm / 2σ²)."""
    x = np.asarray(theta_m, float) / (2.0 * roughness * roughness)
    return 1.0 / np.cosh(np.clip(x, -350, 350)) ** 2


def norm_constant(roughness: float) -> float:
    th = np.linspace(-np.pi / 2, np.pi / 2, _N_FINE)
    return 1.0 / _trapz(d_unnormalised(th, roughness) * np.cos(th), th)


def ndf(theta_m, roughness: float):
    """D(θm), normalised to unit projected area."""
    return norm_constant(roughness) * d_unnormalised(theta_m, roughness)


def smith_lambda(theta, roughness: float) -> np.ndarray:
    """Λ(θ) of the 2D sech² distribution (by quadrature, vectorised in chunks)."""
    c = norm_constant(roughness)
    theta = np.abs(np.atleast_1d(np.asarray(theta, float))).ravel()
    out = np.zeros_like(theta)
    out[theta >= np.pi / 2] = np.inf
    idx = np.nonzero((theta > 0) & (theta < np.pi / 2))[0]
    s = np.linspace(0.0, 1.0, 2049)
    for k in range(0, len(idx), 512):
        ii = idx[k:k + 512]
        a = 1.0 / np.tan(theta[ii])
        lo = np.arctan(a)
        th = lo[:, None] + (np.pi / 2 - lo)[:, None] * s[None, :]
        integ = (np.sin(th) - a[:, None] * np.cos(th)) * c * d_unnormalised(th, roughness)
        out[ii] = _trapz(integ, th, axis=1) / a
    return out


def g1(theta, roughness: float) -> np.ndarray:
    lam = smith_lambda(theta, roughness)
    return np.where(np.isinf(lam), 0.0, 1.0 / (1.0 + np.where(np.isinf(lam), 0.0, lam)))


def eval_reflection(theta_i, theta_o, roughness: float, reflectance: float = 1.0):
    """f(θi, θo) of the rough mirror (angles signed, w.r.t. the normal; both above the surface)."""
    theta_i = np.asarray(theta_i, float)
    theta_o = np.asarray(theta_o, float)
    th = 0.5 * (theta_i + theta_o)
    val = (reflectance * g1(theta_i, roughness) * g1(theta_o, roughness) * ndf(th, roughness)
           * np.abs(np.cos(theta_i - th)) / (2 * np.abs(np.cos(theta_i)) * np.abs(np.cos(theta_o))))
    return val


def _vndf_rows(roughness: float) -> np.ndarray:
    c = norm_constant(roughness)
    rows = np.empty((N_THETA_I, N_U))
    u = np.linspace(0.0, 1.0, N_U)
    for k, ti in enumerate(np.linspace(0.0, np.pi / 2, N_THETA_I)):
        ti = min(ti, np.pi / 2 - 1e-4)
        lo, hi = max(-np.pi / 2, ti - np.pi / 2), min(np.pi / 2, ti + np.pi / 2)
        th = np.linspace(lo, hi, _N_FINE)
        pdf = np.maximum(np.cos(th - ti), 0.0) * c * d_unnormalised(th, roughness)
        cdf = np.concatenate([[0.0], np.cumsum(0.5 * (pdf[1:] + pdf[:-1]) * np.diff(th))])
        if cdf[-1] <= 0:
            rows[k] = np.tanh(np.linspace(lo, hi, N_U) / (2 * roughness ** 2))
            continue
        cdf /= cdf[-1]
        # Strictly increasing for interpolation.
        keep = np.concatenate([[True], np.diff(cdf) > 0])
        rows[k] = np.interp(u, cdf[keep], np.tanh(th[keep] / (2 * roughness ** 2)))
    return rows


def build_tables(roughness: Sequence[float]) -> MicrofacetTables:
    rough = np.asarray(list(roughness), float)
    tg = np.linspace(0.0, np.pi / 2, N_G1)
    return MicrofacetTables(
        roughness=rough,
        norm=np.array([norm_constant(r) for r in rough]),
        g1=np.stack([g1(tg, r) for r in rough]),
        vndf=np.stack([_vndf_rows(r) for r in rough]),
    )
