"""Filters of Flatland's imaging pipeline (REFERENCE §5), as plain functions on arrays.

- :func:`phasor_kernel` / :func:`phasor_filter`: the phasor-field virtual illumination
  K(t) = exp(−t²/(2σ²)) · exp(i 2π t/λ), convolved along time (the last axis) of H.
  Two implementations, ``method="direct"`` (tap-by-tap sum) and ``method="fft"``, agree to float
  rounding. Both are *linear* convolutions aligned so that output bin n is centred on input bin n
  ("same" mode). Flatland writes the kernel on t ∈ [0, T] centred at T/2; here t is measured from
  the kernel centre, which only changes the complex field by the constant phase e^{iπT/λ}.
- :func:`laplacian_kernel` (3×3, 8 at the centre, −1 around) and :func:`log_kernel` (MATLAB's
  ``fspecial('log', size, sigma)`` formula, including its zero-sum step) for image space, and
  :func:`filter_image` to apply them (``scipy.ndimage.correlate``, edge mode ``nearest``).
"""
from __future__ import annotations

import math

import numpy as np

# scipy.fft / scipy.ndimage are imported where they are used (~0.7 s at import otherwise).

FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))  # 2.35482


def phasor_sigma(wavelength_m: float, sigma_m=None, cycles=None) -> float:
    """σ of the phasor kernel: ``sigma_m``, or tal's ``cycles·λ/6`` when ``cycles`` is given."""
    if cycles is not None:
        if not (np.isfinite(cycles) and cycles > 0):
            raise ValueError(f"cycles: {cycles!r} must be a positive number (tal's pf uses 4)")
        return float(cycles) * float(wavelength_m) / 6.0
    if sigma_m is None or not (np.isfinite(sigma_m) and sigma_m > 0):
        raise ValueError(f"sigma_m: {sigma_m!r} must be a positive length in metres "
                         "(Flatland default 0.03)")
    return float(sigma_m)


def _check_phasor(wavelength_m, sigma_m, delta_t_m):
    if not (np.isfinite(wavelength_m) and wavelength_m > 0):
        raise ValueError(f"wavelength_m: {wavelength_m!r} must be a positive length in metres "
                         "(Flatland default 0.03)")
    if not (np.isfinite(delta_t_m) and delta_t_m > 0):
        raise ValueError(f"delta_t_m: {delta_t_m!r} must be a positive bin width in metres")
    if wavelength_m < 2.0 * delta_t_m:
        raise ValueError(
            f"wavelength_m: {wavelength_m} m is below the Nyquist limit 2·delta_t_m = "
            f"{2 * delta_t_m} m of the time bins; use a longer wavelength or finer bins")
    if not (np.isfinite(sigma_m) and sigma_m > 0):
        raise ValueError(f"sigma_m: {sigma_m!r} must be a positive length in metres")


def phasor_kernel(delta_t_m: float, wavelength_m: float = 0.03, sigma_m: float = 0.03,
                  support_sigmas: float = 3.0) -> np.ndarray:
    """Sampled phasor kernel K[k] = exp(−t_k²/(2σ²))·exp(i2πt_k/λ), t_k = k·Δt, |k| ≤ m.

    Parameters
    ----------
    delta_t_m : bin width Δt (OPL metres).
    wavelength_m : phasor wavelength λ (metres, ≥ 2Δt).
    sigma_m : Gaussian envelope σ (metres).
    support_sigmas : half-width of the kernel in σ (m = ceil(support_sigmas·σ/Δt)).

    Returns
    -------
    complex128 array of odd length 2m + 1, centre at index m.
    """
    _check_phasor(wavelength_m, sigma_m, delta_t_m)
    if not (support_sigmas > 0):
        raise ValueError(f"support_sigmas: {support_sigmas!r} must be positive")
    m = max(1, int(math.ceil(support_sigmas * sigma_m / delta_t_m)))
    t = np.arange(-m, m + 1) * float(delta_t_m)
    return np.exp(-t * t / (2.0 * sigma_m * sigma_m)) * np.exp(2j * np.pi * t / wavelength_m)


