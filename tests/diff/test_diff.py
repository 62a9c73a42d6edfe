"""refnlos.diff (#33, first slice): the differentiable bounce-3 model against independent
references (analytic third bounce, the engine's deterministic quadrature, central finite
differences), forward vs reverse mode, the Levenberg–Marquardt fit and the kernel cache.

Small on purpose (one thread, Flatland's 64 SPADs × 3333 bins, ~1024 nodes per object):
the whole file takes ~15 s on one core."""
from math import erf, sqrt

import numpy as np
import pytest

from refnlos import diff, render
from refnlos.scene import Circle, Diffuse, Polyline, load_scene
from validation import analytic

dr = diff.model.dr


def setup_module(module):
    dr.set_thread_count(1)


def _rms_rel(a, b):
    return float(np.sqrt(np.mean((a - b) ** 2) / np.mean(b ** 2)))


def _blur(H, fwhm_m, dt):
    """H (n_spads, n_bins) convolved along time with the bin integrals of a Gaussian of FWHM
    ``fwhm_m`` (linear convolution, NumPy)."""
    s = fwhm_m / (2 * sqrt(2 * np.log(2)))
    n = int(np.ceil(6 * s / dt))
    k = np.arange(-n, n + 1)
    g = np.array([0.5 * (erf((j + 0.5) * dt / (sqrt(2) * s)) - erf((j - 0.5) * dt / (sqrt(2) * s)))
                  for j in k])
    return np.stack([np.convolve(h, g, mode="same") for h in H])


@pytest.mark.parametrize("name", ["Line", "Rotated segment"])
def test_steady_equals_analytic_third_bounce(name):
    # The time-integrated H does not depend on the pulse; 1 mm pulse. Tolerance 0.5 % rms
    # (measured 1.5e-8 on the Line, 5.0e-8 on the Rotated segment).
    scene = load_scene(name)
    H = diff.transient_numpy(scene, diff.parameters(scene), pulse_fwhm_m=0.001)
    ref = analytic.third_bounce_steady(scene)
    assert H.shape == (64, scene.capture.n_bins)
    assert _rms_rel(H.sum(1), ref) < 5e-3


@pytest.mark.parametrize("name", ["Line", "Rotated segment"])
def test_transient_equals_blurred_engine_quadrature(name):
    # The engine's deterministic bounce 3 rendered at Δt/4 (its sub-bin timing), blurred by the
    # same 1 cm Gaussian in NumPy and summed back to Δt bins. Tolerance 1 % rms (measured
    # 0.26 % / 0.23 %; at the engine's own Δt bins the binning adds ~2.3 %).
    scene = load_scene(name)
    c = scene.capture
    f = 4
    fine = scene.with_capture(bounce_max=3, delta_t_m=c.delta_t_m / f, n_bins=c.n_bins * f)
    He = np.asarray(render(fine, estimator="deterministic", threads=1).H, np.float64)
    ref = _blur(He.reshape(64, -1), 0.01, c.delta_t_m / f).reshape(64, -1, f).sum(-1)
    H = diff.transient_numpy(scene, diff.parameters(scene), pulse_fwhm_m=0.01)
    assert _rms_rel(H, ref) < 1e-2


def _check_fd(scene, free, h=1e-5, tol=1e-3):
    theta = diff.parameters(scene, free)
    H0, J = diff.jacobian(scene, theta, return_value=True)
    J = J.reshape(-1, len(theta))
    errs = {}
    for j, n in enumerate(theta.names):
        vp, vm = theta.values.copy(), theta.values.copy()
        vp[j] += h
        vm[j] -= h
        fd = (diff.transient_numpy(scene, theta.with_values(vp))
              - diff.transient_numpy(scene, theta.with_values(vm))).ravel() / (2 * h)
        errs[n] = np.linalg.norm(fd - J[:, j]) / np.linalg.norm(J[:, j])
        assert np.linalg.norm(J[:, j]) > 0, n
    assert max(errs.values()) < tol, errs
    return theta, H0, J


