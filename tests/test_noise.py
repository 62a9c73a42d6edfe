"""Sensor noise: Poisson statistics, jitter width, dark counts, pile-up, afterpulsing, seeding."""
import numpy as np
import pytest

from refnlos import noise
from refnlos.capture import Capture


def _cap(H, dt=0.003):
    H = np.atleast_2d(H)
    n = H.shape[0]
    pts = np.c_[np.full(n, 1.2), np.linspace(-0.5, 0.5, n)]
    return Capture(H=H, mode="confocal", spad_points=pts, spad_normals=np.tile([-1.0, 0], (n, 1)),
                   laser_points=pts, laser_normals=np.tile([-1.0, 0], (n, 1)),
                   laser_origin=(0, -0.6), sensor_origin=(0, -0.6), delta_t_m=dt)


def _fwhm(p, step):
    p = p / p.max()
    above = np.nonzero(p >= 0.5)[0]
    lo, hi = above[0], above[-1]
    xl = lo - 1 + (0.5 - p[lo - 1]) / (p[lo] - p[lo - 1])
    xr = hi + (p[hi] - 0.5) / (p[hi] - p[hi + 1])
    return (xr - xl) * step


def test_poisson_mean_and_variance():
    rng = np.random.default_rng(0)
    H = rng.random((40, 5000)) + 0.2
    photons = 2e6
    out = noise.add_noise(_cap(H), photons=photons, seed=7).H.astype(np.float64)
    mu = photons * H / H.sum()
    z = (out - mu) / np.sqrt(mu)
    n = z.size                                   # 200k bins, mean μ ≈ 10
    assert abs(z.mean()) < 5 / np.sqrt(n)
    assert abs(z.var() - 1.0) < 5 * np.sqrt(2.0 / n) + 0.01
    assert abs(out.sum() - photons) < 5 * np.sqrt(photons)
    assert np.all(out == np.round(out)) and out.min() >= 0


@pytest.mark.parametrize("fwhm_m", [0.02, 0.05, 0.12])
def test_jitter_fwhm_matches_request(fwhm_m):
    dt = 0.003
    H = np.zeros((1, 2001))
    H[0, 1000] = 1.0
    out = noise.jitter(H, dt, fwhm_m=fwhm_m)[0]
    assert out.sum() == pytest.approx(1.0, abs=1e-6)
    assert _fwhm(out, dt) == pytest.approx(fwhm_m, rel=0.03)
    t = (np.arange(2001) - 1000) * dt
    sigma = fwhm_m / 2.3548
    assert (out * t ** 2).sum() == pytest.approx(sigma ** 2 + dt ** 2 / 12, rel=0.01)


def test_jitter_picoseconds_and_linear_convolution():
    dt = 0.003
    assert noise.ps_to_m(166.782) == pytest.approx(0.05, rel=1e-4)   # 0.05 m is 167 ps
    H = np.zeros((2, 500))
    H[:, 250] = 1.0
    a = noise.jitter(H, dt, fwhm_m=0.05)
    b = noise.jitter(H, dt, fwhm_ps=noise.m_to_ps(0.05))
    np.testing.assert_allclose(a, b, atol=1e-15)
    # a pulse at the last bin loses the half beyond the window; nothing wraps to the start
    E = np.zeros((1, 500))
    E[0, 499] = 1.0
    e = noise.jitter(E, dt, fwhm_m=0.05)[0]
    k = noise.jitter_kernel(0.05, dt)
    assert e.sum() == pytest.approx(k[:len(k) // 2 + 1].sum(), rel=1e-12)
    assert e.sum() == pytest.approx(0.5 + 0.5 * k[len(k) // 2], rel=1e-5)
    assert np.all(e[:400] == 0)


def test_dark_counts_and_seeding():
    H = np.zeros((4, 3000))
    H[:, 1500] = 1.0
    c = _cap(H)
    out = noise.add_noise(c, photons=1000, dark_counts_per_bin=0.5, seed=1)
    bg = np.delete(out.H, 1500, axis=1)
    n = bg.size
    assert abs(bg.mean() - 0.5) < 5 * np.sqrt(0.5 / n)
    again = noise.add_noise(c, photons=1000, dark_counts_per_bin=0.5, seed=1)
    other = noise.add_noise(c, photons=1000, dark_counts_per_bin=0.5, seed=2)
    assert np.array_equal(out.H, again.H) and not np.array_equal(out.H, other.H)
    assert out.metadata["noise"]["photons"] == 1000
    assert out.metadata["noise"]["dark_counts_per_bin"] == 0.5
    assert out.metadata["noise"]["seed"] == 1
    assert "noise" not in c.metadata


def test_pileup_probabilities_closed_form_and_low_flux_limit():
    lam, C, n = 0.02, 1000, 300
    mu = np.full((1, n), lam * C)
    p = noise.pileup_probabilities(mu, C)[0]
    k = np.arange(n)
    np.testing.assert_allclose(p, (1 - np.exp(-lam)) * np.exp(-k * lam), rtol=1e-12)
    assert p.sum() == pytest.approx(1 - np.exp(-n * lam), rel=1e-12)
    # pile-up distorts a high-flux histogram toward early bins
    rng = np.random.default_rng(0)
    counts = noise.pileup_counts(np.tile(mu, (200, 1)), C, rng)
    assert counts.sum(axis=1).max() <= C
    early, late = counts[:, :50].mean(), counts[:, -50:].mean()
    assert early > 5 * late
    mean = counts.mean(axis=0)
    exp = C * p
    assert np.all(np.abs(mean - exp) < 5 * np.sqrt(exp / 200) + 1e-9)
    # low flux: pile-up ≈ Poisson with the same mean
    H = np.ones((50, 200))
    low = noise.add_noise(_cap(H), photons=500, pileup_cycles=100000, seed=3).H
    assert low.sum() == pytest.approx(500, abs=5 * np.sqrt(500))


def test_afterpulsing_adds_the_expected_fraction():
    H = np.zeros((100, 2000))
    H[:, 200] = 1.0
    c = _cap(H)
    base = noise.add_noise(c, photons=1e5, seed=4).H.sum()
    ap = noise.add_noise(c, photons=1e5, afterpulse_prob=0.05, afterpulse_delay_m=0.3, seed=4)
    extra = ap.H.sum() - base
    assert extra == pytest.approx(0.05 * 1e5, rel=5 * np.sqrt(5000) / 5000 + 0.02)
    assert ap.H[:, :200].sum() == 0           # causal


@pytest.mark.parametrize("kw,match", [
    (dict(jitter_fwhm_m=-0.01), "jitter_fwhm_m"),
    (dict(jitter_fwhm_ps=-3), "jitter_fwhm_ps"),
    (dict(jitter_fwhm_m=0.01, jitter_fwhm_ps=30), "either"),
    (dict(photons=-5), "photons"),
    (dict(photons=10, dark_counts_per_bin=-1), "dark_counts_per_bin"),
    (dict(photons=10, pileup_cycles=0), "pileup_cycles"),
    (dict(pileup_cycles=10), "photons"),
])
def test_bad_noise_settings(kw, match):
    with pytest.raises(ValueError, match=match):
        noise.add_noise(_cap(np.ones((2, 50))), **kw)


def test_bad_histograms():
    H = np.ones((2, 50))
    H[0, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        noise.add_noise(_cap(H), photons=10)
    with pytest.raises(ValueError, match="negative"):
        noise.add_noise(_cap(-np.ones((2, 50))), photons=10)
