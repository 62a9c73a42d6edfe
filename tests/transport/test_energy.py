"""Conservation laws: geometric series in a closed diffuse enclosure, lossless mirrors and
dielectrics, slab delay (n − 1)·thickness and Fresnel transmission, TIR."""
import math

import numpy as np

from refnlos.scene.model import (Box, CaptureSettings, Dielectric, Diffuse, LaserDevice, Mirror,
                                 Polyline, RelayWall, Scene, Segment, SensorDevice, SpadArray)
from refnlos.transport import render
from refnlos.transport.render import _Run


def _enclosure(material, inner=()):
    """The relay wall x = 1.2 closed by a polyline into the square [-0.8, 1.2] x [-1, 1]."""
    pts = ((1.2, 1.0), (-0.8, 1.0), (-0.8, -1.0), (1.2, -1.0))
    return Scene(name="enclosure", objects=(Polyline(pts, material),) + tuple(inner),
                 spads=SpadArray(count=4),
                 capture=CaptureSettings(bounce_min=1, bounce_max=8, n_bins=100000,
                                         delta_t_m=0.003))


def _flux(scene, samples=100_000, **kw):
    cap = render(scene, samples=samples, seed=5, estimator="vicinity", tally=True, **kw)
    return np.array(cap.metadata["flux_per_bounce"])


def test_closed_diffuse_enclosure_geometric_series():
    a = 0.7
    sc = _enclosure(Diffuse(a)).replace(wall=RelayWall(material=Diffuse(a)))
    flux = _flux(sc)
    k = np.arange(1, 9)
    # Flux arriving at vertex k is exactly a^(k-1) per path (no leak, exact weights).
    np.testing.assert_allclose(flux[1:9], a ** (k - 1), rtol=2e-4)


def test_mirror_enclosure_conserves_energy():
    sc = _enclosure(Mirror(1.0)).replace(wall=RelayWall(material=Diffuse(1.0)))
    flux = _flux(sc)
    np.testing.assert_allclose(flux[1:9], 1.0, rtol=2e-4)


def test_dielectric_inside_enclosure_is_lossless():
    glass = (Box(-0.3, 0.3, -0.3, 0.3, Dielectric(1.5)),)
    sc = _enclosure(Diffuse(1.0), glass).replace(wall=RelayWall(material=Diffuse(1.0)))
    flux = _flux(sc)
    # Paths killed by shading-normal inconsistencies or leaks would lower this.
    np.testing.assert_allclose(flux[1:9], 1.0, rtol=1e-4)


def _slab_scene(with_slab, n=1.5, w=0.1):
    objs = [Segment((0.6, -0.6), (0.6, 0.6), Mirror(1.0))]
    if with_slab:
        objs.append(Box(0.8, 0.8 + w, -0.8, 0.8, Dielectric(n)))
    return Scene(name="slab", objects=tuple(objs), wall=RelayWall(material=Diffuse(1.0)),
                 spads=SpadArray(points=((1.2, 0.0),)),
                 laser=LaserDevice(origin=(0.0, 0.0), target=(1.2, 0.0)),
                 sensor=SensorDevice(origin=(0.0, 0.0)),
                 capture=CaptureSettings(bounce_min=3, bounce_max=7, n_bins=2000,
                                         capture_radius_m=0.01))


def test_slab_delay_and_fresnel_transmission():
    n, w, D = 1.5, 0.1, 0.6
    a = render(_slab_scene(False), samples=4_000_000, seed=7, estimator="vicinity")
    b = render(_slab_scene(True), samples=4_000_000, seed=8, estimator="vicinity")
    t = a.times_m
    ta = t[np.argmax(a.H[0])]
    late = t > ta - 0.05   # skip the earlier reflection off the slab's front face
    tb = t[late][np.argmax(b.H[0][late])]
    # Normal incidence, slab traversed twice: delay 2 (n - 1) w.
    assert abs((tb - ta) - 2 * (n - 1) * w) <= 1.5 * a.delta_t_m
    win = lambda cap, t0: cap.H[0][np.abs(t - t0) < 0.05].sum()
    Ea, Eb = win(a, ta), win(b, tb)
    F0 = ((n - 1) / (n + 1)) ** 2
    # Four interface transmissions and the paraxial focusing of the slab (2D: E ~ 1/distance).
    expect = (1 - F0) ** 4 * (2 * D) / (2 * D - 2 * w * (1 - 1 / n))
    rel_err = 3.0 / math.sqrt(a.metadata["samples"] * 2 * 0.01 * 0.5 / (2 * D))
    assert abs(Eb / Ea - expect) < max(0.03, rel_err), (Eb / Ea, expect)


def test_fresnel_and_total_internal_reflection():
    """The kernel's Fresnel sampler: refraction frequency = 1 − F(θ) (REFERENCE formula, float64)
    and no refraction beyond the critical angle."""
    from types import SimpleNamespace

    from refnlos.materials.kernel import fresnel_scatter

    sd_run = _Run(_slab_scene(True), 1, 0, "vicinity", None, None, None, None)
    T = sd_run.T
    dr = T.dr
    K = SimpleNamespace(dr=dr, Float=T.Float, UInt32=T.UInt32, Array2f=T.Array2f)
    n_u = 20000
    for eta, theta in ((1 / 1.5, 0.3), (1 / 1.5, 1.2), (1.5, 0.5), (1.5, 0.75), (1.5, 1.2)):
        d = T.Array2f(math.sin(theta), -math.cos(theta))
        m = T.Array2f(0.0, 1.0)
        u = (dr.arange(T.Float, n_u) + 0.5) / n_u
        dd = T.Array2f(dr.full(T.Float, d[0][0], n_u), dr.full(T.Float, d[1][0], n_u))
        wo, refr = fresnel_scatter(K, dd, m, T.Float(eta), u)
        frac = float(dr.sum(T.Float(dr.select(refr, 1.0, 0.0)))[0]) / n_u
        ci = math.cos(theta)
        s2 = eta ** 2 * (1 - ci ** 2)
        if s2 >= 1:
            assert frac == 0.0                           # TIR (critical angle asin(1/1.5) = 0.73)
            continue
        ct = math.sqrt(1 - s2)
        rs = (eta * ci - ct) / (eta * ci + ct)
        rp = (eta * ct - ci) / (eta * ct + ci)
        F = 0.5 * (rs * rs + rp * rp)
        assert abs(frac - (1 - F)) < 2e-4
        # Snell: sin θt = η sin θi on the refracted samples.
        wx = wo[0].numpy()[refr.numpy()]
        np.testing.assert_allclose(np.abs(wx), eta * math.sin(theta), rtol=1e-5)
