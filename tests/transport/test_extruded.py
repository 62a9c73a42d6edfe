"""Extruded mode (z-invariant 3D, line source; REFERENCE §7): the delay kernel p_r, unchanged
steady state, one elevation per specular chain, and the transient of one segment against an
independent NumPy integration of the same path integral."""
import dataclasses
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
    a, _ = batch_estimates(sc, 400_000, 16, seed=31, estimator="connect")
    b, cap = batch_estimates(sc, 400_000, 16, seed=32, extruded=True, estimator="connect")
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
    est, cap = batch_estimates(sc, 3_200_000, 8, seed=33, extruded=True, estimator="connect")
    H = est.mean(0)
    l2 = np.linalg.norm(H - H_ref) / np.linalg.norm(H_ref)
    # MC error of the kernel (from the batches) and of the NumPy reference (n_phi draws).
    se = np.linalg.norm(est.std(0, ddof=1) / math.sqrt(len(est))) / np.linalg.norm(H_ref)
    # A pure-noise difference over ~150 bins has l2 ≈ se (chi with ~150 dof: ±6 %); the
    # quadrature reference is within 0.2 % of a 4x / 4x finer one.
    assert l2 < 1.5 * se + 0.004, (l2, se)
    # Without extrusion the shape is far off (the test can fail).
    flat = render(sc, samples=200_000, seed=34, estimator="connect").H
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


# -- the extruded bounce-3 quadrature (estimator "deterministic" / "auto" with extruded=True) --
def _two_leg_law(edges, t0, r1, r2, n_phi=4000):
    """CDF at ``edges`` of t0 + r1 sec φ1 + r2 sec φ2 (independent elevations): φ1 at n_phi
    quantile midpoints, φ2 through the analytic CDF (as :func:`_expected_line_extruded`)."""
    grid = np.linspace(0, np.pi / 2, 400001)
    Fg = (2 * grid + np.sin(2 * grid)) / np.pi
    sec1 = 1.0 / np.cos(np.interp((np.arange(n_phi) + 0.5) / n_phi, Fg, grid))
    return cdf_sec((edges[None, :] - t0 - r1 * sec1[:, None]) / r2).mean(0)


def test_extruded_delays_of_single_contributions_match_the_two_leg_law():
    from refnlos.transport.deterministic import EXTRUDED_LOG_STEP, extruded_delays

    dt, n_bins, t_start = 0.003, 1200, 0.5
    edges = t_start + dt * np.arange(n_bins + 1)
    # lengths between the classes (ln r / log step not integer), one contribution per row
    cases = [(1.7, 0.43, 0.61), (2.02, 1.0, 1.0), (1.0, 0.05, 1.9), (2.3, 1.31, 0.27)]
    value = np.array([1.0, 2.5, 0.5, 1.0])
    t0, r1, r2 = (np.array(c) for c in zip(*cases))
    # t_flat: the in-plane OPL t0 + r1 + r2
    H = extruded_delays(value, t0 + r1 + r2, r1, r2, np.arange(4), 4, n_bins, dt, t_start)
    for k, (a, b, c) in enumerate(cases):
        want = value[k] * np.diff(_two_leg_law(edges, a, b, c))
        l2 = np.linalg.norm(H[k] - want) / np.linalg.norm(want)
        # interpolation between classes: O(log_step²) (~1 % of the density at most, in the far
        # tail); the node reference is within ~0.1 % of a finer one
        assert l2 < 0.02 * (EXTRUDED_LOG_STEP / 0.2) ** 2 + 0.003, (k, l2)
        # mass: all that arrives inside the window, none before t0
        assert abs(H[k].sum() - want.sum()) < 1e-3 * value[k], (k, H[k].sum(), want.sum())
        early = edges[1:] <= a + b + c - dt
        assert np.abs(H[k][early]).max() < 1e-6 * H[k].max()    # (float32 FFT rounding)


def test_extruded_quadrature_matches_numpy_integration():
    sc = _scene(n_bins=400, dt=0.02)
    H_ref, steady = _expected_line_extruded(sc)
    cap = render(sc, samples=1000, seed=1, estimator="deterministic", extruded=True)
    assert cap.metadata["estimator_per_bounce"] == {"3": "deterministic"}
    assert cap.metadata["paths_traced"] == 0           # bounce 3 alone: nothing left to trace
    H = cap.H.astype(np.float64)
    l2 = np.linalg.norm(H - H_ref) / np.linalg.norm(H_ref)
    # the NumPy reference is within 0.2 % of a 4x / 4x finer one (see the Monte Carlo test);
    # the quadrature's own error (sub-steps, length classes) is ~0.1 %
    assert l2 < 0.005, l2
    np.testing.assert_allclose(H.sum(-1), H_ref.sum(-1), rtol=2e-3)
    # auto is the same quadrature; the flatland quadrature is far off (the test can fail)
    auto = render(sc, samples=1000, seed=2, extruded=True)
    assert auto.metadata["estimator_used"] == "deterministic"
    np.testing.assert_array_equal(auto.H, cap.H)
    flat = render(sc, samples=1000, seed=1, estimator="deterministic").H
    assert np.linalg.norm(flat - H_ref) / np.linalg.norm(H_ref) > 0.3


