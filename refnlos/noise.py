"""SPAD sensor noise (REFERENCE §6): jitter, Poisson counts, dark counts, pile-up, afterpulsing.

Pipeline of :func:`add_noise` (each step optional):

1. **jitter** — linear (not circular) convolution along time with a Gaussian of the given FWHM
   (σ = FWHM / 2.3548), integrated over each bin so that it sums to one; light pushed past the end
   of the window is lost, as in a real time-to-digital converter. (Flatland's script uses
   exp(−(t/2)²/2σ²), i.e. a Gaussian twice as wide as its label, with a circular FFT
   convolution, and calls 0.05 m "50 ps" although 0.05 m of OPL is 167 ps.)
2. **expected counts** — μ = M_p · H_g / Σ H_g for a photon budget M_p (total expected signal
   photons over the whole capture), plus a constant dark/ambient rate per bin.
3. **pile-up** (optional, ``pileup_cycles`` = number of laser cycles C): per cycle the SPAD reports
   only its first photon; with per-cycle means μ_n / C the first-photon probability of bin n is
   p_n = (1 − e^{−μ_n/C}) · exp(−Σ_{m<n} μ_m/C), and the counts of a row are
   Multinomial(C, p). Without pile-up counts are Poisson(μ).
4. **afterpulsing** (optional) — each detection triggers a spurious count with probability
   ``afterpulse_prob``, delayed by an exponential of mean ``afterpulse_delay_m`` (OPL metres):
   Poisson(p · counts ⊛ causal exponential kernel).

All randomness comes from one seeded ``numpy.random.Generator``.
"""
from __future__ import annotations

import math
from typing import Optional

import numpy as np
import scipy.ndimage
from scipy.special import erf

C_M_PER_S = 299_792_458.0
FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))  # 2.35482


def _check_H(H, name="H"):
    H = np.asarray(H, dtype=np.float64)
    if not np.all(np.isfinite(H)):
        raise ValueError(f"{name}: contains NaN or inf values; noise needs a finite histogram")
    if np.any(H < 0):
        raise ValueError(f"{name}: has negative values (min {H.min():.3g}); noise models need a "
                         "non-negative histogram (apply noise before filtering)")
    return H


def _nonneg(value, name, hint=""):
    if value is None:
        return None
    if not (np.isfinite(value) and value >= 0):
        raise ValueError(f"{name}: {value!r} must be a finite number >= 0{hint}")
    return float(value)


#: Largest photon budget / dark count rate per bin accepted (beyond it float32 counts lose
#: their integer meaning and numpy's Poisson sampler overflows).
MAX_COUNTS = 1e15
#: Largest seed (seeds are unsigned 64-bit integers everywhere in refnlos).
MAX_SEED = (1 << 64) - 1


def _bounded(value, name, hi, hint=""):
    v = _nonneg(value, name, hint)
    if v is not None and v > hi:
        raise ValueError(f"{name}: {value!r} must be at most {hi:g}{hint}")
    return v


def ps_to_m(t_ps: float) -> float:
    """Picoseconds to OPL metres (c = 299 792 458 m/s)."""
    return float(t_ps) * 1e-12 * C_M_PER_S


def m_to_ps(t_m: float) -> float:
    """OPL metres to picoseconds."""
    return float(t_m) / C_M_PER_S * 1e12


def jitter_kernel(fwhm_m: float, delta_t_m: float, support_sigmas: float = 5.0) -> np.ndarray:
    """Bin-integrated Gaussian of FWHM ``fwhm_m`` on bins of ``delta_t_m`` (odd length, unit sum
    up to the truncated tails beyond ``support_sigmas``·σ)."""
    fwhm_m = _nonneg(fwhm_m, "jitter_fwhm_m")
    if not (np.isfinite(delta_t_m) and delta_t_m > 0):
        raise ValueError(f"delta_t_m: {delta_t_m!r} must be a positive bin width in metres")
    sigma = fwhm_m / FWHM_PER_SIGMA
    if sigma == 0:
        return np.ones(1)
    m = max(1, int(math.ceil(support_sigmas * sigma / delta_t_m)))
    edges = (np.arange(-m, m + 2) - 0.5) * delta_t_m
    cdf = 0.5 * (1.0 + erf(edges / (math.sqrt(2.0) * sigma)))
    return np.diff(cdf)


