"""Extruded mode (z-invariant 3D, line source; REFERENCE §7): the delay kernel p_r, unchanged
steady state, one elevation per specular chain, and the transient of one segment against an
independent NumPy integration of the same path integral."""
import math

import numpy as np
from scipy import stats

from refnlos.scene.model import (CaptureSettings, Diffuse, LaserDevice, Mirror, RelayWall, Scene,
                                 Segment, SensorDevice, SpadArray)
from refnlos.transport import render
from refnlos.runtime.backend import types
from refnlos.transport.extrusion import MEAN_SEC, sec_phi

from _helpers import batch_estimates, mean_and_stderr


def cdf_sec(s):
    """P(sec φ ≤ s) for φ ~ (2/π) cos² φ: (2ψ + sin 2ψ) / π, ψ = arccos(1/s)."""
    s = np.maximum(np.asarray(s, float), 1.0)
    psi = np.arccos(1.0 / s)
    return (2 * psi + np.sin(2 * psi)) / np.pi


def _kernel_samples(n, seed):
    T = types("llvm")
    rng = T.PCG32(n, seed)
    u1 = rng.next_float32()
    u2 = rng.next_float32()
    return sec_phi(u1, u2).numpy().astype(np.float64)


def test_delay_kernel_mean_and_distribution():
    s = _kernel_samples(1_000_000, 7)
    assert np.all(s >= 1.0) and np.all(np.isfinite(s))
    m, se = s.mean(), s.std(ddof=1) / math.sqrt(len(s))
    assert abs(m - MEAN_SEC) < 4 * se, (m, MEAN_SEC, se)
    # KS against the analytic CDF of p_r (r = 1).
    ks = stats.kstest(s, cdf_sec)
    assert ks.pvalue > 1e-3, ks
    # Binned chi² over quantile bins of the analytic law (incl. the heavy tail).
    edges = np.concatenate([[1.0], np.interp(np.linspace(0.02, 0.98, 49),
                                             cdf_sec(np.linspace(1, 200, 400001)),
                                             np.linspace(1, 200, 400001)), [np.inf]])
    obs = np.histogram(s, edges)[0]
    exp = np.diff(np.concatenate([[0.0], cdf_sec(edges[1:-1]), [1.0]])) * len(s)
    chi2 = np.sum((obs - exp) ** 2 / exp)
    assert stats.chi2.sf(chi2, len(obs) - 1) > 1e-3, chi2


LINE = Segment((0.0, 0.2), (0.0, -0.2))


def _scene(n_bins=20000, dt=0.01, **cap):
    kw = dict(bounce_min=3, bounce_max=3, n_bins=n_bins, delta_t_m=dt)
    kw.update(cap)
    return Scene(name="line", objects=(LINE,), spads=SpadArray(count=8),
                 capture=CaptureSettings(**kw))


def test_steady_state_unchanged():
    # 200 m window: the p_r tail beyond it is ~ (4/3π)(r/200)^3, negligible.
    sc = _scene(bounce_max=4)
    a, _ = batch_estimates(sc, 400_000, 16, seed=31)
    b, cap = batch_estimates(sc, 400_000, 16, seed=32, extruded=True)
    assert cap.metadata["extruded"] is True
    ma, ea = mean_and_stderr(a.sum(-1))
    mb, eb = mean_and_stderr(b.sum(-1))
    z = np.abs(ma - mb) / np.hypot(ea, eb)
    assert np.all(z < 4), z
    # ... but the transient is later: mean delay grows.
    t = cap.times_m
    mean_t = lambda H: (H.sum(0) * t).sum() / H.sum()
    assert mean_t(b.mean(0)) > mean_t(a.mean(0)) + 0.5


