"""The separable, packed-gather backprojection kernel against a float64 NumPy brute force, the
kernel cache across sizes, and the RSD solver below σ ≈ 0.59 λ (negative frequencies).

Tolerance of the kernel comparison (float32 kernel vs float64 reference), per voxel: the OPL t
of a row is computed in float32 from float32 voxel and device coordinates, |δt| ≤ 8 ulp(max(t,
1 m)) (coordinates rounded to 1 ulp, the distances, sums and the fma chain), and the fractional
bin u = t/Δt − u₀ adds 2 ulp(u); a linearly interpolated sample then moves by at most
δu·|H[n+1] − H[n]| at the sampled bin n, and the float32 value and the accumulation add
4·2⁻²⁴·max|H_r|. The bound is the sum of these over the rows, evaluated by the brute force.
"""
import numpy as np
import pytest

from _imaging_synth import point_capture
from refnlos.imaging import reconstruct, reconstruct_rsd
from refnlos.imaging.backprojection import Rows, aligned_f32, backproject, capture_rows
from refnlos.imaging.filters import phasor_filter, phasor_kernel
from refnlos.imaging.reconstruction import voxel_grid
from refnlos.imaging.rsd import green_2d

PTS = [(0.7, 0.1), (0.5, -0.2)]


def _brute(rows, x_m, y_m, dt, t0, cam_c, tg, linear):
    """(Σ_r H(r, |s_r − v| + c|l_r − v| + κ_r + t_g) in float64 row by row (np.interp), the
    per-voxel float32 error bound of the module docstring)."""
    X, Y = np.meshgrid(x_m, y_m)
    V = np.stack([X, Y], -1)
    n_bins = rows.H.shape[1]
    centres = t0 + (np.arange(-1, n_bins + 1) + 0.5) * dt
    out = np.zeros(X.shape, complex)
    bound = np.zeros(X.shape)
    for r in range(len(rows.kappa)):
        t = (np.linalg.norm(V - rows.spad[r], axis=-1)
             + cam_c * np.linalg.norm(V - rows.laser[r], axis=-1) + rows.kappa[r] + tg)
        h = np.concatenate([[0], rows.H[r], [0]])
        u = (t - t0) / dt - (0.5 if linear else 0.0)
        du = (8 * np.spacing(np.maximum(t, 1.0).astype(np.float32)) / dt
              + 2 * np.spacing(np.abs(u).astype(np.float32))).astype(float)
        j = np.clip(np.floor(u).astype(int) + 1, 0, n_bins)          # h[j], h[j + 1]
        step = np.abs(h[np.minimum(j + 1, n_bins + 1)] - h[j])
        if not linear:   # nearest: a flip to the neighbour only within δu of a bin edge
            frac = u - np.floor(u)
            step = np.where((frac < du) | (frac > 1 - du),
                            np.maximum(step, np.abs(h[j] - h[np.maximum(j - 1, 0)])), 0.0)
        bound += du * step + 4 * 2.0 ** -24 * np.abs(rows.H[r]).max()
        if linear:
            out += (np.interp(t, centres, h.real, left=0, right=0)
                    + 1j * np.interp(t, centres, np.imag(h), left=0, right=0))
        else:
            k = np.floor((t - t0) / dt).astype(int)
            ok = (k >= 0) & (k < n_bins)
            out += np.where(ok, rows.H[r][np.clip(k, 0, n_bins - 1)], 0)
    return out, bound


