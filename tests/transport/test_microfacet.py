"""The 2D sech² microfacet model: Smith normalisation, reciprocity, white furnace (kernel
sampler vs. quadrature of the BSDF eval), rough-mirror wall in the connect estimator."""
import math

import numpy as np
import pytest

from refnlos.scene.model import (CaptureSettings, RelayWall, RoughMirror, Scene, Segment,
                                 SpadArray)
from refnlos.transport import microfacet as mf
from refnlos.transport import render
from refnlos.transport.render import _Run


@pytest.mark.parametrize("sigma", [0.2, 0.5])
def test_smith_projected_area(sigma):
    th = np.linspace(-np.pi / 2, np.pi / 2, 20001)
    for ti in (0.0, 0.6, 1.3):
        val = np.trapz(mf.g1(ti, sigma) * np.maximum(np.cos(th - ti), 0) * mf.ndf(th, sigma), th)
        assert abs(val - math.cos(ti)) < 1e-6


def test_reciprocity():
    rng = np.random.default_rng(0)
    a, b = rng.uniform(-1.4, 1.4, 50), rng.uniform(-1.4, 1.4, 50)
    np.testing.assert_allclose(mf.eval_reflection(a, b, 0.4), mf.eval_reflection(b, a, 0.4),
                               rtol=1e-12)


@pytest.mark.parametrize("sigma", [0.25, 0.5])
def test_white_furnace_kernel_sampler(sigma):
    """E[weight] of the kernel's VNDF sampler equals ∫ f cos θo dθo of the eval (independent
    quadrature), every weight is <= 1, and the loss is the masking loss (> 0 at grazing)."""
    sc = Scene(objects=(Segment((0, 0.2), (0, -0.2), RoughMirror(sigma, 1.0)),),
               spads=SpadArray(count=2))
    run = _Run(sc, 1, 0, "vicinity", None, None, None, None)
    from types import SimpleNamespace

    from refnlos.materials import Vertex, rough_mirror

    T = run.T
    dr = T.dr
    K = SimpleNamespace(dr=dr, g=run.kernel.g, Float=T.Float, UInt32=T.UInt32,
                        Array2f=T.Array2f)
    n = 200_000
    for ti in (0.2, 0.9, 1.35):
        d = T.Array2f(dr.full(T.Float, math.sin(ti), n), dr.full(T.Float, -math.cos(ti), n))
        nf = T.Array2f(0.0, 1.0)
        u = (dr.arange(T.Float, n) + 0.5) / n
        v = Vertex(d=d, nf=nf, alb=T.Float(1.0), tab=T.UInt32(0))
        wo, w, _ = rough_mirror.sample(K, v, u, None)
        w = w.numpy()
        assert w.max() <= 1.0 + 1e-6
        th_o = np.linspace(-np.pi / 2 + 1e-6, np.pi / 2 - 1e-6, 20001)
        albedo = np.trapz(mf.eval_reflection(ti, th_o, sigma) * np.cos(th_o), th_o)
        assert abs(w.mean() - albedo) < 2e-3, (ti, w.mean(), albedo)
        if ti > 1.3:
            assert albedo < 0.99


def test_rough_wall_connect_equals_vicinity():
    """With a rough-mirror relay wall, the connect estimator (eval toward x_s0) agrees with the
    vicinity estimator (a different code path) on the time-integrated third bounce."""
    sc = Scene(objects=(Segment((0.0, 0.2), (0.0, -0.2)),), spads=SpadArray(count=4),
               wall=RelayWall(material=RoughMirror(0.5, 1.0)),
               capture=CaptureSettings(bounce_min=3, bounce_max=3, capture_radius_m=0.01))
    a = render(sc, estimator="connect", samples=400_000, seed=1).steady_state()
    v = render(sc, estimator="vicinity", samples=4_000_000, seed=2).steady_state()
    assert np.all(a > 0)
    np.testing.assert_allclose(v, a, rtol=0.08)