def jitter(H: np.ndarray, delta_t_m: float, fwhm_m: Optional[float] = None,
           fwhm_ps: Optional[float] = None) -> np.ndarray:
    """Convolve H along its last (time) axis with the jitter Gaussian (linear convolution, zero
    beyond the window). Give the FWHM as ``fwhm_m`` (OPL metres) or ``fwhm_ps``."""
    if fwhm_m is not None and fwhm_ps is not None:
        raise ValueError("jitter: give either fwhm_m or fwhm_ps, not both")
    if fwhm_ps is not None:
        _nonneg(fwhm_ps, "jitter_fwhm_ps")
        fwhm_m = ps_to_m(fwhm_ps)
    if fwhm_m is None:
        raise ValueError("jitter: needs fwhm_m or fwhm_ps")
    H = _check_H(H)
    k = jitter_kernel(fwhm_m, delta_t_m)
    if len(k) == 1:
        return H.copy()
    return scipy.ndimage.convolve1d(H, k[::-1], axis=-1, mode="constant", cval=0.0)


def expected_counts(H: np.ndarray, photons: float, dark_counts_per_bin: float = 0.0):
    """μ = photons · H / ΣH + dark_counts_per_bin (expected counts per bin)."""
    H = _check_H(H)
    photons = _nonneg(photons, "photons", " (total photon budget M_p, e.g. 5e4)")
    dark = _nonneg(dark_counts_per_bin, "dark_counts_per_bin")
    total = H.sum()
    if total <= 0 and photons > 0:
        raise ValueError("H: sums to zero; a photon budget needs some signal")
    mu = photons * H / total if total > 0 else np.zeros_like(H)
    return mu + dark