# 13 SPADs: not a multiple of the kernel's 4-SPAD unrolling (exercises the zero padding)
@pytest.mark.parametrize("mode,camera,interp,complex_,fl,t_start", [
    ("single", "confocal", "linear", True, True, 0.0),
    ("confocal", "confocal", "linear", True, True, 0.4),
    ("confocal", "time-gated", "linear", False, False, 0.0),
    ("exhaustive", "confocal", "linear", True, True, 1.5),
    ("exhaustive", "time-gated", "linear", True, True, 0.0),
    ("single", "confocal", "nearest", True, True, 0.0),
    ("exhaustive", "confocal", "nearest", False, True, 0.0),
])
def test_kernel_matches_float64_brute_force(mode, camera, interp, complex_, fl, t_start):
    cap = point_capture(PTS, mode=mode, n_spads=13, n_lasers=3, n_bins=1500, t_start=t_start,
                        first_and_last=fl, sigma_m=0.01)
    H = phasor_filter(cap.H, cap.delta_t_m, 0.03, 0.03) if complex_ else cap.H.astype(float)
    rows = capture_rows(cap, H)
    x_m, y_m = voxel_grid((21, 15), (0.2, 1.1, -0.6, 0.6))
    tg = 0.05
    c = 1.0 if camera == "confocal" else 0.0
    field, mag = backproject(rows, x_m, y_m, delta_t_m=cap.delta_t_m, t_start_m=cap.t_start_m,
                             camera=camera, gate_times_m=[tg], interpolation=interp)
    ref, tol = _brute(rows, x_m, y_m, cap.delta_t_m, cap.t_start_m, c, tg,
                      interp == "linear")
    scale = np.abs(ref).max()
    assert scale > 0
    assert np.median(tol) < 1e-3 * scale          # the bound is tight enough to mean something
    err = np.abs(field[0] - ref)
    assert np.all(err <= tol), (err.max() / scale, np.max(err / tol))
    np.testing.assert_allclose(mag[0], np.abs(field[0]), rtol=1e-6)
    # the same rows without the separable structure (one "laser" per row) give the same field
    plain = Rows(rows.spad, rows.laser, rows.kappa, rows.H)
    f2, _ = backproject(plain, x_m, y_m, delta_t_m=cap.delta_t_m, t_start_m=cap.t_start_m,
                        camera=camera, gate_times_m=[tg], interpolation=interp)
    assert np.all(np.abs(f2[0] - ref) <= tol)


def test_kernel_compiled_once_for_all_sizes():
    """Other grids, SPAD/laser counts, bin counts and gate times reuse the compiled kernels:
    the confocal / time-gated kernel depends only on its run length (BLOCK = 32 rows, then a
    tail of 16, 8, 4, 2, 1), all of which a capture of 63 SPADs per laser spot compiles."""
    import drjit as dr
    import refnlos.imaging.backprojection as bp
    assert bp.BLOCK == 32
    caps = [point_capture(PTS, mode="exhaustive", n_spads=63, n_lasers=2, n_bins=1200),
            point_capture(PTS, mode="confocal", n_spads=30, n_bins=1500, t_start=0.3),
            point_capture(PTS, mode="single", n_spads=17, n_bins=900)]
    grids = [(11, 7), (23, 19), (5, 31)]
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        reconstruct(caps[0], resolution=grids[0], extent=(0.2, 1.1, -0.6, 0.6))   # compile
        dr.kernel_history()                                                      # clear
        for cap, res, tg in zip(caps[1:], grids[1:], (0.1, -0.05)):
            reconstruct(cap, resolution=res, extent=(0.2, 1.1, -0.6, 0.6), gate_time_m=tg)
        jit = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert len(jit) >= 2
    assert all(k["cache_hit"] for k in jit), [k.get("operation_count") for k in jit]


def test_aligned_tables():
    a = np.arange(37, dtype=np.float64) * 0.5
    for _ in range(5):
        b = aligned_f32(a)
        assert b.ctypes.data % 64 == 0 and b.dtype == np.float32
        np.testing.assert_array_equal(b, a.astype(np.float32))


def test_green_function_negative_and_zero_frequency():
    w = np.array([-300.0, -20.0, 0.0, 20.0, 300.0])[:, None]
    r = np.array([0.05, 0.5, 2.0])[None, :]
    g = green_2d(w, r)
    assert np.all(np.isfinite(g))
    np.testing.assert_array_equal(g[0], np.conj(g[4]))
    np.testing.assert_array_equal(g[1], np.conj(g[3]))
    np.testing.assert_array_equal(g[2], 0.0)


