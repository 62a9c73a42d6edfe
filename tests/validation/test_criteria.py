"""The stated criteria of the validation cases (#18), against closed forms and null simulations:
the Student-t threshold of the per-SPAD test and its false-alarm rate and power, the predicted
PSF constants of resolution/psf in limits where they are exact, the max-normalised image
difference of the tal cases.
"""
import math

import numpy as np
import pytest

from validation import cases_analytic as C
from validation import cases_resolution as R


def test_t_threshold_has_the_normal_tail_of_k():
    from scipy import stats

    for dof in (7, 15, 31):
        t = C.t_threshold(4.0, dof)
        assert stats.t.sf(t, dof) == pytest.approx(stats.norm.sf(4.0), rel=1e-9)
    assert C.t_threshold(4.0, np.inf) == 4.0
    # 8 seeds accept |t| up to 8.47; 32 seeds up to 4.62 (within 16 % of the normal 4)
    assert C.t_threshold(4.0, 7) == pytest.approx(8.467, abs=2e-3)
    assert C.t_threshold(4.0, 31) == pytest.approx(4.622, abs=2e-3)


def _fails(n_trials, n_seeds, bias_se, seed):
    """Trials (64 rows) that fail compare_runs' t test; ``bias_se`` = the bias of row 0 in units
    of the seed mean's standard error at the same total cost (per-seed sigma ∝ √n_seeds)."""
    rng = np.random.default_rng(seed)
    ref = np.ones((64, 1))
    sigma = 0.01 * math.sqrt(n_seeds)          # SE of the mean = 0.01 at every n_seeds
    fails = 0
    for _ in range(n_trials):
        runs = ref + sigma * rng.standard_normal((n_seeds, 64, 1))
        runs[:, 0] += bias_se * 0.01
        r = C.compare_runs("t", runs, ref, out=None, delta_t_m=1.0, reference="-", notes="",
                           figure=False)
        fails += not r[0].passed
    return fails


def test_32_seeds_keep_the_false_alarm_rate_and_catch_a_6_se_bias():
    """Null: P(fail) = 1 − (1 − 6.3e-5)^64 = 0.4 % at any seed count (200 trials: expected 0.8,
    ≤ 5 at 4.7σ of its Poisson count). One SPAD biased by 6 SE (same total cost): the 32-seed
    test (|t₃₁| ≤ 4.62) catches it with P ≈ 0.89 (noncentral t, δ = 6: expected 27 of 30, ≥ 20
    at 3σ of the binomial), the 8-seed test (|t₇| ≤ 8.47) with P ≈ 0.19 (expected 6 of 30,
    ≤ 16 at 3σ)."""
    from scipy import stats

    p32 = stats.nct.sf(4.622, 31, 6.0) + stats.nct.cdf(-4.622, 31, 6.0)
    p8 = stats.nct.sf(8.467, 7, 6.0) + stats.nct.cdf(-8.467, 7, 6.0)
    assert p32 > 0.8 and p8 < 0.35, (p32, p8)
    assert _fails(200, 32, 0.0, 1) <= 5
    assert _fails(30, 32, 6.0, 2) >= 20
    assert _fails(30, 8, 6.0, 3) <= 16


def test_predicted_jitter_constant_exact_limits():
    # a vanishing aperture: every SPAD at θ = 0, a_s = 2, the axial PSF is the pulse / 2
    assert R.predicted_jitter_constant("axial", 1.0, 1e-6, 0.05) == pytest.approx(1.0, abs=1e-4)
    # two SPADs at ±w: one |sin θ|, the lateral PSF is the law itself
    assert R.predicted_jitter_constant("lateral", 1.0, 0.5, 0.05, n_spads=2) == pytest.approx(
        1.0, abs=1e-4)
    # independent of γ (a pure Gaussian mixture scales with σ)
    a, b = (R.predicted_jitter_constant("lateral", 1.0, 0.5, g) for g in (0.03, 0.08))
    assert a == pytest.approx(b, rel=1e-4)


def test_predicted_wavelength_constant_small_angle_limit():
    assert R.predicted_wavelength_constant(1e3, 0.5) == pytest.approx(R.SINC_FWHM, rel=1e-6)
    x = 1.8954942670339809     # |sin x / x| = 1/2
    assert math.sin(x) / x == pytest.approx(0.5, abs=1e-12)
    assert 2 * x / math.pi == pytest.approx(R.SINC_FWHM, abs=1e-4)


def test_maxnorm_difference_ignores_scale_only():
    T = pytest.importorskip("validation.cases_tal")
    rng = np.random.default_rng(0)
    a = rng.random((8, 8))
    assert T._maxnorm_diff(a, 7.5 * a) == pytest.approx(0.0, abs=1e-15)
    b = a.copy()
    b[0, 0] = a.max() * 1.5          # a new maximum rescales everything else
    assert T._maxnorm_diff(a, b) > 0.3


def test_tal_pf_dev_reads_one_bin_late():
    """The cause of the former tal/single/pf_dev/maxnorm failure (#35 item 9), pinned: tal 0.20's
    pf_dev image at gate 0 is refnlos's phasor backprojection at gate +Δt (half a bin from
    sampling bins at their start, half from its even-length fftshift kernel). Read there, the two
    agree to 0.47 % of the maximum on this capture (measured); at gate 0 they differ by 4.1 %, and
    half a bin off either way by ≥ 2 %. Bounds: 1 % (≈2× the aligned value) and 3 % (≈¾ of the
    unaligned one); the capture is seeded, so the numbers are deterministic up to float32."""
    pytest.importorskip("tal")
    import tempfile
    from pathlib import Path

    import tal
    import tal.reconstruct.pf_dev as pf_dev
    from tal.enums import CameraSystem, VolumeFormat

    from refnlos.imaging import reconstruct
    from refnlos.io.hdf5 import write_capture
    from refnlos.transport import render
    T = pytest.importorskip("validation.cases_tal")
    tal.set_log_level(tal.LogLevel.WARNING)
    sc = T._scene(64).with_capture(first_and_last=False)
    with pytest.warns(Warning):
        cap = render(sc, samples=200_000, seed=7, estimator="connect", mode="single")
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "c.hdf5"
        write_capture(path, cap)
        data = tal.io.read_capture(str(path))
    kw = dict(resolution=(32, 32), extent=T.EXTENT, camera="confocal", filter="phasor",
              wavelength_m=T.WAVELENGTH_M, sigma_m=T.SIGMA_M, interpolation="linear")
    rec0 = reconstruct(cap, **kw)
    ref = T._as_image(pf_dev.solve(
        data, wl_mean=T.WAVELENGTH_M, wl_sigma=T.SIGMA_M, volume_xyz=T._tal_volume(rec0),
        volume_format=VolumeFormat.N_3, camera_system=CameraSystem.CONFOCAL_TIME_GATED,
        progress=False, nt=int(data.H.shape[0]), compensate_invsq=False), rec0.image.shape)
    dt = float(cap.delta_t_m)
    diff = {lag: T._maxnorm_diff(reconstruct(cap, gate_time_m=lag * dt, **kw).image, ref)
            for lag in (0.0, 0.5, 1.0, 1.5)}
    assert T.TAL_PF_DEV_LAG_BINS == 1.0
    assert diff[1.0] < 0.01, diff
    assert diff[0.0] > 0.03, diff
    assert min(diff[0.5], diff[1.5]) > 2 * diff[1.0], diff
