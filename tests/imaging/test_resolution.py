"""Measured PSF widths vs the resolution limits of REFERENCE §9.

- Axial (jitter γ, confocal, unfiltered): FWHM_z = γ/2 (c·γ/2 with γ as OPL).
- Axial (phasor envelope): the envelope FWHM 2.3548σ plays the role of γ: FWHM_z = 2.3548σ/2.
- Lateral (phasor wavelength λ, one-way aperture A of a single capture): the focused field is the
  amplitude sinc of the aperture, FWHM = 1.207·λz/A paraxially (|sinc(x)| = ½ at x = 1.8955;
  1.207 = 2·1.8955/π): the §9 λz/A law with its FWHM constant.
- Lateral (jitter γ): O'Toole's Δx = √(w² + z²)·γ/(2w) is a *separation* criterion (the edge
  SPAD's delay changes by γ); the FWHM of the unfiltered backprojection PSF follows the same
  law with a constant ≈ 2 (averaging over all SPADs of the aperture): tested as a scaling law.
  As a separation it holds with constant ≈ 1: the Sparrow two-point separation (two points at
  ±d/2 resolved when their midpoint becomes a local minimum) of unfiltered BP, the LCT
  (snr 0.8, O'Toole's reference value) and f-k lies within 25 % of the law.
"""
import numpy as np
import pytest
from _imaging_synth import WALL_X, point_capture

from refnlos.imaging import reconstruct
from refnlos.imaging.metrics import fwhm as _fwhm
from validation import cases_resolution as CR

W = 0.5  # half aperture: SPADs over y ∈ [−0.5, 0.5]


def fwhm(profile, step):
    w = _fwhm(profile, step)
    assert np.isfinite(w), "profile does not fall to half maximum in the window"
    return w


def _profiles(cap, half, n=121, **kw):
    p0 = cap.metadata["p"]
    rec = reconstruct(cap, resolution=(n, n),
                      extent=(p0[0] - half, p0[0] + half, p0[1] - half, p0[1] + half), **kw)
    iy, ix = np.unravel_index(np.argmax(rec.image), rec.image.shape)
    step = 2 * half / n
    return fwhm(rec.image[iy, :], step), fwhm(rec.image[:, ix], step)


def _cap(z, mode="confocal", **kw):
    p = (WALL_X - z, 0.0)
    cap = point_capture([p], mode=mode, n_bins=3000, **kw)
    cap.metadata["p"] = p
    return cap


@pytest.mark.parametrize("gamma_m", [0.03, 0.05, 0.08])
def test_axial_resolution_jitter(gamma_m):
    cap = _cap(1.0, sigma_m=gamma_m / 2.3548)
    axial, _ = _profiles(cap, 0.15, filter="none")
    assert axial == pytest.approx(gamma_m / 2, rel=0.25)
    assert axial == pytest.approx(gamma_m / 2, rel=0.10)   # measured: within ~5%


@pytest.mark.parametrize("sigma_m", [0.02, 0.03, 0.05])
def test_axial_resolution_phasor_envelope(sigma_m):
    cap = _cap(1.0)
    axial, _ = _profiles(cap, 0.15, filter="phasor", wavelength_m=0.03, sigma_m=sigma_m)
    assert axial == pytest.approx(2.3548 * sigma_m / 2, rel=0.25)


@pytest.mark.parametrize("lam", [0.03, 0.05, 0.08])
def test_lateral_resolution_phasor_wavelength(lam):
    z = 1.5
    cap = _cap(z, mode="single")
    _, lateral = _profiles(cap, 0.25, n=161, filter="phasor", wavelength_m=lam, sigma_m=lam)
    A = 2 * W
    assert lateral == pytest.approx(1.207 * lam * z / A, rel=0.10)    # measured ≈ +3%
    assert lateral == pytest.approx(lam * z / A, rel=0.30)            # the bare §9 law


@pytest.mark.parametrize("lam", [0.03, 0.05, 0.08])
def test_lateral_rayleigh_distance_phasor_wavelength(lam):
    """λz/A is the Rayleigh distance of the aperture's sinc (peak to first zero): measured as
    the first minimum of the phasor PSF it is the law within 25 % (rendered captures: 1.08)."""
    z = 1.5
    cap = _cap(z, mode="single")
    d = CR.lateral_rayleigh(cap, z, 0.25, 321, filter="phasor", wavelength_m=lam, sigma_m=lam)
    assert d == pytest.approx(lam * z / (2 * W), rel=0.25)
    assert d == pytest.approx(lam * z / (2 * W), rel=0.12)            # measured ≈ +6 %


def test_first_minimum_distance_of_a_sinc():
    y = np.linspace(-3, 3, 601)
    step = y[1] - y[0]
    assert CR.first_minimum_distance(np.abs(np.sinc(y / 0.7)), step) == pytest.approx(0.7,
                                                                                      abs=0.01)
    assert np.isnan(CR.first_minimum_distance(np.exp(-y ** 2), step))   # no minimum: NaN


def test_lateral_resolution_jitter_scaling():
    ratios = []
    for z, gamma in [(1.0, 0.03), (1.0, 0.06), (1.5, 0.04), (0.7, 0.05)]:
        cap = _cap(z, sigma_m=gamma / 2.3548)
        _, lateral = _profiles(cap, 0.25, n=121, filter="none")
        ratios.append(lateral / (np.sqrt(W ** 2 + z ** 2) * gamma / (2 * W)))
    ratios = np.array(ratios)
    # the §9 law up to one constant: all ratios equal within 10%
    assert np.ptp(ratios) / ratios.mean() < 0.10, ratios
    assert 1.6 < ratios.mean() < 2.4, ratios


def _midpoint_curvature(method, z, w, gamma, d):
    """Curvature of the lateral profile at the midpoint of two points at (z, ±d/2), analytic
    confocal capture with 256 SPADs over [−w, w] and Gaussian jitter of FWHM γ."""
    cap = point_capture([(WALL_X - z, -d / 2), (WALL_X - z, d / 2)], n_spads=256,
                        n_bins=2200, sigma_m=gamma / 2.3548, aperture=(-w, w))
    im, y, _ = CR.lateral_image(method, cap, z, snr=CR.LCT_SNR)
    return CR.two_point_measures(CR.lateral_profile(im, y), y)[0]


@pytest.mark.parametrize("method", ["bp", "lct", "fk"])
@pytest.mark.parametrize("z,w,gamma", [(1.0, 0.5, 0.08), (1.0, 0.7, 0.05), (0.7, 0.5, 0.05)])
def test_lateral_separation_jitter(method, z, w, gamma):
    """Sparrow separation within 25 % of O'Toole's law: two points 0.75·Δx apart are not
    resolved (midpoint a maximum), 1.25·Δx apart they are (midpoint a minimum). Measured
    Sparrow/law on these captures: BP 1.15, LCT 0.99-1.04, f-k 0.99-1.03 (rendered captures,
    with the cosines: BP 1.17-1.24, LCT 0.99-1.10, f-k 1.00-1.06: case resolution/separation)."""
    law = np.sqrt(w ** 2 + z ** 2) * gamma / (2 * w)
    assert _midpoint_curvature(method, z, w, gamma, 0.75 * law) < 0
    assert _midpoint_curvature(method, z, w, gamma, 1.25 * law) > 0