def _expected_line_extruded(sc, n_nodes=100, n_phi=800):
    """NumPy: the third bounce of LINE (facing the wall, no occlusion) with independent
    elevations on both legs. Per node y (midpoint rule) the binned delay law is
    E_φ1[F_r2(edge − t0 − r1 sec φ1)], with φ1 at quantile midpoints (numerical inversion of
    its CDF) and F_r2 the analytic CDF of p_r: no Monte Carlo, independent of the kernel's
    sampler. Returns H[s, t] in refnlos normalisation and the 2D steady state."""
    cap, wall = sc.capture, sc.wall
    rho_w, rho_o = wall.material.albedo, LINE.material.albedo
    x0, xl = np.array(sc.laser.origin), np.array([1.2, 0.0])
    s0 = np.array(sc.sensor.origin)
    spads = np.asarray(sc.spads.positions(), float)
    nw = np.array(wall.normal, float)
    u = (np.arange(n_nodes) + 0.5) / n_nodes
    p0, p1 = np.array(LINE.p0), np.array(LINE.p1)
    y = p0 + u[:, None] * (p1 - p0)
    dl = np.linalg.norm(p1 - p0) / n_nodes
    ny = np.array([1.0, 0.0])     # LINE faces the wall
    grid = np.linspace(0, np.pi / 2, 200001)
    Fg = (2 * grid + np.sin(2 * grid)) / np.pi
    sec1 = 1.0 / np.cos(np.interp((np.arange(n_phi) + 0.5) / n_phi, Fg, grid))
    edges = cap.t_start_m + cap.delta_t_m * np.arange(cap.n_bins + 1)
    H = np.zeros((len(spads), cap.n_bins))
    steady = np.zeros(len(spads))
    v1 = y - xl
    r1 = np.linalg.norm(v1, axis=1)
    w1 = v1 / r1[:, None]
    g1 = (w1 @ nw) * (-(w1 @ ny))
    for si, xs in enumerate(spads):
        v2 = xs - y
        r2 = np.linalg.norm(v2, axis=1)
        w2 = v2 / r2[:, None]
        g2 = (w2 @ ny) * (-(w2 @ nw))
        w = (rho_w / 2) * (rho_o / 2) * (rho_w / 2) * g1 / r1 * g2 / r2 * dl
        steady[si] = w.sum()
        t0 = np.linalg.norm(x0 - xl) + np.linalg.norm(xs - s0)
        cdf = np.zeros(len(edges))
        for j in range(n_nodes):
            rest = (edges[None, :] - t0 - r1[j] * sec1[:, None]) / r2[j]
            cdf += w[j] * cdf_sec(rest).mean(0)
        H[si] = np.diff(cdf)
    return H, steady


def test_line_transient_matches_numpy_integration():
    from validation.analytic import third_bounce_steady

    sc = _scene(n_bins=400, dt=0.02)
    H_ref, steady = _expected_line_extruded(sc)
    # The NumPy integrand is the analytic third bounce (guard of the reference itself).
    np.testing.assert_allclose(steady, third_bounce_steady(sc), rtol=1e-3)
    est, cap = batch_estimates(sc, 3_200_000, 8, seed=33, extruded=True)
    H = est.mean(0)
    l2 = np.linalg.norm(H - H_ref) / np.linalg.norm(H_ref)
    # MC error of the kernel (from the batches) and of the NumPy reference (n_phi draws).
    se = np.linalg.norm(est.std(0, ddof=1) / math.sqrt(len(est))) / np.linalg.norm(H_ref)
    # A pure-noise difference over ~150 bins has l2 ≈ se (chi with ~150 dof: ±6 %); the
    # quadrature reference is within 0.2 % of a 4x / 4x finer one.
    assert l2 < 1.5 * se + 0.004, (l2, se)
    # Without extrusion the shape is far off (the test can fail).
    flat = render(sc, samples=200_000, seed=34).H
    assert np.linalg.norm(flat - H_ref) / np.linalg.norm(H_ref) > 0.3


def test_mirror_chain_shares_one_elevation():
    """x1 → mirror → wall (SPAD at the laser spot, normal incidence): the delay past the
    in-plane device legs is R sec φ with R = 1.2 m, one φ for the two-segment chain."""
    sc = Scene(name="mirror", objects=(Segment((0.6, -0.6), (0.6, 0.6), Mirror(1.0)),),
               wall=RelayWall(material=Diffuse(1.0)), spads=SpadArray(points=((1.2, 0.0),)),
               laser=LaserDevice(origin=(0.0, 0.0), target=(1.2, 0.0)),
               sensor=SensorDevice(origin=(0.0, 0.0)),
               capture=CaptureSettings(bounce_min=3, bounce_max=3, n_bins=400, delta_t_m=0.02,
                                       capture_radius_m=0.005))
    cap = render(sc, samples=1_000_000, seed=35, estimator="vicinity", extruded=True)
    h = cap.H[0].astype(np.float64)
    # Captured paths: each deposits β f / (2r) = 0.5 / 0.01 per traced path.
    n_eff = h.sum() * 1_000_000 / (0.5 / 0.01)
    edges = cap.t_start_m + cap.delta_t_m * np.arange(cap.n_bins + 1)
    R, t0 = 1.2, 2.4
    F_one = cdf_sec((edges[1:] - t0) / R)
    # Two independent elevations (what a per-segment draw would give), for contrast.
    s = 0.6 * _kernel_samples(1_000_000, 3) + 0.6 * _kernel_samples(1_000_000, 4)
    F_two = np.searchsorted(np.sort(s), edges[1:] - t0, side="right") / len(s)
    F = np.cumsum(h) / h.sum() * F_one[-1]
    ks_one, ks_two = np.abs(F - F_one).max(), np.abs(F - F_two).max()
    # Binned KS statistic against the one-φ law: below the 1 % critical value of n_eff paths.
    assert ks_one < 1.63 / math.sqrt(n_eff), (ks_one, n_eff)
    assert ks_two > 0.1, ks_two
