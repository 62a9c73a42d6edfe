"""RSD, f-k and LCT agree with the phasor backprojection on the location of point reflectors."""
import numpy as np
import pytest
from scipy.special import hankel1

from _imaging_synth import point_capture
from refnlos.imaging import reconstruct, reconstruct_fk, reconstruct_lct, reconstruct_rsd
from refnlos.imaging.rsd import green_2d

POINTS = [(0.7, 0.1), (0.45, -0.22), (0.95, 0.3)]


def _bp_peak(cap):
    rec = reconstruct(cap, resolution=(100, 100), extent=(0.2, 1.19, -0.5, 0.5))
    return np.array(rec.peak()), 0.0099


@pytest.mark.parametrize("p", POINTS)
def test_wave_methods_agree_with_backprojection(p):
    cap = point_capture([p], mode="confocal", n_bins=1600)
    bp, bp_vox = _bp_peak(cap)
    h = 1.0 / 64   # lateral SPAD spacing of the wave-based grids
    tol = np.array([max(bp_vox, 0.0015) + 0.0015, h + bp_vox])   # one voxel of each grid
    for rec in (reconstruct_rsd(cap, depth_range_m=(0.1, 1.0)),
                reconstruct_fk(cap, max_depth_m=1.1),
                reconstruct_lct(cap, max_depth_m=1.1)):
        got = np.array(rec.peak())
        assert np.all(np.abs(got - bp) <= tol + 1e-9), (rec.camera, got, bp)
        assert np.all(np.abs(got - np.array(p)) <= tol + 1e-9), (rec.camera, got, p)


def test_rsd_single_capture():
    p = (0.7, 0.1)
    cap = point_capture([p], mode="single", n_bins=1600)
    bp, _ = _bp_peak(cap)
    rec = reconstruct_rsd(cap, depth_range_m=(0.1, 1.0), depth_step_m=0.005)
    got = np.array(rec.peak())
    assert abs(got[0] - bp[0]) <= 0.0099 + 0.005 and abs(got[1] - bp[1]) <= 0.0099 + 1 / 64


def test_green_function_is_the_hankel_function():
    w = np.array([50.0, 200.0, 400.0])[:, None]
    r = np.array([0.01, 0.1, 0.5, 2.0])[None, :]
    g = green_2d(w, r)
    ref = np.exp(1j * np.pi / 4) * np.sqrt(np.pi * w / 2) * hankel1(0, w * r)
    np.testing.assert_allclose(g, ref, rtol=1e-6)
    # amplitude ∝ 1/√r in the far field
    assert abs(green_2d(300.0, 1.0)) * np.sqrt(1.0) == pytest.approx(
        abs(green_2d(300.0, 4.0)) * np.sqrt(4.0), rel=1e-3)


def test_two_points_resolved_by_all_methods():
    pts = [(0.7, 0.15), (0.7, -0.15)]
    cap = point_capture(pts, mode="confocal", n_bins=1600)
    for rec in (reconstruct_rsd(cap, depth_range_m=(0.3, 0.9)),
                reconstruct_fk(cap, max_depth_m=1.0), reconstruct_lct(cap, max_depth_m=1.0)):
        ix = np.argmin(np.abs(rec.x_m - 0.7))
        col = rec.image[:, max(ix - 3, 0):ix + 4].max(axis=1)
        top = rec.y_m[np.argsort(col)[::-1]]
        # the two brightest well-separated lateral maxima sit at ±0.15
        a = top[0]
        b = next(y for y in top if abs(y - a) > 0.1)
        assert sorted([round(a, 2), round(b, 2)]) == pytest.approx([-0.15, 0.15], abs=0.02), \
            rec.camera


def test_wave_validation():
    cap = point_capture([(0.7, 0.1)], mode="exhaustive", n_spads=8, n_lasers=2, n_bins=1600)
    with pytest.raises(ValueError, match="capture.mode"):
        reconstruct_fk(cap)
    with pytest.raises(ValueError, match="capture.mode"):
        reconstruct_rsd(cap)
    c = point_capture([(0.7, 0.1)], mode="confocal", n_spads=8, n_bins=1600)
    bad = c.replace(spad_points=c.spad_points * [1.0, 1.0] + np.c_[np.linspace(0, 0.1, 8),
                                                                    np.zeros(8)],
                    laser_points=c.spad_points)
    with pytest.raises(ValueError, match="vertical"):
        reconstruct_lct(bad)
    with pytest.raises(ValueError, match="Nyquist"):
        reconstruct_rsd(c, wavelength_m=0.004)
    with pytest.raises(ValueError, match="method"):
        reconstruct_lct(c, method="magic")
