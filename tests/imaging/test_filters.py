"""Filters: LoG vs MATLAB's fspecial('log'), Laplacian, phasor kernel and its two convolutions."""
import numpy as np
import pytest

from refnlos.imaging import filters


def _fspecial_log_loops(size, sigma):
    """MATLAB's fspecial('log') written out element by element (independent of the vectorised
    implementation)."""
    c = (size - 1) / 2.0
    g = np.zeros((size, size))
    for i in range(size):
        for j in range(size):
            g[i, j] = np.exp(-((i - c) ** 2 + (j - c) ** 2) / (2 * sigma ** 2))
    g[g < np.finfo(float).eps * g.max()] = 0
    g /= g.sum()
    h1 = np.zeros_like(g)
    for i in range(size):
        for j in range(size):
            r2 = (i - c) ** 2 + (j - c) ** 2
            h1[i, j] = g[i, j] * (r2 - 2 * sigma ** 2) / sigma ** 4
    return h1 - h1.sum() / size ** 2


@pytest.mark.parametrize("size,sigma", [(45, 1.5), (5, 0.5), (9, 2.0), (4, 1.0)])
def test_log_matches_fspecial_formula(size, sigma):
    k = filters.log_kernel(size, sigma)
    ref = _fspecial_log_loops(size, sigma)
    assert k.shape == (size, size)
    np.testing.assert_allclose(k, ref, rtol=1e-12, atol=1e-15)
    assert abs(k.sum()) < 1e-12 * np.abs(k).sum()
    np.testing.assert_allclose(k, k.T, atol=1e-15)


def test_log_matlab_documented_values():
    # MATLAB's documented output of fspecial('log') (defaults 5 x 5, sigma 0.5), 4 decimals
    k = filters.log_kernel(5, 0.5)
    assert k[2, 2] == pytest.approx(-4.9048, abs=1e-4)
    assert k[2, 1] == pytest.approx(0.7146, abs=1e-4)
    assert k[1, 1] == pytest.approx(0.3167, abs=1e-4)
    assert k[0, 0] == pytest.approx(0.0448, abs=1e-4)
    assert k[0, 1] == pytest.approx(0.0468, abs=1e-4)
    assert k[0, 2] == pytest.approx(0.0564, abs=1e-4)


def test_laplacian_kernel_and_image_filter():
    k = filters.laplacian_kernel()
    assert k[1, 1] == 8 and k.sum() == 0 and np.sum(k == -1) == 8
    img = np.zeros((7, 7))
    img[3, 3] = 1.0
    out = filters.filter_image(img, "laplacian")
    assert out[3, 3] == 8 and out[2, 3] == -1 and out[3, 3] == out.max()
    out = filters.filter_image(img, "log", 5, 0.5)   # −fspecial: positive at the point
    assert out[3, 3] == pytest.approx(4.9048, abs=1e-4)
    with pytest.raises(ValueError, match="log_sigma_px"):
        filters.log_kernel(5, -1.0)
    with pytest.raises(ValueError, match="log_size_px"):
        filters.log_kernel(0, 1.0)


def test_phasor_kernel_values():
    dt, lam, sig = 0.003, 0.03, 0.03
    K = filters.phasor_kernel(dt, lam, sig)
    m = len(K) // 2
    assert m == 30                                  # ceil(3σ/Δt)
    t = (np.arange(len(K)) - m) * dt
    np.testing.assert_allclose(np.abs(K), np.exp(-t ** 2 / (2 * sig ** 2)), rtol=1e-12)
    assert K[m] == 1.0
    # one wavelength = 10 bins: the carrier comes back to phase 0
    assert np.angle(K[m + 10]) == pytest.approx(0.0, abs=1e-9)
    assert np.angle(K[m + 5]) == pytest.approx(np.pi, abs=1e-9) or \
        np.angle(K[m + 5]) == pytest.approx(-np.pi, abs=1e-9)
    # tal's cycles parameterisation
    assert filters.phasor_sigma(0.06, cycles=4) == pytest.approx(0.04)


def test_phasor_direct_equals_fft():
    rng = np.random.default_rng(1)
    H = rng.random((5, 700)) * (rng.random((5, 700)) < 0.1)
    for lam, sig in [(0.03, 0.03), (0.02, 0.06), (0.1, 0.05)]:
        a = filters.phasor_filter(H, 0.003, lam, sig, method="direct")
        b = filters.phasor_filter(H, 0.003, lam, sig, method="fft")
        assert np.max(np.abs(a - b)) <= 1e-5 * np.max(np.abs(a))
        assert np.max(np.abs(a - b)) <= 1e-10 * np.max(np.abs(a))   # in fact to rounding


def test_phasor_single_precision_fft():
    """``single=True`` (float32 transforms, what reconstruct() feeds the float32 kernel) equals
    the float64 direct sum to float32 FFT rounding: pocketfft's error grows like ε·log2 L per
    transform (ε = 2⁻²⁴, L = 3456 for 3333 + 60 bins), three transforms and a product, so the
    bound is 4·ε·log2 L ≈ 3·10⁻⁶ of max|H_f| (measured ~3·10⁻⁷)."""
    rng = np.random.default_rng(2)
    H = (rng.random((8, 3333)) * (rng.random((8, 3333)) < 0.05)).astype(np.float32)
    for lam, sig in [(0.03, 0.03), (0.02, 0.06)]:
        a = filters.phasor_filter(H, 0.003, lam, sig, method="direct")
        b = filters.phasor_filter(H, 0.003, lam, sig, method="fft", single=True)
        assert b.dtype == np.complex64 and b.shape == H.shape
        assert np.max(np.abs(a - b)) <= 4 * 2.0 ** -24 * np.log2(3456) * np.max(np.abs(a))
        # a real kernel (Gaussian only): float32 result of the same accuracy
        K = filters.phasor_kernel(0.003, lam, sig).real
        c = filters.convolve_time(H, K, method="direct")
        d = filters.convolve_time(H, K, method="fft", single=True)
        assert d.dtype == np.float32
        assert np.max(np.abs(c - d)) <= 4 * 2.0 ** -24 * np.log2(3456) * np.max(np.abs(c))


def test_phasor_filter_of_a_delta_is_the_kernel():
    # linear, "same"-aligned convolution: a delta at bin 100 returns K centred there, and a
    # delta at bin 2 is truncated (not wrapped around)
    H = np.zeros((1, 300))
    H[0, 100] = 1.0
    H[0, 2] = 0.5
    K = filters.phasor_kernel(0.003, 0.03, 0.03)
    m = len(K) // 2
    out = filters.phasor_filter(H, 0.003, 0.03, 0.03)[0]
    np.testing.assert_allclose(out[100 - m:100 + m + 1], K, atol=1e-12)
    np.testing.assert_allclose(out[0:2 + m + 1], 0.5 * K[m - 2:], atol=1e-12)
    assert np.all(np.abs(out[300 - 40:]) < 1e-12)          # nothing wrapped from bin 2


def test_phasor_validation():
    with pytest.raises(ValueError, match="Nyquist"):
        filters.phasor_kernel(0.003, 0.005, 0.03)
    with pytest.raises(ValueError, match="wavelength_m"):
        filters.phasor_kernel(0.003, -0.03, 0.03)
    with pytest.raises(ValueError, match="sigma_m"):
        filters.phasor_kernel(0.003, 0.03, 0.0)
    with pytest.raises(ValueError, match="method"):
        filters.convolve_time(np.zeros((1, 10)), np.ones(3), method="magic")
