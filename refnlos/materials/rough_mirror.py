"""Rough mirror: a conductor with the 2D sech² microfacet distribution (:mod:`.microfacet`).

Sampling draws the visible normal and reflects about it; the weight is R · G1(o) (bounded).
f(i, o) = R G1(i) G1(o) D(θh) |i·h| / (2 |i·n| |o·n|), θh = (θi + θo)/2.
"""
from __future__ import annotations

from dataclasses import dataclass

from . import kernel as _k
from .registry import MaterialType, Param


@dataclass(frozen=True)
class RoughMirror:
    """Rough conductor with Tantalum's sech² microfacet normal distribution of width ``roughness``."""

    roughness: float = 0.2
    reflectance: float = 1.0


def sample(K, v, u1, u2):
    dr = K.dr
    nf = v.nf
    tf = _k.perp(K, nf)
    ti = _k.local_angle(K, -v.d, nf, tf)
    tm = _k.sample_vndf(K, ti, u1, v.tab)
    to = 2.0 * tm - ti
    ok = dr.abs(to) < _k.HALF_PI
    s, c = dr.sincos(to)
    wo = c * nf + s * tf
    return wo, dr.select(ok, v.alb * _k.g1(K, to, v.tab), 0.0), None


def eval(K, v, i, o, n):
    dr = K.dr
    tf = _k.perp(K, n)
    ti = _k.local_angle(K, i, n, tf)
    to = _k.local_angle(K, o, n, tf)
    ci, co = dr.dot(i, n), dr.dot(o, n)
    th = 0.5 * (ti + to)
    f = (v.alb * _k.g1(K, ti, v.tab) * _k.g1(K, to, v.tab) * _k.ndf(K, th, v.tab, v.sig)
         * dr.abs(dr.cos(ti - th)) / (2.0 * ci * co))
    return dr.select((ci > 0) & (co > 0), f, 0.0)


TYPE = MaterialType(
    name="rough_mirror", cls=RoughMirror, flatland_name="RoughMirror", rough=True,
    params=(Param("roughness", 0.2, lo=0.0, lo_open=True, what="a positive roughness",
                  example="0.2"),
            Param("reflectance", 1.0, lo=0.0, hi=1.0, what="a reflectance in [0, 1]",
                  example="1.0")),
    sample=sample, eval=eval, albedo_param="reflectance", colour="#9467bd")