@pytest.mark.parametrize("sigma_m", [0.015, 0.01])
def test_rsd_below_059_lambda(sigma_m):
    """σ = 0.5 λ and 0.33 λ keep negative frequencies (|ω − ω₀| < 3.7/σ > ω₀): the image used to
    be all NaN; it must be finite and localise the point like σ = λ does (one voxel)."""
    p = (0.7, 0.1)
    cap = point_capture([p], mode="confocal", n_bins=1600)
    assert 3.717 / sigma_m > 2 * np.pi / 0.03       # the kept band reaches ω < 0
    kw = dict(wavelength_m=0.03, depth_range_m=(0.5, 0.9))
    rec = reconstruct_rsd(cap, sigma_m=sigma_m, **kw)
    ref = reconstruct_rsd(cap, sigma_m=0.03, **kw)
    assert np.all(np.isfinite(rec.image)) and rec.image.max() > 0
    dz = rec.x_m[1] - rec.x_m[0]
    dy = rec.y_m[1] - rec.y_m[0]
    got, want = np.array(rec.peak()), np.array(ref.peak())
    assert abs(got[0] - want[0]) <= dz + 1e-9 and abs(got[1] - want[1]) <= dy + 1e-9
    assert abs(got[0] - p[0]) <= 2 * dz and abs(got[1] - p[1]) <= 2 * dy


def test_row_blocks_give_the_same_image_bit_for_bit(monkeypatch):
    """Launches over runs of rows (BLOCK rows, then a tail of powers of two) add the same terms
    in the same order as one launch over all rows of a spot: any BLOCK gives the same field bit
    for bit, with and without the separable grid."""
    import refnlos.imaging.backprojection as bp
    cap = point_capture(PTS, mode="exhaustive", n_spads=13, n_lasers=5, n_bins=1200,
                        sigma_m=0.01)
    rows = capture_rows(cap, phasor_filter(cap.H, cap.delta_t_m, 0.03, 0.03))
    plain = Rows(rows.spad, rows.laser, rows.kappa, rows.H)
    x_m, y_m = voxel_grid((17, 9), (0.2, 1.1, -0.6, 0.6))
    kw = dict(delta_t_m=cap.delta_t_m, t_start_m=cap.t_start_m, gate_times_m=[0.0, 0.1])
    monkeypatch.setattr(bp, "BLOCK", 64)
    one, _ = backproject(rows, x_m, y_m, **kw)           # runs of 8, 4 and 1 SPADs per spot
    assert [len(slots) for _, slots in bp._launches(rows, 1, 64)] == [8, 4, 1] * 5
    for block in (1, 4, 5, 8):
        runs = bp._runs(13, block)
        assert [s for s0, n in runs for s in range(s0, s0 + n)] == list(range(13))
        assert all(n == block or (n < block and n & (n - 1) == 0) for _, n in runs)
        monkeypatch.setattr(bp, "BLOCK", block)
        got, _ = backproject(rows, x_m, y_m, **kw)
        np.testing.assert_array_equal(got, one)
    # rows without the grid: every row its own spot and SPAD, runs over all 65 rows
    flat = {}
    for block in (64, 7):
        monkeypatch.setattr(bp, "BLOCK", block)
        flat[block], _ = backproject(plain, x_m, y_m, **kw)
    np.testing.assert_array_equal(flat[7], flat[64])


def test_magnitude_and_phase_from_the_backend():
    """|field| and arg(field) computed by Dr.Jit equal NumPy's on the downloaded field to float32
    rounding: |z| to 2 ulp (rtol 2.4e-7), the phase to 4e-6 rad where |z| > 1e-3 max (atan2 of
    float32 operands: a few ulp of π). Dr.Jit flushes denormals: a component below
    sqrt(2^-126) ≈ 1.1e-19 drops out of re² + im², an absolute error of at most itself
    (atol 2e-19; the image maximum is ~2)."""
    cap = point_capture(PTS, mode="confocal", n_spads=16, n_bins=1500, sigma_m=0.01)
    # the filtered H reconstruct() computes (float32 transforms), so that rec equals it exactly
    rows = capture_rows(cap, phasor_filter(cap.H, cap.delta_t_m, 0.03, 0.03, single=True))
    x_m, y_m = voxel_grid((29, 13), (0.2, 1.1, -0.6, 0.6))
    field, mag, phase = backproject(rows, x_m, y_m, delta_t_m=cap.delta_t_m, return_phase=True)
    np.testing.assert_allclose(mag, np.abs(field), rtol=2.4e-7, atol=2e-19)
    ok = np.abs(field) > 1e-3 * np.abs(field).max()
    assert ok.mean() > 0.5
    d = np.angle(np.exp(1j * (phase - np.angle(field))))
    assert np.abs(d[ok]).max() < 4e-6
    rec = reconstruct(cap, resolution=(29, 13), extent=(0.2, 1.1, -0.6, 0.6))
    np.testing.assert_array_equal(rec.phase, phase[0])
    np.testing.assert_array_equal(rec.image, mag[0])


