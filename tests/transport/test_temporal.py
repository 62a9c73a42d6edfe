"""Temporal terms sampled inside the path integral (refnlos.transport.temporal).

The expectation of every render test is the delta-pulse render of the same scene convolved
(linear, NumPy) with the profile, binned by an independent quadrature of the scipy.stats CDF
(never the library's own kernel). The reference is rendered with 4x finer bins over a window
that holds the whole signal, convolved on the fine grid, summed to the coarse bins and cropped
to the profile render's window (so clipping by the window is accounted for). The delays draw
from their own random stream, so the two renders trace the same spatial paths (same seed and
batches) and the per-batch differences give the Monte Carlo error of the comparison.
"""
import math

import numpy as np
import pytest
from scipy import stats
from scipy.ndimage import uniform_filter1d

from refnlos.scene.model import CaptureSettings, Diffuse, Scene, Segment, SpadArray
from refnlos.transport import render
from refnlos.runtime.backend import types
from refnlos.transport.scene_data import TransportError
from refnlos.transport.temporal import (DeltaProfile, ExponentialDelay, GateResponse,
                                        GaussianProfile, TabulatedProfile, convolve_bins)

from _helpers import batch_estimates, mean_and_stderr

HIDDEN = Diffuse(0.8)          # distinct from the wall's Diffuse(0.5)
A = Segment((0.0, 0.2), (0.0, -0.2), HIDDEN)
C = Segment((0.0, 0.2), (0.2, 0.54641), HIDDEN)   # with A: a V of two facing segments
DT = 0.002                     # coarse bins (2 mm)
FINE = 4                       # reference bins DT / FINE
REF_T0, REF_T1 = 4.5, 6.5      # the reference window holds all of bounces 3 and 4 (4.99-6.09 m)


def _scene(objects, bounce, t_start, n_bins, dt=DT, **cap):
    # connect: the profiles need it (auto resolves to it only when a profile is given), and
    # these tests compare renders with and without profiles on the same paths.
    kw = dict(bounce_min=bounce, bounce_max=bounce, delta_t_m=dt, t_start_m=t_start,
              n_bins=n_bins, estimator="connect")
    kw.update(cap)
    return Scene(name="temporal", objects=objects, spads=SpadArray(count=4),
                 capture=CaptureSettings(**kw))


#: The samplers see float32 uniforms u = k 2^-23 (centred in their cells): the quantiles they
#: reach are [Q, 1 − Q]; the kernels are truncated there (a tail mass of 6e-8 on each side).
Q = 2.0 ** -24


def _fine_kernel(cdf, lo, hi, dt):
    """P(bin offset j) for an arrival uniform inside its bin, by a 2000-node midpoint rule
    over the position f in the bin (independent of TimeProfile.kernel_on_bins)."""
    def F(t):
        return (np.clip(cdf(t), Q, 1 - Q) - Q) / (1 - 2 * Q)

    j0 = int(math.floor(lo / dt)) - 1
    j = np.arange(j0, int(math.floor(hi / dt)) + 2)
    f = (np.arange(2000) + 0.5) / 2000
    a = (j[:, None] - f[None, :]) * dt
    K = np.mean(F(a + dt) - F(a), axis=1)
    return j0, K


def _predict(est_ref, kernel, t_start, n_bins):
    """Fine reference batches (B, S, T_fine) ⊗ kernel, summed to coarse bins, cropped."""
    j0, K = kernel
    B, S, Tf = est_ref.shape
    full = np.zeros((B, S, Tf + len(K) - 1))
    for i, k in enumerate(K):
        full[..., i:i + Tf] += k * est_ref
    # full[..., n] is fine bin n + j0 of the reference window.
    lead = j0 + int(round((REF_T0 - t_start) / (DT / FINE)))   # fine index in the target window
    out = np.zeros((B, S, n_bins * FINE))
    n = np.arange(full.shape[-1]) + lead
    ok = (n >= 0) & (n < n_bins * FINE)
    out[..., n[ok]] = full[..., ok]
    return out.reshape(B, S, n_bins, FINE).sum(-1)


def _compare(objects, bounce, kernel, t_start, n_bins, samples=400_000, seed=5, capture=None,
             **kw):
    """Per-batch estimates of the profile render and of the convolved reference."""
    nb = 16
    capture = capture or {}
    sc = _scene(objects, bounce, t_start, n_bins, **capture)
    ref = _scene(objects, bounce, REF_T0, int(round((REF_T1 - REF_T0) / DT)) * FINE,
                 dt=DT / FINE, **capture)
    est, cap = batch_estimates(sc, samples, nb, seed=seed, **kw)
    ref_kw = {k: v for k, v in kw.items() if k in ("estimator",)}
    est_ref, _ = batch_estimates(ref, samples, nb, seed=seed, **ref_kw)
    pred = _predict(est_ref, kernel, t_start, n_bins)
    return est, pred, est_ref, cap


