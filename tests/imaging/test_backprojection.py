"""Backprojection cameras on analytic point-reflector captures, and the kernel vs a NumPy
reference implementation."""
import numpy as np
import pytest

from _imaging_synth import point_capture
from refnlos.imaging import reconstruct, reconstruct_video
from refnlos.imaging.backprojection import backproject, capture_rows
from refnlos.imaging.reconstruction import voxel_grid

P = np.array([0.7, 0.1])
# hidden side only (the image behind the wall, x > 1.2, is the mirror image by symmetry)
EXTENT = (0.2, 1.19, -0.5, 0.5)
RES = (90, 90)
VOXEL = max((EXTENT[1] - EXTENT[0]) / RES[0], (EXTENT[3] - EXTENT[2]) / RES[1])


def _assert_peak(rec, p=P, voxels=1.0):
    x, y = rec.peak()
    assert abs(x - p[0]) <= voxels * VOXEL + 1e-9 and abs(y - p[1]) <= voxels * VOXEL + 1e-9, \
        (x, y, p)


@pytest.mark.parametrize("mode", ["single", "confocal", "exhaustive"])
@pytest.mark.parametrize("filt", ["none", "phasor", "laplacian", "log"])
def test_confocal_camera_localises_point(mode, filt):
    cap = point_capture([P], mode=mode, n_spads=32 if mode == "exhaustive" else 64,
                        n_lasers=8)
    rec = reconstruct(cap, camera="confocal", filter=filt, resolution=RES, extent=EXTENT,
                      log_size_px=15, log_sigma_px=1.5)
    _assert_peak(rec)
    assert rec.image.shape == (RES[1], RES[0]) and rec.image.dtype == np.float32
    if filt == "phasor":
        assert rec.complex_image is not None and rec.phase is not None


def test_time_gated_camera_at_the_right_gate():
    # single capture: t_g = |x_l − p| refocuses the time-gated camera at p
    cap = point_capture([P], mode="single")
    xl = cap.laser_points[0]
    tg = float(np.linalg.norm(xl - P))
    rec = reconstruct(cap, camera="time-gated", filter="phasor", gate_time_m=tg,
                      resolution=RES, extent=EXTENT)
    _assert_peak(rec)
    # at a wrong gate the point is not in focus: the peak value drops
    off = reconstruct(cap, camera="time-gated", filter="phasor", gate_time_m=tg + 0.2,
                      resolution=RES, extent=EXTENT)
    assert off.image.max() < 0.7 * rec.image.max()
    # the time-gated camera of a single capture with t_g = |x_l − x_v| is the confocal camera:
    # the video frame at gate tg equals the confocal image at the voxel p (interpolation aside)
    vid = reconstruct_video(cap, [tg - 0.1, tg, tg + 0.1], filter="phasor", resolution=RES,
                            extent=EXTENT)
    assert vid.frames.shape == (3, RES[1], RES[0])
    assert np.argmax(vid.frames.reshape(3, -1).max(axis=1)) == 1
    np.testing.assert_allclose(vid.frames[1], rec.image, rtol=1e-5, atol=1e-6 * rec.image.max())


def _numpy_reference(cap, Hf, x_m, y_m, cam_c, tg, linear=True):
    """Independent dense evaluation of Σ_r H_f(r, |s−v| + c|l−v| + κ + t_g) (np.interp)."""
    rows = capture_rows(cap, Hf)
    X, Y = np.meshgrid(x_m, y_m)
    V = np.stack([X, Y], -1)
    # H is 0 outside the window: pad one zero bin each side, interpolate between bin centres
    centres = cap.t_start_m + (np.arange(-1, cap.n_bins + 1) + 0.5) * cap.delta_t_m
    out = np.zeros(X.shape, complex)
    for r in range(len(rows.kappa)):
        t = (np.linalg.norm(V - rows.spad[r], axis=-1) + cam_c * np.linalg.norm(V - rows.laser[r], axis=-1)
             + rows.kappa[r] + tg)
        h = rows.H[r]
        if linear:
            hp = np.concatenate([[0], h, [0]])
            out += (np.interp(t, centres, hp.real, left=0, right=0)
                    + 1j * np.interp(t, centres, np.imag(hp), left=0, right=0))
        else:
            k = np.floor((t - cap.t_start_m) / cap.delta_t_m).astype(int)
            ok = (k >= 0) & (k < cap.n_bins)
            out += np.where(ok, h[np.clip(k, 0, cap.n_bins - 1)], 0)
    return out


