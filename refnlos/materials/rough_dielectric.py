"""Rough dielectric: a Fresnel interface with the 2D sech² microfacet distribution (a delta
vertex for the estimators: it is never connected). The visible microfacet normal is sampled, the
continuation reflects or refracts about it with the Fresnel factor of i·m, and the weight is
G1(o) (flux-conserving particle transport, :mod:`.microfacet`)."""
from __future__ import annotations

from dataclasses import dataclass

from . import kernel as _k
from .dielectric import interface
from .registry import MaterialType, Param


@dataclass(frozen=True)
class RoughDielectric:
    """Rough dielectric interface with Tantalum's sech² microfacet distribution."""

    roughness: float = 0.2
    ior: float = 1.5


def sample(K, v, u1, u2):
    dr = K.dr
    nn, tn, eta, n_t = interface(K, v)
    d = v.d
    ti = _k.local_angle(K, -d, nn, tn)
    tm = _k.sample_vndf(K, ti, u1, v.tab)
    sm, cm = dr.sincos(tm)
    mic = cm * nn + sm * tn
    wd, refr = _k.fresnel_scatter(K, d, mic, eta, u2)
    side = dr.dot(wd, v.nf)
    okd = dr.select(refr, side < 0, side > 0)
    to = _k.local_angle(K, wd, dr.select(refr, -nn, nn), tn)
    return wd, dr.select(okd, _k.g1(K, to, v.tab), 0.0), dr.select(refr, n_t, v.n_cur)


TYPE = MaterialType(
    name="rough_dielectric", cls=RoughDielectric, flatland_name="RoughDielectric",
    is_delta=True, transmissive=True, rough=True,
    params=(Param("roughness", 0.2, lo=0.0, lo_open=True, what="a positive roughness",
                  example="0.2"),
            Param("ior", 1.5, lo=0.0, lo_open=True, what="a positive index of refraction",
                  example="1.5")),
    sample=sample, colour="#2ca02c")