def convolve_time(H: np.ndarray, kernel: np.ndarray, method: str = "fft",
                  single: bool = False) -> np.ndarray:
    """Linear convolution of every row of ``H`` (last axis = time) with an odd-length kernel,
    "same" alignment: out[..., n] = Σ_k H[..., n − k] · kernel[k + m]. Zero outside the window.

    ``method``: ``"direct"`` (loop over the 2m + 1 taps, vectorised over rows and bins) or
    ``"fft"`` (SciPy's pocketfft, :mod:`refnlos.imaging.fft`, zero-padded to a fast length
    ≥ N + 2m).
    ``single``: with ``"fft"``, transforms in float32 and a complex64 / float32 result (what
    the float32 backprojection kernel consumes; relative error ~3·10⁻⁷ of max|out| for
    Flatland's 64 × 3333 H, ~5× faster on 2 cores); ignored by ``"direct"``.
    """
    from . import fft as _fft    # scipy's pocketfft without `import scipy.fft` (~0.2 s)

    H = np.asarray(H)
    kernel = np.asarray(kernel)
    if kernel.ndim != 1 or len(kernel) % 2 != 1:
        raise ValueError(f"kernel: needs an odd-length 1-D array, got shape {kernel.shape}")
    n = H.shape[-1]
    m = len(kernel) // 2
    out_dtype = np.result_type(H.dtype, kernel.dtype, np.float64)
    single = bool(single) and method == "fft"
    real_t = np.float32 if single else np.float64
    if single:
        out_dtype = np.complex64 if np.issubdtype(out_dtype, np.complexfloating) else np.float32
    if method == "direct":
        out = np.zeros(H.shape, dtype=out_dtype)
        src = H.astype(out_dtype, copy=False)
        for j, kval in enumerate(kernel):
            k = j - m  # out[n] += H[n - k] * K[k]
            if k >= 0:
                if k < n:
                    out[..., k:] += kval * src[..., :n - k]
            else:
                if -k < n:
                    out[..., :n + k] += kval * src[..., -k:]
        return out
    if method == "fft":
        complex_out = np.iscomplexobj(kernel) or np.iscomplexobj(H)
        if complex_out and not np.iscomplexobj(H):
            # Real data, complex kernel: one real FFT of H, two real inverse FFTs (half the
            # work of complex transforms of H), threaded over rows, at a fast length for real
            # transforms (3456 instead of 3402 for 3333 + 60 bins: 1.3× faster).
            L = _fft.next_fast_len(n + 2 * m, real=True)
            Fh = _fft.rfft(H.astype(real_t, copy=False), L, axis=-1, workers=-1)
            kr = np.ascontiguousarray(kernel.real, dtype=real_t)
            ki = np.ascontiguousarray(kernel.imag, dtype=real_t)
            re = _fft.irfft(Fh * _fft.rfft(kr, L), L, axis=-1, workers=-1)
            im = _fft.irfft(Fh * _fft.rfft(ki, L), L, axis=-1, workers=-1)
            out = np.empty(H.shape, dtype=out_dtype)
            out.real = re[..., m:m + n]
            out.imag = im[..., m:m + n]
            return out
        import scipy.fft

        L = scipy.fft.next_fast_len(n + 2 * m, real=False)
        if complex_out:
            ct = np.complex64 if single else np.complex128
            Fh = scipy.fft.fft(H.astype(ct, copy=False), L, axis=-1)
            Fk = scipy.fft.fft(kernel.astype(ct), L)
            full = scipy.fft.ifft(Fh * Fk, axis=-1)
        else:
            full = scipy.fft.irfft(scipy.fft.rfft(H.astype(real_t), L, axis=-1)
                                   * scipy.fft.rfft(kernel.astype(real_t), L), L, axis=-1)
        return full[..., m:m + n].astype(out_dtype, copy=False)
    raise ValueError(f"method: {method!r} is not one of 'direct', 'fft'")


def phasor_filter(H: np.ndarray, delta_t_m: float, wavelength_m: float = 0.03,
                  sigma_m: float = 0.03, support_sigmas: float = 3.0,
                  method: str = "fft", single: bool = False) -> np.ndarray:
    """Phasor-field filtered histogram H_f = H ⊛ K along time (complex128, same shape as H;
    complex64 with ``single``).

    See :func:`phasor_kernel` for the parameters; ``method`` and ``single`` as in
    :func:`convolve_time`.
    """
    K = phasor_kernel(delta_t_m, wavelength_m, sigma_m, support_sigmas)
    H = np.asarray(H)
    if not (single and method == "fft"):
        H = H.astype(np.float64, copy=False)
    return convolve_time(H, K, method=method, single=single)


# ---------------------------------------------------------------------------------------------
# image space

def laplacian_kernel() -> np.ndarray:
    """Flatland's 3×3 Laplacian: 8 at the centre, −1 around (a point gives a positive peak)."""
    k = -np.ones((3, 3))
    k[1, 1] = 8.0
    return k


def log_kernel(size: int = 45, sigma: float = 1.5) -> np.ndarray:
    """MATLAB ``fspecial('log', size, sigma)`` (square), reproduced step by step.

    h = exp(−(x² + y²)/(2σ²)); h[h < eps·max h] = 0; h /= Σh;
    h1 = h·(x² + y² − 2σ²)/σ⁴; result = h1 − Σh1/size² (sum exactly zero up to rounding).
    The centre value is negative (MATLAB's sign); :func:`filter_image` negates it so that a
    bright point stays a positive peak.
    """
    if int(size) != size or size < 1:
        raise ValueError(f"log_size_px: {size!r} must be a positive integer (MATLAB default 5, "
                         "Flatland 45)")
    if not (np.isfinite(sigma) and sigma > 0):
        raise ValueError(f"log_sigma_px: {sigma!r} must be a positive number of pixels")
    size = int(size)
    siz = (size - 1) / 2.0
    std2 = float(sigma) ** 2
    ax = np.arange(-siz, siz + 1)
    x, y = np.meshgrid(ax, ax)
    arg = -(x * x + y * y) / (2.0 * std2)
    h = np.exp(arg)
    h[h < np.finfo(float).eps * h.max()] = 0.0
    sumh = h.sum()
    if sumh != 0:
        h = h / sumh
    h1 = h * (x * x + y * y - 2.0 * std2) / (std2 ** 2)
    return h1 - h1.sum() / (size * size)


def filter_image(image: np.ndarray, name: str, log_size_px: int = 45,
                 log_sigma_px: float = 1.5) -> np.ndarray:
    """Apply an image-space filter (``laplacian`` or ``log``) to a 2-D image (float64 result).

    Both are correlations with edge mode ``nearest``; the LoG uses ``−fspecial('log')`` so that
    bright blobs stay positive.
    """
    import scipy.ndimage
    image = np.asarray(image, dtype=np.float64)
    if name == "laplacian":
        k = laplacian_kernel()
    elif name == "log":
        k = -log_kernel(log_size_px, log_sigma_px)
    else:
        raise ValueError(f"filter: {name!r} is not an image-space filter ('laplacian', 'log')")
    return scipy.ndimage.correlate(image, k, mode="nearest")
