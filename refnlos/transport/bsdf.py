"""BSDF sampling and evaluation in the kernel (2D; REFERENCE §3, :mod:`.microfacet`).

Directions are world-space unit 2-vectors. ``d`` is the *travel* direction of the incoming ray,
``nf`` the geometric normal flipped to the side the ray comes from, ``tf = perp(nf)`` the tangent.
Angles in the local frame are signed, θ = atan2(w·tf, w·nf).

Each ``sample_*`` returns ``(wo, weight, ok)`` with weight = f |cos θo| / pdf (the factor the flux
β is multiplied by). The ``eval_*`` functions return f(i, o) for i = the direction toward the light
(−d) and o the outgoing direction, both on the ``nf`` side (0 otherwise).
"""
from __future__ import annotations

import math

from . import microfacet as _mf

HALF_PI = 0.5 * math.pi


def make_bsdf(T, g):
    dr = T.dr
    Float, UInt32 = T.Float, T.UInt32
    Array2f = T.Array2f

    def perp(n):
        return Array2f(-n[1], n[0])

    def local_angle(w, nf, tf):
        return dr.atan2(dr.dot(w, tf), dr.dot(w, nf))

    def sech2(x):
        x = dr.minimum(dr.abs(x), 40.0)
        e = dr.exp(-x)
        return 4.0 * e * e / dr.square(1.0 + e * e)

    def g1(theta, tab):
        f = dr.minimum(dr.abs(theta) * ((_mf.N_G1 - 1) / HALF_PI), _mf.N_G1 - 1.0001)
        i0 = UInt32(f)
        w = f - Float(i0)
        base = tab * _mf.N_G1 + i0
        a = dr.gather(Float, g.mf_g1, base)
        b = dr.gather(Float, g.mf_g1, base + 1)
        return dr.fma(w, b - a, a)

    def ndf(theta, tab, sigma):
        return dr.gather(Float, g.mf_norm, tab) * sech2(theta / (2.0 * sigma * sigma))

    def sample_vndf(theta_i, u, tab):
        """θm ~ G1(i) max(0, i·m) D(m) / cos θi (tabulated inverse CDF, bilinear)."""
        a = dr.minimum(dr.abs(theta_i), HALF_PI)
        uu = dr.select(theta_i >= 0, u, 1.0 - u)
        fi = dr.minimum(a * ((_mf.N_THETA_I - 1) / HALF_PI), _mf.N_THETA_I - 1.0001)
        fu = dr.minimum(uu * (_mf.N_U - 1), _mf.N_U - 1.0001)
        i0, j0 = UInt32(fi), UInt32(fu)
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

    # -- samplers ------------------------------------------------------------------------
    def sample_diffuse(nf, u, albedo):
        s = dr.fma(2.0, u, -1.0)
        c = dr.safe_sqrt(1.0 - s * s)
        wo = c * nf + s * perp(nf)
        return wo, albedo

    def sample_mirror(d, ng, reflectance):
        return d - 2.0 * dr.dot(d, ng) * ng, reflectance

    def sample_rough_mirror(d, nf, u, reflectance, tab):
        tf = perp(nf)
        ti = local_angle(-d, nf, tf)
        tm = sample_vndf(ti, u, tab)
        to = 2.0 * tm - ti
        ok = dr.abs(to) < HALF_PI
        s, c = dr.sincos(to)
        wo = c * nf + s * tf
        return wo, dr.select(ok, reflectance * g1(to, tab), 0.0)

    def fresnel_scatter(d, m, eta, u):
        """Smooth Fresnel interface with (micro)normal ``m`` facing the incoming side.
        Returns (wo, refracted). η = n_i / n_t."""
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

    # -- evaluation ----------------------------------------------------------------------
    def eval_rough_mirror(i, o, nf, reflectance, tab, sigma):
        tf = perp(nf)
        ti = local_angle(i, nf, tf)
        to = local_angle(o, nf, tf)
        ci, co = dr.dot(i, nf), dr.dot(o, nf)
        th = 0.5 * (ti + to)
        f = (reflectance * g1(ti, tab) * g1(to, tab) * ndf(th, tab, sigma)
             * dr.abs(dr.cos(ti - th)) / (2.0 * ci * co))
        return dr.select((ci > 0) & (co > 0), f, 0.0)

    return dict(perp=perp, local_angle=local_angle, g1=g1, sample_vndf=sample_vndf,
                sample_diffuse=sample_diffuse, sample_mirror=sample_mirror,
                sample_rough_mirror=sample_rough_mirror, fresnel_scatter=fresnel_scatter,
                eval_rough_mirror=eval_rough_mirror)