def test_ad_equals_finite_differences_segment_and_albedo():
    # Endpoints of the Rotated segment and its albedo: AD vs central FD (h = 1e-5, float64),
    # 1e-3 of each column's norm (measured 4e-6 … 1e-5, albedo 2e-11). The albedo column is
    # exactly H / ρ (H linear in ρ): 1e-12.
    scene = load_scene("Rotated segment")
    theta, H0, J = _check_fd(scene, diff.DEFAULT_FREE)
    a = theta.names.index("objects[0].material.albedo")
    exact = H0.ravel() / theta.values[a]
    assert np.linalg.norm(J[:, a] - exact) / np.linalg.norm(exact) < 1e-12


def test_ad_equals_finite_differences_polyline_vertex():
    # measured 7e-6 (x), 1.6e-5 (y)
    base = load_scene("Line")
    scene = base.replace(objects=(Polyline(points=((0.0, 0.25), (0.1, 0.0), (0.0, -0.25)),
                                           material=Diffuse(0.5)),))
    _check_fd(scene, ("objects[0].points[1]",))


def test_ad_equals_finite_differences_circle():
    # radius and centre of a circle (the engine's 256-gon, back faces culled): measured 6e-6
    base = load_scene("Line")
    scene = base.replace(objects=(Circle(center=(0.2, 0.0), radius_m=0.15,
                                         material=Diffuse(0.5)),))
    _check_fd(scene, ("objects[0].radius_m", "objects[0].center"))


def test_forward_equals_reverse_mode():
    # J^T v (forward mode, one pass per parameter) vs the gradient of v·H (reverse mode):
    # 1e-10 relative (measured 6e-16).
    scene = load_scene("Rotated segment")
    theta = diff.parameters(scene)
    J = diff.jacobian(scene, theta).reshape(-1, len(theta))
    v = np.random.default_rng(0).standard_normal(J.shape[0])
    vd = diff.model._types("float64")[0](v)
    loss, g = diff.value_and_grad(lambda H: dr.sum(H * vd), scene, theta)
    assert np.linalg.norm(J.T @ v - g) / np.linalg.norm(g) < 1e-10
    assert loss == pytest.approx(float(v @ diff.transient_numpy(scene, theta).ravel()), rel=1e-10)


def _offset_start():
    scene = load_scene("Rotated segment")
    theta = diff.parameters(scene)
    v0 = theta.values.copy()
    v0[:4] += [0.035, 0.036, -0.04, 0.03]          # p0 5.0 cm, p1 5.0 cm off
    v0[4] = 0.35                                   # albedo 0.35 (true 0.5)
    return scene, theta, theta.scene(v0)


def test_lm_fit_rotated_segment():
    # From 5 cm off and albedo 0.35, fit the synthetic H of the true scene (same 1 cm pulse):
    # ≤ 0.1 mm endpoint error, albedo within 1e-3, ≤ 15 iterations (measured: < 1e-8 m after
    # 11 iterations, 1e-15 after 12).
    scene, theta, init = _offset_start()
    target = diff.transient_numpy(scene, theta)
    res = diff.fit(target, init, iterations=15)
    assert len(res.history) <= 15
    err = res.values - theta.values
    assert np.hypot(*err[:2]) < 1e-4 and np.hypot(*err[2:4]) < 1e-4
    assert abs(err[4]) < 1e-3
    assert res.history[0]["loss"] > 1e6 * res.loss
    p = res.scene.objects[0]
    assert np.allclose(p.p0 + p.p1, scene.objects[0].p0 + scene.objects[0].p1, atol=2e-4)


def test_no_kernel_compiled_after_first_iteration():
    # Dr.Jit's kernel history over 3 LM iterations: a launch with cache_hit = 0 and
    # cache_disk = 0 is a new compilation; none after the first iteration.
    scene, theta, init = _offset_start()
    target = diff.transient_numpy(scene, theta)
    per_iter = []
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history()                        # clear
        res = diff.fit(target, init, iterations=3,
                       callback=lambda h: per_iter.append(dr.kernel_history()))
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert len(res.history) == 3 and len(per_iter) == 3
    jit = [[k for k in it if k["type"] == dr.KernelType.JIT] for it in per_iter]
    compiled = [sum(1 for k in it if not k["cache_hit"] and not k["cache_disk"]) for it in jit]
    assert all(len(it) > 0 for it in jit)
    assert compiled[1] == 0 and compiled[2] == 0, compiled
