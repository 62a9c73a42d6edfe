"""The statistics and the disc-average reference of validation/cases_analytic.py.

Found while chasing the analytic/occlusion and analytic/grazing failures of the first full run
(max |z| 4.08 connect, 6.2 vicinity; grazing vicinity 4.7): the engine and the point-value
quadrature agree (a float64 brute-force midpoint rule with its own ray/segment visibility
matches the quadrature to 3e-6; the engine's connect mean over 2 × 16 seeds × 1.5e7 paths is
within 1e-4 of it), but (1) the z test compared a t statistic with 7 degrees of freedom against a
normal threshold, and (2) the disc average was off by 1.4 % at a SPAD whose disc holds a kink.
"""
import math
import re

import numpy as np

from validation import analytic as A
from validation import cases_analytic as C


def _null_trials(n_trials, n_seeds, n_rows, n_bins, sigma, bias=0.0, seed=0):
    rng = np.random.default_rng(seed)
    ref = np.ones((n_rows, n_bins))
    for _ in range(n_trials):
        yield ref * (1 + bias) + sigma * rng.standard_normal((n_seeds, n_rows, n_bins)), ref


def test_z_test_false_alarm_rate_matches_k():
    """Unbiased Gaussian seed runs (8 seeds, 64 independent rows): max |z| > 4 must be as rare
    as for 64 normal scores (1 − (1 − 6.3e-5)^64 = 0.4 %). Comparing the raw t statistic with 4
    fails 28 % of the trials (P(|t_7| > 4) = 5.2e-3 per row)."""
    n = 400
    fails = 0
    for runs, ref in _null_trials(n, 8, 64, 1, 0.01):
        r = C.compare_runs("t", runs, ref, out=None, delta_t_m=1.0, reference="-", notes="",
                           figure=False)
        fails += not r[0].passed
    # expected 1.6 failures; the raw-t test gives ~113
    assert fails <= 8, fails


def test_t_to_z_tail_probabilities():
    from scipy import stats

    t = np.array([-6.0, -2.0, 0.0, 1.0, 4.08, 6.2])
    z = C.t_to_z(t, 7)
    assert np.allclose(2 * stats.norm.sf(np.abs(z)), 2 * stats.t.sf(np.abs(t), 7), rtol=1e-9)
    assert np.all(np.sign(z) == np.sign(t)) and np.all(np.abs(z) <= np.abs(t))
    assert np.allclose(C.t_to_z(t, np.inf), t, rtol=1e-6)
    # the first run's failures were t statistics of 2.8, 3.5 normal-equivalent sigma
    assert abs(C.t_to_z(4.08, 7) - 2.83) < 0.01 and abs(C.t_to_z(6.2, 7) - 3.5) < 0.02


def test_l2_beyond_noise():
    """The binned L2 test measures the bias, not the seed noise: unbiased runs with a 2 % noise
    L2 pass the 1 % target; a 2 % bias with the same noise fails it."""
    for runs, ref in _null_trials(1, 8, 16, 500, 0.02 * math.sqrt(8), seed=3):
        r = C.compare_runs("t", runs, ref, out=None, delta_t_m=1.0, reference="-", notes="",
                           figure=False)
        raw = float(re.search(r"measured L2 ([0-9.e+-]+)", r[1].notes).group(1))
        assert abs(raw - 0.02) < 0.002, raw  # the raw L2 is the 2 % noise
        assert r[1].passed and r[1].measured < 0.005, r[1].measured
    for runs, ref in _null_trials(1, 8, 16, 500, 0.02 * math.sqrt(8), bias=0.02, seed=4):
        r = C.compare_runs("t", runs, ref, out=None, delta_t_m=1.0, reference="-", notes="",
                           figure=False)
        assert not r[1].passed and abs(r[1].measured - 0.02) < 0.003, r[1].measured


def test_disc_average_at_a_kink():
    """analytic/grazing SPAD 36: the segment's line crosses the wall inside its capture disc
    (H ∝ distance on one side, 0 on the other). The disc average must match a 4000-node
    midpoint rule (error ≈ 1.4e-2 · (24/4000)² = 5e-7); the unsplit 24-node rule was 1.4 % low."""
    sc = C.third_bounce_scene("grazing", full=False)
    r = sc.capture.capture_radius_m
    x36 = np.asarray(sc.spads.positions(), float)[36]
    one = sc.replace(spads=sc.spads.__class__(points=(tuple(x36),)))
    t = np.asarray(sc.wall.tangent, float)
    n = 4000
    u = -r + (np.arange(n) + 0.5) * (2 * r / n)
    fine = A.third_bounce_steady(sc, spads=x36[None] + u[:, None] * t).mean()
    avg = C.disc_average_third(one, r).sum()
    assert fine > 0
    assert abs(avg / fine - 1) < 1e-4, avg / fine - 1
    # the split point is where the segment's line meets the wall
    brk = C.disc_breaks(one)
    u36 = float((x36 - np.asarray(sc.wall.p0)) @ t)
    assert np.any(np.abs(brk - u36) < r)


def test_disc_average_smooth_unchanged():
    """Away from kinks the split rule is the plain 24-node midpoint rule (Line scene)."""
    from refnlos.scene import load_scene
    from refnlos.scene.model import SpadArray

    sc = load_scene("Line").replace(spads=SpadArray(count=4)).with_capture(
        bounce_min=3, bounce_max=3, delta_t_m=0.01, n_bins=1000)
    r = sc.capture.capture_radius_m
    spads = np.asarray(sc.spads.positions(), float)
    plain = A.third_bounce(sc, spads=C.disc_points(sc, spads, r, 24).reshape(-1, 2))
    plain = plain.reshape(24, 4, -1).mean(0)
    assert np.allclose(C.disc_average_third(sc, r), plain, rtol=1e-12, atol=0)
