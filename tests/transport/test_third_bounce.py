"""Third bounce of one Lambertian segment vs. the analytic quadrature (validation.analytic),
for both estimators, single and confocal; vicinity bias vs. r; exhaustive vs. singles."""
import numpy as np
import pytest

from refnlos.scene.model import Scene, Segment, SpadArray, CaptureSettings
from refnlos.transport import render
from validation.analytic import (third_bounce, third_bounce_confocal, third_bounce_exhaustive,
                                 third_bounce_steady)

from _helpers import batch_estimates, mean_and_stderr

PARALLEL = Segment((0.0, 0.2), (0.0, -0.2))
TILTED = Segment((0.5355, 0.2349), (0.3645, -0.2349))


def _scene(seg, n_spads=16, radius=0.0035, **cap):
    kw = dict(bounce_min=3, bounce_max=3, n_bins=3333, capture_radius_m=radius)
    kw.update(cap)
    return Scene(name="one-segment", objects=(seg,), spads=SpadArray(count=n_spads),
                 capture=CaptureSettings(**kw))


def _disc_average(scene, spad_points, radius_m, confocal=False, order=24):
    """The quantity the vicinity estimator estimates: the analytic H averaged over the disc of
    radius r along the wall, (1/2r) ∫ H(x_s + u t̂) du (Gauss-Legendre, ``order`` nodes); in
    confocal mode the laser spot stays at x_s."""
    P = np.asarray(spad_points, np.float64)
    tangent = (P[-1] - P[0]) / np.linalg.norm(P[-1] - P[0])
    u, w = np.polynomial.legendre.leggauss(order)
    rows = []
    for p in P:
        pts = p[None, :] + radius_m * u[:, None] * tangent[None, :]
        H = third_bounce(scene, laser_spot=tuple(p), spads=pts) if confocal else \
            third_bounce(scene, spads=pts)
        rows.append(0.5 * np.tensordot(w, H, 1))
    return np.array(rows)


#: Binned histograms: ||H − H_ref|| may exceed the Monte Carlo noise norm sqrt(Σ var(H̄)) (from
#: the 16 independent batches) by at most 25 %. The ratio of these norms concentrates at 1 when
#: H_ref is what the estimator estimates (measured 0.85–1.05 for every case below); with
#: hundreds of noisy bins its spread is a few per cent, so 1.25 is > 5 spreads, while a
#: reference the estimator does not estimate (the point value for vicinity r = 1 cm) gives 2.9–5.4.
MAX_L2_OVER_NOISE = 1.25


def _check(est, cap_, ref_ss, ref_H, k_sigma=4.0):
    mean, err = mean_and_stderr(est.sum(-1))
    # Per-SPAD time-integrated values within k standard errors (plus float32 rounding).
    z = np.abs(mean - ref_ss) / (err + 1e-6 * ref_ss)
    assert np.all(z < k_sigma), (z.max(), mean / ref_ss)
    # Binned shape: relative L2 of the full histogram against its Monte Carlo noise.
    H = cap_.H.astype(np.float64)
    l2 = np.linalg.norm(H - ref_H) / np.linalg.norm(ref_H)
    noise = np.sqrt(est.var(0, ddof=1).sum() / est.shape[0]) / np.linalg.norm(ref_H)
    assert l2 <= MAX_L2_OVER_NOISE * noise + 1e-5, (l2, noise)
    return z.max(), l2


@pytest.mark.parametrize("seg", [PARALLEL, TILTED], ids=["parallel", "tilted"])
def test_connect_single_matches_analytic(seg):
    sc = _scene(seg)
    est, cap = batch_estimates(sc, 400_000, 16, estimator="connect", seed=11)
    _check(est, cap, third_bounce_steady(sc), third_bounce(sc))


@pytest.mark.parametrize("seg", [PARALLEL, TILTED], ids=["parallel", "tilted"])
def test_vicinity_single_matches_analytic(seg):
    # r = 1 cm: the time-integrated bias is O(r^2) (below the MC error here), but the binned
    # histogram is smeared in time by the disc: compare it with the disc average.
    sc = _scene(seg, n_spads=8, radius=0.01)
    est, cap = batch_estimates(sc, 2_000_000, 16, estimator="vicinity", seed=12)
    _check(est, cap, third_bounce_steady(sc), _disc_average(sc, cap.spad_points, 0.01))


@pytest.mark.parametrize("estimator", ["connect", "vicinity"])
def test_confocal_matches_analytic(estimator):
    sc = _scene(PARALLEL, n_spads=4, radius=0.01)
    n = 200_000 if estimator == "connect" else 1_000_000
    est, cap = batch_estimates(sc, n, 16, estimator=estimator, mode="confocal", seed=13)
    ref = third_bounce_confocal(sc)
    ref_H = _disc_average(sc, cap.spad_points, 0.01, confocal=True) if estimator == "vicinity" \
        else ref
    _check(est, cap, ref.sum(-1), ref_H)
    assert cap.mode == "confocal" and np.allclose(cap.laser_points, cap.spad_points)


def test_vicinity_bias_shrinks_with_radius():
    """The vicinity estimator with radius r estimates the disc average (1/2r) ∫ H(x_s + u) du:
    check that (independent quadrature of the analytic H over the disc), that this bias is
    measurable at r = 0.4 m, and that at r = 0.05 m the estimate matches the point value."""
    ys = -0.3
    base = Scene(name="bias", objects=(PARALLEL,), spads=SpadArray(points=((1.2, ys),)),
                 capture=CaptureSettings(bounce_min=3, bounce_max=3, n_bins=3333))
    ref_point = third_bounce_steady(base)[0]
    out = {}
    for r in (0.4, 0.05):
        sc = base.with_capture(capture_radius_m=r)
        est, _ = batch_estimates(sc, 2_000_000, 16, estimator="vicinity", seed=14)
        m, e = mean_and_stderr(est.sum(-1))
        u, w = np.polynomial.legendre.leggauss(24)
        pts = np.stack([np.full(24, 1.2), ys + r * u], 1)
        disc = 0.5 * np.sum(w * third_bounce_steady(base, spads=pts))
        out[r] = (m[0], e[0], disc)
    m, e, disc = out[0.4]
    assert abs(m - disc) < 4 * e                         # estimates the disc average
    assert abs(disc - ref_point) > 4 * e                 # ... which is measurably biased
    m, e, disc = out[0.05]
    assert abs(m - ref_point) < 4 * e                    # small r: bias below the MC error
    assert abs(disc - ref_point) < 0.05 * abs(out[0.4][2] - ref_point)   # bias ~ r^2


def test_exhaustive_equals_stack_of_singles():
    lp = ((1.2, -0.2), (1.2, 0.25))
    sc = _scene(PARALLEL, n_spads=8).with_capture(laser_points=lp)
    ex = render(sc, mode="exhaustive", estimator="connect", samples=200_000, seed=3)
    assert ex.H.shape == (2, 8, 3333)
    ref = third_bounce_exhaustive(sc)
    for i, x in enumerate(lp):
        single = sc.replace(laser=sc.laser.__class__(origin=sc.laser.origin, target=x))
        one = render(single, estimator="connect", samples=200_000, seed=4)
        assert np.allclose(one.laser_points[0], x, atol=1e-9)
        a, b_ = ex.H[i].sum(-1), one.H.sum(-1)
        r = ref[i].sum(-1)
        # Both within a few % (MC, 2e5 paths) of the analytic value and of each other.
        assert np.allclose(a, r, rtol=0.03), (a / r)
        assert np.allclose(b_, r, rtol=0.03), (b_ / r)