def _occluding_scene(mode="single", n_spads=6):
    """Two boxes (Flatland's scene: self-occlusion and mutual shadows), coarse bins."""
    import refnlos

    sc = refnlos.load_scene("Two boxes")
    sc = sc.with_capture(bounce_min=3, bounce_max=3, n_bins=300, delta_t_m=0.02, mode=mode)
    return dataclasses.replace(sc, spads=dataclasses.replace(sc.spads, count=n_spads))


def test_extruded_quadrature_matches_connect_with_occlusion():
    sc = _occluding_scene()
    Q = render(sc, samples=1, estimator="deterministic", extruded=True).H.astype(np.float64)
    est, _ = batch_estimates(sc, 3_200_000, 32, seed=41, extruded=True, estimator="connect")
    # compare on 20 coarse windows of 15 bins per SPAD: z of the Monte Carlo mean (32 batches;
    # 96 batches of 250 000 paths give max |z| 2.2 and window differences ≤ 0.24 %)
    coarse = lambda H: H.reshape(*H.shape[:-1], 20, 15).sum(-1)  # noqa: E731
    m, se = mean_and_stderr(coarse(est))
    q = coarse(Q)
    big = m > 0.02 * m.max()             # windows with signal (relative error well defined)
    z = (q - m)[big] / se[big]
    assert np.all(np.abs(z) < 5), np.abs(z).max()
    assert abs(np.mean(z)) < 4 / math.sqrt(big.sum()) + 0.3, np.mean(z)   # no common offset
    # and the whole transient: the difference is the Monte Carlo noise
    l2 = np.linalg.norm(Q - est.mean(0)) / np.linalg.norm(Q)
    noise = np.linalg.norm(est.std(0, ddof=1)) / math.sqrt(len(est)) / np.linalg.norm(Q)
    assert l2 < 1.3 * noise + 0.004, (l2, noise)


def test_extruded_quadrature_modes_and_chunks_agree(monkeypatch):
    from refnlos.transport import deterministic, setup_cache

    sc = _occluding_scene(n_spads=4)
    ex = render(sc, samples=1, estimator="deterministic", extruded=True, mode="exhaustive").H
    conf = render(sc, samples=1, estimator="deterministic", extruded=True, mode="confocal").H
    # confocal (one SPAD per lane) is the diagonal of exhaustive (every SPAD per lane)
    diag = np.stack([ex[i, i] for i in range(4)])
    np.testing.assert_allclose(conf, diag, rtol=1e-5, atol=1e-6 * diag.max())
    # spots in chunks of a few pairs give the same H
    monkeypatch.setattr(deterministic, "EXTRUDED_CHUNK_PAIRS", 3000)
    setup_cache.clear()
    ex2 = render(sc, samples=1, estimator="deterministic", extruded=True, mode="exhaustive").H
    np.testing.assert_allclose(ex2, ex, rtol=1e-5, atol=1e-6 * ex.max())


def test_extruded_auto_with_higher_orders_matches_connect():
    # bounces 3–4: auto = extruded quadrature (3) + extruded connect paths (4, its bounce-3
    # connections skipped) against extruded connect for both orders. Three segments (ρ = 0.8,
    # joined at angles): bounce 4 is 1.7 % of bounce 3 here.
    import refnlos

    sc = refnlos.load_scene("Three segments").with_capture(
        bounce_min=3, bounce_max=4, n_bins=300, delta_t_m=0.02)
    sc = dataclasses.replace(sc, spads=dataclasses.replace(sc.spads, count=6))
    a, cap = batch_estimates(sc, 800_000, 16, seed=43, extruded=True)
    assert cap.metadata["estimator_per_bounce"] == {"3": "deterministic", "4": "connect"}
    b, _ = batch_estimates(sc, 800_000, 16, seed=44, extruded=True, estimator="connect")
    coarse = lambda H: H.reshape(*H.shape[:-1], 20, 15).sum(-1)  # noqa: E731
    ma, ea = mean_and_stderr(coarse(a))
    mb, eb = mean_and_stderr(coarse(b))
    big = mb > 0.02 * mb.max()
    z = (ma - mb)[big] / np.hypot(ea, eb)[big]
    assert np.all(np.abs(z) < 5), np.abs(z).max()
    assert abs(np.mean(z)) < 4 / math.sqrt(big.sum()) + 0.3, np.mean(z)
    # the quadrature removes the bounce-3 noise: auto's batches scatter less (~0.12×), but
    # not zero (its bounce-4 paths)
    assert 0 < np.median(ea[big] / eb[big]) < 0.5