def poisson(mu: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Poisson counts of mean ``mu``."""
    return rng.poisson(_check_H(mu, "mu")).astype(np.float64)


def pileup_probabilities(mu: np.ndarray, cycles: int) -> np.ndarray:
    """First-photon detection probability per bin per laser cycle for total expected counts μ
    spread over ``cycles`` cycles (last axis = time)."""
    mu = _check_H(mu, "mu")
    if int(cycles) != cycles or cycles < 1:
        raise ValueError(f"pileup_cycles: {cycles!r} must be an integer >= 1")
    lam = mu / float(cycles)
    before = np.cumsum(lam, axis=-1) - lam
    return (1.0 - np.exp(-lam)) * np.exp(-before)


def pileup_counts(mu: np.ndarray, cycles: int, rng: np.random.Generator) -> np.ndarray:
    """Counts with pile-up: Multinomial(cycles, p) per row, p from :func:`pileup_probabilities`."""
    p = pileup_probabilities(mu, cycles)
    flat = p.reshape(-1, p.shape[-1])
    out = np.empty_like(flat)
    for i, row in enumerate(flat):
        pv = np.append(row, max(0.0, 1.0 - row.sum()))
        out[i] = rng.multinomial(int(cycles), pv / pv.sum())[:-1]
    return out.reshape(p.shape)


def afterpulses(counts: np.ndarray, delta_t_m: float, prob: float, delay_m: float,
                rng: np.random.Generator) -> np.ndarray:
    """Spurious counts: Poisson(prob · counts ⊛ exponential(mean delay_m)), causal."""
    prob = _nonneg(prob, "afterpulse_prob")
    delay_m = _nonneg(delay_m, "afterpulse_delay_m")
    if prob == 0:
        return np.zeros_like(counts)
    if delay_m <= 0:
        raise ValueError("afterpulse_delay_m: must be > 0 when afterpulse_prob > 0")
    n = counts.shape[-1]
    m = min(n, max(1, int(math.ceil(10 * delay_m / delta_t_m))))
    edges = np.arange(m + 1) * delta_t_m
    k = np.exp(-edges[:-1] / delay_m) - np.exp(-edges[1:] / delay_m)   # delay bins 1..m
    full = np.zeros(counts.shape)
    for j, kj in enumerate(k):
        s = j + 1
        if s < n:
            full[..., s:] += kj * counts[..., :n - s]
    return rng.poisson(prob * full).astype(np.float64)


def add_noise(capture, *, jitter_fwhm_m: Optional[float] = None,
              jitter_fwhm_ps: Optional[float] = None, photons: Optional[float] = None,
              dark_counts_per_bin: float = 0.0, pileup_cycles: Optional[int] = None,
              afterpulse_prob: float = 0.0, afterpulse_delay_m: float = 0.3,
              seed: int = 0):
    """A noisy copy of a capture (module docstring for the model).

    Parameters
    ----------
    capture : :class:`refnlos.capture.Capture` (H ≥ 0, finite).
    jitter_fwhm_m, jitter_fwhm_ps : system jitter FWHM in OPL metres or picoseconds (one of them).
    photons : total photon budget M_p (None: no counting noise, H is only jittered; dark counts
        are then added as their expected value).
    dark_counts_per_bin : constant dark/ambient expected counts per bin (with ``photons``).
    pileup_cycles : number of laser cycles C for the first-photon pile-up model (None: off).
    afterpulse_prob, afterpulse_delay_m : afterpulsing probability per detection and mean delay.
    seed : seed of the numpy Generator.

    Returns
    -------
    A new Capture with float32 H (counts when ``photons`` is given) and
    ``metadata["noise"]`` recording the settings.
    """
    H = _check_H(capture.H, "capture.H")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or \
            not 0 <= int(seed) <= MAX_SEED:
        raise ValueError(f"seed: {seed!r} must be a non-negative 64-bit integer "
                         f"(0 .. {MAX_SEED})")
    _bounded(photons, "photons", MAX_COUNTS, " (total photon budget M_p, e.g. 5e4)")
    _bounded(dark_counts_per_bin, "dark_counts_per_bin", MAX_COUNTS)
    rng = np.random.default_rng(seed)
    if jitter_fwhm_m is not None and jitter_fwhm_ps is not None:
        raise ValueError("add_noise: give either jitter_fwhm_m or jitter_fwhm_ps, not both")
    fwhm_m = jitter_fwhm_m
    if jitter_fwhm_ps is not None:
        fwhm_m = ps_to_m(_nonneg(jitter_fwhm_ps, "jitter_fwhm_ps"))
    _nonneg(fwhm_m, "jitter_fwhm_m")
    n_bins = H.shape[-1]
    if fwhm_m and 5.0 * fwhm_m / FWHM_PER_SIGMA / capture.delta_t_m > 4 * n_bins + 100_000:
        raise ValueError(f"jitter_fwhm_m: {fwhm_m!r} m is far longer than the capture's time "
                         f"window ({n_bins * capture.delta_t_m:.4g} m); the jitter kernel would "
                         "not fit in memory")
    _nonneg(dark_counts_per_bin, "dark_counts_per_bin")
    _nonneg(afterpulse_prob, "afterpulse_prob")
    if pileup_cycles is not None and (int(pileup_cycles) != pileup_cycles or pileup_cycles < 1):
        raise ValueError(f"pileup_cycles: {pileup_cycles!r} must be an integer >= 1")
    if photons is None and (pileup_cycles is not None or afterpulse_prob > 0):
        raise ValueError("photons: pile-up and afterpulsing need a photon budget (photons=...)")
    out = jitter(H, capture.delta_t_m, fwhm_m=fwhm_m) if fwhm_m else H.copy()
    if photons is not None:
        mu = expected_counts(out, photons, dark_counts_per_bin)
        if pileup_cycles is not None:
            out = pileup_counts(mu, int(pileup_cycles), rng)
        else:
            out = poisson(mu, rng)
        if afterpulse_prob > 0:
            out = out + afterpulses(out, capture.delta_t_m, afterpulse_prob,
                                    afterpulse_delay_m, rng)
    elif dark_counts_per_bin:
        out = out + dark_counts_per_bin
    settings = dict(jitter_fwhm_m=fwhm_m, jitter_fwhm_ps=None if fwhm_m is None
                    else m_to_ps(fwhm_m), photons=photons,
                    dark_counts_per_bin=float(dark_counts_per_bin), pileup_cycles=pileup_cycles,
                    afterpulse_prob=float(afterpulse_prob),
                    afterpulse_delay_m=float(afterpulse_delay_m), seed=int(seed))
    new = capture.replace(H=out.astype(np.float32))
    bad = int(new.H.size - np.count_nonzero(np.isfinite(new.H)))
    if bad:
        raise ValueError(f"photons / dark_counts_per_bin: the noisy H has {bad} infinite or NaN "
                         "bins (counts beyond float32); use a smaller photon budget")
    new.metadata["noise"] = settings
    return new