def _check_convolution(est, pred, chi2_max=1.6, l2_factor=1.5, k=4.0, group=1):
    """est (profile render) vs pred (convolved reference), per batch (B, S, T), on bins summed
    in groups of ``group`` (for noisy renders: more power against a wrong kernel).

    - χ² per bin of the mean difference over its standard error, on the bins holding at least
      1 % of their SPAD's peak. The batch variance of one bin is unreliable where a batch has
      few deposits (heavy tails: measured χ² 3.6 on bounce 4 with the correct kernel), so the
      variance is averaged over 9 neighbouring bins (it varies slowly in time): measured χ²
      0.98-1.06 with the correct kernels;
    - relative L2 of the mean difference within ``l2_factor`` of its noise level
      √(Σ SE²) / ‖pred‖ (over all bins);
    - per-SPAD time integrals within k SE (the window clipping is part of pred).
    Returns (χ², relative L2, its noise level, max |z| of the integrals).
    """
    if group > 1:
        n = est.shape[-1] // group * group
        est = est[..., :n].reshape(*est.shape[:-1], n // group, group).sum(-1)
        pred = pred[..., :n].reshape(*pred.shape[:-1], n // group, group).sum(-1)
    D, se = mean_and_stderr(est - pred)
    P = pred.mean(0)
    big = P > 1e-2 * P.max(-1, keepdims=True)
    var9 = uniform_filter1d(se ** 2, 9, axis=-1, mode="constant")
    chi2 = float(np.mean(D[big] ** 2 / var9[big]))
    l2 = float(np.linalg.norm(D) / np.linalg.norm(P))
    l2_noise = float(np.sqrt(np.sum(se ** 2)) / np.linalg.norm(P))
    dI, seI = mean_and_stderr(est.sum(-1) - pred.sum(-1))
    zI = np.abs(dI) / (seI + 1e-7 * pred.sum(-1).mean(0))
    assert chi2 < chi2_max, chi2
    assert l2 < l2_factor * l2_noise, (l2, l2_noise)
    assert np.all(zI < k), zI
    return chi2, l2, l2_noise, zI.max()


def _mean_shift(est, t_start, est_ref):
    """Per batch and SPAD: mean arrival time of the profile render minus the reference's."""
    tc = t_start + DT * (np.arange(est.shape[-1]) + 0.5)
    tf = REF_T0 + DT / FINE * (np.arange(est_ref.shape[-1]) + 0.5)
    m = (est * tc).sum(-1) / est.sum(-1)
    mr = (est_ref * tf).sum(-1) / est_ref.sum(-1)
    return m - mr


# ------------------------------------------------------------------------------------------
# Samplers and kernels (NumPy / Dr.Jit, no rendering)
# ------------------------------------------------------------------------------------------

TABLE = TabulatedProfile.from_bins(-0.007, 0.0073, [1.0, 4.0, 0.0, 2.0, 1.0])
_TAB_CDF = np.concatenate([[0.0], np.cumsum([1.0, 4.0, 0.0, 2.0, 1.0])]) / 8.0
_TAB_EDGES = -0.007 + 0.0073 * np.arange(6)

PROFILES = [
    (GaussianProfile(0.03, mean_m=0.01), stats.norm(0.01, 0.03 / 2.354820045).cdf, 0.01),
    (ExponentialDelay(0.02), stats.expon(scale=0.02).cdf, 0.02),
    (GateResponse(-0.01, 0.03), stats.uniform(-0.01, 0.04).cdf, 0.01),
    (TABLE, lambda t: np.interp(t, _TAB_EDGES, _TAB_CDF),
     float(np.sum(np.diff(_TAB_CDF) * 0.5 * (_TAB_EDGES[1:] + _TAB_EDGES[:-1])))),
]
IDS = ["gaussian", "exponential", "gate", "table"]


@pytest.mark.parametrize("profile,cdf,mean", PROFILES, ids=IDS)
def test_sampler_is_the_inverse_cdf(profile, cdf, mean):
    """Every float32 u that PCG32 can return (k 2^-23) maps to the matching quantile: the
    empirical CDF of the 2^23 samples equals the scipy CDF to float32 precision."""
    T = types("llvm")
    n = 1 << 23
    u = T.dr.arange(T.Float, n) * (2.0 ** -23)
    x = np.sort(profile.sample(u, profile.params(T)).numpy().astype(np.float64))
    assert np.all(np.isfinite(x))
    lo, hi = profile.support_m
    assert x[0] >= lo - 1e-7 and x[-1] <= hi + 1e-7
    ecdf = (np.arange(n) + 0.5) / n
    assert np.abs(cdf(x) - ecdf).max() < 5e-7          # measured: <= 1.8e-7
    assert abs(x.mean() - mean) < 1e-7 + 1e-5 * abs(mean)
    assert abs(profile.mean_m - mean) < 1e-12


@pytest.mark.parametrize("profile,cdf,mean", PROFILES, ids=IDS)
def test_kernel_on_bins_matches_quadrature(profile, cdf, mean):
    """kernel_on_bins (exact second difference of ∫F) vs a midpoint rule of the scipy CDF;
    the mean bin offset is mean / Δt."""
    j0, K = profile.kernel_on_bins(DT)
    lo, hi = profile.support_m
    r0, R = _fine_kernel(cdf, lo, hi, DT)
    full = np.zeros(max(j0 + len(K), r0 + len(R)) - min(j0, r0))
    full2 = full.copy()
    full[j0 - min(j0, r0):j0 - min(j0, r0) + len(K)] = K
    full2[r0 - min(j0, r0):r0 - min(j0, r0) + len(R)] = R
    assert np.abs(full - full2).max() < 2e-6
    assert abs(K.sum() - 1) < 1e-12
    assert abs(np.sum((j0 + np.arange(len(K))) * K) * DT - mean) < 1e-6


def test_convolve_bins_of_a_spike_is_the_kernel():
    H = np.zeros((2, 200))
    H[:, 50] = 1.0
    out = convolve_bins(H, ExponentialDelay(0.01), DT)
    j0, K = ExponentialDelay(0.01).kernel_on_bins(DT)
    n = len(K)
    np.testing.assert_allclose(out[0, 50 + j0:50 + j0 + n], K, atol=1e-15)
    assert np.all(out[:, :50 + j0] == 0) and np.all(out[:, 50 + j0 + n:] == 0)
    # A spike near the end: the part past the window is lost.
    H[:, 50], H[:, 190] = 0.0, 1.0
    out = convolve_bins(H, ExponentialDelay(0.01), DT)
    assert abs(out[0].sum() - K[:10 - j0].sum()) < 1e-12


# ------------------------------------------------------------------------------------------
# Renders: H_profile = H_delta ⊗ profile
# ------------------------------------------------------------------------------------------


def test_gaussian_pulse_is_convolution_and_window_clipping():
    """Emitter pulse, FWHM 3 cm, mean 1 cm, on the third bounce of one segment. The window
    [4.9, 5.3] m cuts the signal (4.99-5.43 m): the clipped time integral follows too."""
    p = GaussianProfile(0.03, mean_m=0.01)
    sigma = 0.03 / 2.354820045
    kern = _fine_kernel(stats.norm(0.01, sigma).cdf, 0.01 - 6 * sigma, 0.01 + 6 * sigma,
                        DT / FINE)
    est, pred, est_ref, cap = _compare((A,), 3, kern, 4.9, 200, emitter_profile=p)
    _check_convolution(est, pred)
    # The window really clips: most of SPAD 3's signal is past 5.3 m (none of the others').
    lost = 1 - pred.sum(-1).mean(0) / est_ref.sum(-1).mean(0)
    assert lost[3] > 0.05 and np.all(np.abs(lost[:3]) < 1e-6), lost
    assert cap.metadata["emitter_profile"] == repr(p)


def test_gaussian_pulse_mean_shift():
    p = GaussianProfile(0.03, mean_m=0.01)
    sigma = 0.03 / 2.354820045
    kern = _fine_kernel(stats.norm(0.01, sigma).cdf, 0.01 - 6 * sigma, 0.01 + 6 * sigma,
                        DT / FINE)
    est, pred, est_ref, _ = _compare((A,), 3, kern, 4.9, 400, emitter_profile=p,
                                     samples=200_000)
    m, se = mean_and_stderr(_mean_shift(est, 4.9, est_ref))
    assert np.all(np.abs(m - 0.01) < 4 * se + 2e-5), (m, se)


def test_exponential_scattering_delay_third_bounce():
    """One scattering on the delayed hidden material per third-bounce path: ⊗ Exp(ℓ)."""
    ell = 0.02
    kern = _fine_kernel(stats.expon(scale=ell).cdf, 0.0, 30 * ell, DT / FINE)
    est, pred, est_ref, cap = _compare((A,), 3, kern, 4.9, 400,
                                       scattering_delays={HIDDEN: ExponentialDelay(ell)})
    _check_convolution(est, pred)
    m, se = mean_and_stderr(_mean_shift(est, 4.9, est_ref))
    assert np.all(np.abs(m - ell) < 4 * se + 2e-5), (m, se)
    assert cap.metadata["scattering_delays"] == {repr(HIDDEN): repr(ExponentialDelay(ell))}


def test_exponential_scattering_delay_fourth_bounce_two_segments():
    """Bounce 4 on two facing segments of the delayed material: two scatterings, ⊗ Exp ⊗ Exp
    = Gamma(2, ℓ); the mean shift is 2ℓ."""
    ell = 0.015
    kern = _fine_kernel(stats.gamma(2, scale=ell).cdf, 0.0, 40 * ell, DT / FINE)
    est, pred, est_ref, _ = _compare((A, C), 4, kern, 5.0, 650, samples=400_000,
                                     scattering_delays={HIDDEN: ExponentialDelay(ell)})
    # Noisy (26 % per bin): 2 cm groups (measured χ² 0.83-1.17 over seeds 1-6; a single Exp
    # kernel: 3.2-4.2).
    _check_convolution(est, pred, group=10)
    m, se = mean_and_stderr(_mean_shift(est, 5.0, est_ref))
    assert np.all(np.abs(m - 2 * ell) < 4 * se + 2e-5), (m, se)


def test_wall_material_delay_counts_x1_and_each_connection():
    """A delay on the wall's material: x1 and the x_s of every connection scatter on it, so
    the third bounce is ⊗ Gamma(2, ℓ)."""
    ell = 0.01
    kern = _fine_kernel(stats.gamma(2, scale=ell).cdf, 0.0, 40 * ell, DT / FINE)
    est, pred, est_ref, _ = _compare((A,), 3, kern, 4.9, 400, samples=200_000,
                                     scattering_delays={Diffuse(0.5): ExponentialDelay(ell)})
    _check_convolution(est, pred)
    m, se = mean_and_stderr(_mean_shift(est, 4.9, est_ref))
    assert np.all(np.abs(m - 2 * ell) < 4 * se + 2e-5), (m, se)


@pytest.mark.parametrize("estimator", ["connect", "vicinity"])
def test_sensor_gate_irf(estimator):
    """A box IRF on [−1, 3] cm, per connection (connect) or per deposit (vicinity)."""
    kern = _fine_kernel(stats.uniform(-0.01, 0.04).cdf, -0.01, 0.03, DT / FINE)
    extra = {}
    if estimator == "vicinity":
        # A wide capture disc (its O(r) bias is in the reference too) for enough deposits.
        extra = dict(samples=1_000_000, capture=dict(capture_radius_m=0.1))
    est, pred, est_ref, cap = _compare((A,), 3, kern, 4.9, 400, estimator=estimator,
                                       sensor_profile=GateResponse(-0.01, 0.03), **extra)
    # vicinity (7 % noise per bin): 1 cm groups; measured χ² 0.78-1.14 over seeds 1-8, the
    # gate 2 mm late 3.4-4.0.
    _check_convolution(est, pred, group=1 if estimator == "connect" else 5)
    m, se = mean_and_stderr(_mean_shift(est, 4.9, est_ref))
    assert np.all(np.abs(m - 0.01) < 4 * se + 2e-5), (m, se)
    assert cap.metadata["sensor_profile"] == "GateResponse(t_open_m=-0.01, t_close_m=0.03)"


def test_tabulated_emitter_profile():
    kern = _fine_kernel(lambda t: np.interp(t, _TAB_EDGES, _TAB_CDF), _TAB_EDGES[0],
                        _TAB_EDGES[-1], DT / FINE)
    est, pred, est_ref, _ = _compare((A,), 3, kern, 4.9, 400, samples=200_000,
                                     emitter_profile=TABLE)
    _check_convolution(est, pred)
    m, se = mean_and_stderr(_mean_shift(est, 4.9, est_ref))
    assert np.all(np.abs(m - TABLE.mean_m) < 4 * se + 2e-5), (m, se)


# ------------------------------------------------------------------------------------------
# Identity, metadata, validation
# ------------------------------------------------------------------------------------------


def test_zero_delay_compiles_nothing_and_same_paths():
    """DeltaProfile() everywhere is the plain render, bitwise; the geometric paths of a render
    with a spread profile are the same (its time integral per SPAD equals the delta one)."""
    sc = _scene((A,), 3, 4.5, 1000)
    # reproducible=True: float32 atomics are not bitwise repeatable with 2 threads.
    a = render(sc, samples=50_000, seed=3, reproducible=True)
    b = render(sc, samples=50_000, seed=3, emitter_profile=DeltaProfile(),
               sensor_profile=DeltaProfile(), scattering_delays={HIDDEN: DeltaProfile()},
               reproducible=True)
    assert np.array_equal(a.H, b.H)
    assert b.metadata["emitter_profile"] == "DeltaProfile(delay_m=0.0)"
    c = render(sc, samples=50_000, seed=3, emitter_profile=ExponentialDelay(0.01))
    np.testing.assert_allclose(c.H.sum(-1), a.H.sum(-1), rtol=2e-6)
    assert "emitter_profile" not in a.metadata


def test_fixed_delay_shifts_by_whole_bins():
    sc = _scene((A,), 3, 4.5, 1000)
    a = render(sc, samples=50_000, seed=3)
    b = render(sc, samples=50_000, seed=3, sensor_profile=DeltaProfile(10 * DT))
    # Same paths, every time + 2 cm: 10 bins later (float32 rounding at bin edges moves a
    # few deposits by one bin).
    moved = np.abs(a.H[:, :-10].astype(float) - b.H[:, 10:]).sum() / a.H.sum()
    assert moved < 2e-3, moved
    assert np.all(b.H[:, :10] == 0)


@pytest.mark.parametrize("make,field", [
    (lambda: GaussianProfile(-0.01), "GaussianProfile.fwhm_m"),
    (lambda: GaussianProfile(float("nan")), "GaussianProfile.fwhm_m"),
    (lambda: GaussianProfile(0.01, mean_m=float("inf")), "GaussianProfile.mean_m"),
    (lambda: ExponentialDelay(0.0), "ExponentialDelay.lifetime_m"),
    (lambda: ExponentialDelay(float("nan")), "ExponentialDelay.lifetime_m"),
    (lambda: GateResponse(0.02, 0.01), "GateResponse.t_close_m"),
    (lambda: TabulatedProfile((), ()), "TabulatedProfile.weights"),
    (lambda: TabulatedProfile((0.0, 1.0), (float("nan"),)), "TabulatedProfile.weights"),
    (lambda: TabulatedProfile((0.0, 1.0, 0.5), (1.0, 1.0)), "TabulatedProfile.times_m"),
    (lambda: TabulatedProfile((0.0, 1.0), (1.0, 2.0)), "TabulatedProfile.times_m"),
    (lambda: TabulatedProfile((0.0, 1.0), (0.0,)), "TabulatedProfile.weights"),
    (lambda: DeltaProfile(float("nan")), "DeltaProfile.delay_m"),
])
def test_bad_profiles_name_the_field(make, field):
    with pytest.raises(TransportError, match=field.replace(".", r"\.")):
        make()


def test_bad_render_arguments():
    sc = _scene((A,), 3, 4.5, 100)
    with pytest.raises(TransportError, match="emitter_profile"):
        render(sc, samples=10, emitter_profile=0.03)
    with pytest.raises(TransportError, match="not used in the scene"):
        render(sc, samples=10, scattering_delays={Diffuse(0.3): ExponentialDelay(0.01)})
    with pytest.raises(TransportError, match="scattering_delays"):
        render(sc, samples=10, scattering_delays=[ExponentialDelay(0.01)])
    with pytest.raises(TransportError, match="scattering_delays"):
        render(sc, samples=10, scattering_delays={"diffuse": ExponentialDelay(0.01)})
    with pytest.raises(TransportError, match="deterministic"):
        render(sc, samples=10, estimator="deterministic", sensor_profile=GateResponse(0, 0.01))


def test_table_edge_cases():
    """One bin, and empty bins at the ends and inside: samples stay in the bins with mass."""
    T = types("llvm")
    u = T.dr.arange(T.Float, 1 << 16) * (2.0 ** -16)
    one = TabulatedProfile((0.1, 0.3), (2.0,))
    x = one.sample(u, one.params(T)).numpy()
    assert x.min() >= 0.1 and x.max() <= 0.3 and abs(x.mean() - 0.2) < 1e-5
    gaps = TabulatedProfile((0.0, 1.0, 2.0, 3.0, 4.0, 5.0), (0.0, 1.0, 0.0, 3.0, 0.0))
    x = gaps.sample(u, gaps.params(T)).numpy()
    assert np.all(((x >= 1) & (x <= 2)) | ((x >= 3) & (x <= 4)))
    assert abs(np.mean(x < 2.5) - 0.25) < 1e-4
    assert abs(gaps.mean_m - (1.5 * 1 + 3.5 * 3) / 4) < 1e-12
