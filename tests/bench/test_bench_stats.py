"""refnlos.bench.stats: the tests and intervals behind every regression verdict."""
import math

import numpy as np
import pytest
from scipy import stats as sps

from refnlos.bench import stats as S


def test_mann_whitney_matches_scipy_and_handles_degenerate_samples():
    a = [1.0, 1.1, 1.2, 1.3, 1.4]
    b = [1.5, 1.6, 1.7, 1.8, 1.9]
    r = S.mann_whitney(a, b)
    assert r["method"] == "exact"
    assert r["p"] == pytest.approx(2 / math.comb(10, 5))       # complete separation
    assert r["p"] == pytest.approx(S.min_attainable_p(5, 5))
    assert r["u"] == 25.0                                       # every b above every a
    rng = np.random.default_rng(1)
    x, y = rng.lognormal(0, 0.1, 40), rng.lognormal(0.05, 0.1, 40)
    ref = sps.mannwhitneyu(y, x, alternative="two-sided", method="asymptotic").pvalue
    assert S.mann_whitney(x, y)["p"] == pytest.approx(ref)
    assert S.mann_whitney([2.0] * 4, [2.0] * 4)["p"] == 1.0


def test_bootstrap_ratio_interval_covers_the_true_ratio_and_is_reproducible():
    rng = np.random.default_rng(2)
    a = 0.05 * rng.lognormal(0, 0.05, 30)
    b = 0.065 * rng.lognormal(0, 0.05, 30)
    r, lo, hi = S.bootstrap_ratio(a, b, seed=3)
    assert r == pytest.approx(np.median(b) / np.median(a))
    assert lo < 1.3 < hi and lo > 1.15 and hi < 1.45
    assert S.bootstrap_ratio(a, b, seed=3) == (r, lo, hi)
    # mean ratio
    rm, _, _ = S.bootstrap_ratio(a, b, stat="mean", seed=3)
    assert rm == pytest.approx(b.mean() / a.mean())
    with pytest.raises(ValueError, match="positive"):
        S.bootstrap_ratio([1.0, -1.0], [1.0, 2.0])


def test_cluster_bootstrap_sees_the_between_pass_spread():
    """Six passes whose offsets differ by ±10 %: resampling rounds alone would give a narrow
    interval; resampling whole passes gives one as wide as the offsets make it."""
    rng = np.random.default_rng(4)
    offs = np.exp(rng.normal(0, 0.10, 12))
    a = np.concatenate([o * rng.lognormal(0, 0.01, 5) for o in offs[:6]])
    b = np.concatenate([o * rng.lognormal(0, 0.01, 5) for o in offs[6:]])
    _, lo1, hi1 = S.bootstrap_ratio(a, b, seed=0)                       # as one pass each
    _, lo6, hi6 = S.bootstrap_ratio(a, b, seed=0, a_passes=[5] * 6, b_passes=[5] * 6)
    assert (hi6 - lo6) > 2 * (hi1 - lo1)
    assert S.split_passes(a, [5] * 6)[2].size == 5
    assert len(S.split_passes(a, [5, 5])) == 1          # does not add up: one pass


def test_holm_matches_the_textbook_values():
    p = [0.01, 0.04, 0.03, float("nan"), 0.005]
    adj = S.holm(p)
    assert np.isnan(adj[3])
    assert adj[[4, 0, 2, 1]] == pytest.approx([0.02, 0.03, 0.06, 0.06])


def test_spread_and_passes_needed():
    rng = np.random.default_rng(5)
    x = rng.lognormal(0, 0.08, 4000)
    assert S.robust_sd(x) == pytest.approx(0.08, rel=0.06)
    passes = [np.exp(rng.normal(o, 0.05, 50)) for o in rng.normal(0, 0.03, 40)]
    s_w, s_b = S.spread_components(passes)
    assert s_w == pytest.approx(0.05, rel=0.1) and s_b == pytest.approx(0.03, abs=0.012)
    quiet = S.passes_needed(0.02, 0.0, 5, 0.10)
    noisy = S.passes_needed(0.10, 0.03, 5, 0.10)
    assert quiet == 1 and noisy > quiet
    assert S.passes_needed(0.10, 0.03, 5, 0.10, family=100) > noisy   # stricter level
    assert S.passes_needed(0.10, 0.03, 5, 0.30) < noisy                 # larger change
    with pytest.raises(ValueError, match="change"):
        S.passes_needed(0.1, 0.0, 5, 0.0)


def test_pass_welch():
    a = [np.array([1.0, 1.01, 0.99]), np.array([1.02, 1.0, 1.01]), np.array([0.98, 1.0, 0.99])]
    b = [x * 1.3 for x in a]
    w = S.pass_welch(a, b)
    assert w["p"] < 1e-4 and w["n_a"] == 3 and w["t"] > 0
    assert math.isnan(S.pass_welch(a[:1], b)["p"])


def test_stratified_mann_whitney_and_paired_ratio():
    rng = np.random.default_rng(6)
    a, b = rng.lognormal(0, 0.1, 12), rng.lognormal(0.1, 0.1, 12)
    one = S.stratified_mann_whitney([a], [b])
    ref = sps.mannwhitneyu(b, a, alternative="two-sided", method="asymptotic",
                           use_continuity=False).pvalue
    assert one["p"] == pytest.approx(ref) and one["strata"] == 1
    # a drift of x3 between pairs does not matter to either; a 20 % slowdown inside each does
    drift = [1.0, 3.0, 0.5, 2.0, 1.5, 0.8]
    pa = [d * rng.lognormal(0, 0.03, 5) for d in drift]
    pb = [d * 1.2 * rng.lognormal(0, 0.03, 5) for d in drift]
    st = S.stratified_mann_whitney(pa, pb)
    assert st["p"] < 1e-6 and st["z"] > 0 and st["strata"] == 6
    assert S.mann_whitney(np.concatenate(pa), np.concatenate(pb))["p"] > 0.05   # unpaired: lost
    r, lo, hi = S.paired_ratio(pa, pb, seed=1)
    assert lo < r < hi and 1.1 < lo and hi < 1.3
    assert S.stratified_mann_whitney([[1.0, 1.0]], [[1.0, 1.0]])["p"] == 1.0
