"""Kernel helpers shared by the material modules (2D; REFERENCE §3, :mod:`.microfacet`).

Directions are world-space unit 2-vectors; ``nf`` is the geometric normal flipped to the side
the ray comes from, ``tf = perp(nf)`` the tangent, and local angles are signed,
θ = atan2(w·tf, w·nf). Every function takes the kernel context ``K`` (``K.dr``: Dr.Jit;
``K.Float``, ``K.UInt32``, ``K.Array2f``; ``K.g``: the scene arrays, here the microfacet tables
``mf_g1``, ``mf_norm``, ``mf_vndf``, ``mf_sigma``), so this module imports no Dr.Jit.
"""
from __future__ import annotations

import math

from . import microfacet as _mf

HALF_PI = 0.5 * math.pi


def perp(K, n):
    return K.Array2f(-n[1], n[0])


def local_angle(K, w, nf, tf):
    dr = K.dr
    return dr.atan2(dr.dot(w, tf), dr.dot(w, nf))


def sech2(K, x):
    dr = K.dr
    x = dr.minimum(dr.abs(x), 40.0)
    e = dr.exp(-x)
    return 4.0 * e * e / dr.square(1.0 + e * e)


def g1(K, theta, tab):
    """Smith masking G1(θ) of microfacet table ``tab`` (linear in the tabulated angle)."""
    dr, Float = K.dr, K.Float
    f = dr.minimum(dr.abs(theta) * ((_mf.N_G1 - 1) / HALF_PI), _mf.N_G1 - 1.0001)
    i0 = K.UInt32(f)
    w = f - Float(i0)
    base = tab * _mf.N_G1 + i0
    a = dr.gather(Float, K.g.mf_g1, base)
    b = dr.gather(Float, K.g.mf_g1, base + 1)
    return dr.fma(w, b - a, a)


def ndf(K, theta, tab, sigma):
    """D(θm) = c sech²(θm / 2σ²) of table ``tab``."""
    return K.dr.gather(K.Float, K.g.mf_norm, tab) * sech2(K, theta / (2.0 * sigma * sigma))


def sample_vndf(K, theta_i, u, tab):
    """θm ~ G1(i) max(0, i·m) D(m) / cos θi (tabulated inverse CDF, bilinear)."""
    dr, Float, g = K.dr, K.Float, K.g
    a = dr.minimum(dr.abs(theta_i), HALF_PI)
    uu = dr.select(theta_i >= 0, u, 1.0 - u)
    fi = dr.minimum(a * ((_mf.N_THETA_I - 1) / HALF_PI), _mf.N_THETA_I - 1.0001)
    fu = dr.minimum(uu * (_mf.N_U - 1), _mf.N_U - 1.0001)
    i0, j0 = K.UInt32(fi), K.UInt32(fu)
    wi_, wu = fi - Float(i0), fu - Float(j0)
    base = tab * (_mf.N_THETA_I * _mf.N_U) + i0 * _mf.N_U + j0
    v00 = dr.gather(Float, g.mf_vndf, base)
    v01 = dr.gather(Float, g.mf_vndf, base + 1)
    v10 = dr.gather(Float, g.mf_vndf, base + _mf.N_U)
    v11 = dr.gather(Float, g.mf_vndf, base + _mf.N_U + 1)
    v0 = dr.fma(wu, v01 - v00, v00)
    v1 = dr.fma(wu, v11 - v10, v10)
    v = dr.clip(dr.fma(wi_, v1 - v0, v0), -0.999999, 0.999999)
    sigma = dr.gather(Float, g.mf_sigma, tab)
    th = 2.0 * sigma * sigma * dr.atanh(v)
    return dr.select(theta_i >= 0, th, -th)


def fresnel_scatter(K, d, m, eta, u):
    """Smooth Fresnel interface with (micro)normal ``m`` facing the incoming side, η = n_i / n_t:
    reflect or refract with the Fresnel probability. Returns (wo, refracted)."""
    dr = K.dr
    cos_i = dr.clip(-dr.dot(d, m), 0.0, 1.0)
    sin2_t = eta * eta * (1.0 - cos_i * cos_i)
    tir = sin2_t >= 1.0
    cos_t = dr.safe_sqrt(1.0 - sin2_t)
    rs = (eta * cos_i - cos_t) / (eta * cos_i + cos_t)
    rp = (eta * cos_t - cos_i) / (eta * cos_t + cos_i)
    F = dr.select(tir, 1.0, 0.5 * (rs * rs + rp * rp))
    refract = u >= F
    wo_r = d + 2.0 * cos_i * m
    wo_t = eta * d + (eta * cos_i - cos_t) * m
    wo = dr.select(refract, wo_t, wo_r)
    return dr.normalize(wo), refract