def test_reconstruct_single_precision_filter_matches_float64():
    """reconstruct() filters H with float32 transforms: its image equals the backprojection of
    the float64-filtered H to 1e-5 of the image maximum (issue 17's criterion), and within the
    derived bound: each filtered bin of row r is within e_r = 4·2⁻²⁴·log2 L·max|H_f,r|
    (L the real-FFT length; test_filters), a linearly interpolated sample moves by at most
    e_r, so a voxel moves by ≤ Σ_r e_r, plus the float32 accumulation of n_rows terms rounding
    differently (n_rows·2⁻²⁴·|voxel|)."""
    cap = point_capture(PTS[:1], mode="confocal", n_spads=32, n_bins=1500, sigma_m=0.01)
    ext = (0.2, 1.1, -0.6, 0.6)
    rec = reconstruct(cap, resolution=(45, 31), extent=ext)
    Hf = phasor_filter(cap.H, cap.delta_t_m, 0.03, 0.03)
    assert Hf.dtype == np.complex128
    x_m, y_m = voxel_grid((45, 31), ext)
    _, mag = backproject(capture_rows(cap, Hf), x_m, y_m, delta_t_m=cap.delta_t_m,
                         t_start_m=cap.t_start_m)
    err = np.abs(rec.image - mag[0])
    peak = mag[0].max()
    import scipy.fft
    m = len(phasor_kernel(cap.delta_t_m, 0.03, 0.03)) // 2
    L = scipy.fft.next_fast_len(cap.H.shape[1] + 2 * m, real=True)
    bound = (4 * 2.0 ** -24 * np.log2(L) * np.abs(Hf).max(axis=1).sum()
             + Hf.shape[0] * 2.0 ** -24 * mag[0])
    assert np.all(err <= bound)
    assert err.max() <= 1e-5 * peak


def test_untile_index_cache_and_video_frames():
    """The download's lane index (cached per grid shape) equals a fresh build and the tile
    layout of the kernel's lanes written out by hand; each frame of a 3-gate video equals the
    single-gate image at that gate bit for bit (the per-frame offsets of the index)."""
    import refnlos.imaging.backprojection as bp
    from refnlos.runtime.backend import types
    T = types(None)
    nx, ny = 21, 10                                   # not whole tiles: padding is dropped
    bp._UNTILE.clear()
    fresh = bp._untile_index(T, 1, nx, ny).numpy().copy()
    hit = bp._untile_index(T, 1, nx, ny).numpy()
    np.testing.assert_array_equal(hit, fresh)
    ntx = -(-nx // bp.TILE)
    want = [((iy // 8) * ntx + ix // 8) * 64 + (iy % 8) * 8 + ix % 8
            for iy in range(ny) for ix in range(nx)]
    np.testing.assert_array_equal(fresh, want)
    video = bp._untile_index(T, 3, nx, ny).numpy()
    nvox = ntx * -(-ny // 8) * 64
    np.testing.assert_array_equal(video, np.concatenate([fresh + f * nvox for f in range(3)]))
    cap = point_capture(PTS, mode="single", n_spads=13, n_bins=1200, sigma_m=0.01)
    rows = capture_rows(cap, phasor_filter(cap.H, cap.delta_t_m, 0.03, 0.03))
    x_m, y_m = voxel_grid((nx, ny), (0.2, 1.1, -0.6, 0.6))
    kw = dict(delta_t_m=cap.delta_t_m, t_start_m=cap.t_start_m, camera="time-gated")
    gates = [0.0, 0.05, -0.1]
    field, mag = backproject(rows, x_m, y_m, gate_times_m=gates, **kw)
    for g, tg in enumerate(gates):
        f1, m1 = backproject(rows, x_m, y_m, gate_times_m=[tg], **kw)
        np.testing.assert_array_equal(field[g], f1[0])
        np.testing.assert_array_equal(mag[g], m1[0])