@pytest.mark.parametrize("mode,camera,interp,t_start,fl", [
    ("single", "confocal", "linear", 0.0, True),
    ("confocal", "time-gated", "nearest", 0.0, True),
    ("exhaustive", "confocal", "linear", 1.5, True),
    ("confocal", "confocal", "linear", 0.3, False),
])
def test_kernel_matches_numpy_reference(mode, camera, interp, t_start, fl):
    from refnlos.imaging.filters import phasor_filter
    cap = point_capture([P, (0.5, -0.2)], mode=mode, n_spads=16, n_lasers=4, n_bins=1500,
                        t_start=t_start, first_and_last=fl, sigma_m=0.01)
    Hf = phasor_filter(cap.H, cap.delta_t_m, 0.03, 0.03)
    x_m, y_m = voxel_grid((23, 17), (0.2, 1.1, -0.6, 0.6))
    tg = 0.05
    field, mag = backproject(capture_rows(cap, Hf), x_m, y_m, delta_t_m=cap.delta_t_m,
                             t_start_m=cap.t_start_m, camera=camera, gate_times_m=[tg],
                             interpolation=interp)
    ref = _numpy_reference(cap, Hf, x_m, y_m, 1.0 if camera == "confocal" else 0.0, tg,
                           linear=interp == "linear")
    scale = np.abs(ref).max()
    assert scale > 0
    assert np.max(np.abs(field[0] - ref)) < 2e-4 * scale


def test_first_and_last_and_t_start_are_respected():
    a = point_capture([P], mode="confocal", first_and_last=True)
    b = point_capture([P], mode="confocal", first_and_last=False)
    c = point_capture([P], mode="confocal", first_and_last=True, t_start=1.0, n_bins=1700)
    for cap in (a, b, c):
        _assert_peak(reconstruct(cap, resolution=RES, extent=EXTENT))
    # ignoring first_and_last (pretending the device distances were not recorded) defocuses
    wrong = b.replace(first_and_last=True)
    ra = reconstruct(a, resolution=RES, extent=EXTENT)
    rw = reconstruct(wrong, resolution=RES, extent=EXTENT)
    assert rw.image.max() < 0.3 * ra.image.max()


def test_steady_state_equals_sum_of_gated_frames():
    cap = point_capture([P], mode="single", n_spads=16, n_bins=1300, sigma_m=0.01)
    res, ext = (12, 10), (0.4, 1.0, -0.3, 0.4)
    ss = reconstruct(cap, camera="steady-state", filter="phasor", resolution=res, extent=ext)
    gates = np.arange(cap.n_bins) * cap.delta_t_m
    vid = reconstruct_video(cap, gates, filter="phasor", resolution=res, extent=ext)
    np.testing.assert_allclose(ss.image, vid.frames.sum(axis=0), rtol=2e-4)
    # every 4th gate, weighted by 4, approximates the full sum
    ss4 = reconstruct(cap, camera="steady-state", filter="phasor", resolution=res, extent=ext,
                      steady_gate_stride=4)
    np.testing.assert_allclose(ss4.image, ss.image, rtol=0.05)
    # the steady-state image of a single point still localises it laterally
    x, y = ss.peak()
    assert abs(y - P[1]) <= (ext[3] - ext[2]) / res[1]


def test_grid_conventions():
    x, y = voxel_grid((4, 2), (0.0, 4.0, -1.0, 1.0))
    np.testing.assert_allclose(x, [0.5, 1.5, 2.5, 3.5])
    np.testing.assert_allclose(y, [-0.5, 0.5])
    # image[iy, ix] at (x[ix], y[iy]) with y increasing with iy: a point near the top right
    cap = point_capture([(0.9, 0.35)], mode="confocal")
    rec = reconstruct(cap, resolution=(40, 40), extent=(0.2, 1.19, -0.5, 0.5))
    iy, ix = np.unravel_index(np.argmax(rec.image), rec.image.shape)
    assert iy > 30 and ix > 25
