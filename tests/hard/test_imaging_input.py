"""Imaging rejects or warns about settings that cannot work, before allocating anything:
memory of the voxel grid, phasor wavelength below the bins' Nyquist limit, a grid behind the
relay wall, wave solvers on data they cannot use."""
import time
import warnings

import numpy as np
import pytest

from refnlos.capture import Capture
from refnlos.imaging import (ReconstructionWarning, check_memory, reconstruct, reconstruct_fk,
                             reconstruct_lct)


def _capture(mode="single", n_spads=8, n_bins=400, delta_t_m=0.003):
    ys = np.linspace(-0.5, 0.5, n_spads)
    s = np.stack([np.full(n_spads, 1.2), ys], 1)
    rng = np.random.default_rng(0)
    H = rng.random((n_spads, n_bins)).astype(np.float32)
    lp = s.copy() if mode == "confocal" else np.array([[1.2, 0.0]])
    return Capture(H=H, mode=mode, spad_points=s, spad_normals=np.tile([-1.0, 0.0], (n_spads, 1)),
                   laser_points=lp, laser_normals=np.tile([-1.0, 0.0], (len(lp), 1)),
                   laser_origin=(0.0, -0.6), sensor_origin=(0.0, -0.6), delta_t_m=delta_t_m)


def test_huge_grid_fails_fast_naming_the_grid():
    cap = _capture()
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match=r"resolution: a 100000x100000 grid.*GiB"):
        reconstruct(cap, resolution=(100_000, 100_000), filter="none")
    assert time.perf_counter() - t0 < 2.0          # nothing was allocated or traced
    # the estimate is the documented per-voxel cost times the grid (plus the filtered H)
    need = check_memory((910, 512), 1, cap)
    assert need == 40 * 910 * 512 + 48 * cap.H.size   # documented: 40 B per voxel, 48 B per H entry


def test_video_memory_counts_frames():
    from refnlos.imaging import reconstruct_video
    import refnlos.imaging.pipeline as im  # where the limit lives

    cap = _capture()
    old = im.MAX_BYTES
    try:
        im.MAX_BYTES = im.BYTES_PER_VOXEL * 100 * 100 * 10 + im.BYTES_PER_H_ENTRY * cap.H.size      # exactly 10 frames fit
        reconstruct_video(cap, np.zeros(10), resolution=(100, 100), filter="none")
        with pytest.raises(ValueError, match="11 frame"):
            reconstruct_video(cap, np.zeros(11), resolution=(100, 100), filter="none")
    finally:
        im.MAX_BYTES = old


def test_phasor_wavelength_below_nyquist():
    cap = _capture(delta_t_m=0.01)
    with pytest.raises(ValueError, match=r"wavelength_m: 0.01.*Nyquist.*0.02"):
        reconstruct(cap, filter="phasor", wavelength_m=0.01, resolution=(8, 8))
    reconstruct(cap, filter="phasor", wavelength_m=0.02, sigma_m=0.05, resolution=(8, 8))
    with pytest.raises(ValueError, match="wavelength_m"):
        reconstruct(cap, filter="phasor", wavelength_m=-0.03, resolution=(8, 8))


def test_grid_behind_wall_warns():
    cap = _capture()
    with pytest.warns(ReconstructionWarning, match="behind the relay wall"):
        reconstruct(cap, filter="none", resolution=(8, 8), extent=(1.3, 2.0, -1, 1))
    with warnings.catch_warnings():
        warnings.simplefilter("error", ReconstructionWarning)
        reconstruct(cap, filter="none", resolution=(8, 8), extent=(-1.0, 1.19, -1, 1))
        # a grid touching the wall plane, or straddling it, is not behind it
        reconstruct(cap, filter="none", resolution=(8, 8), extent=(1.0, 1.4, -1, 1))


@pytest.mark.parametrize("solver", [reconstruct_fk, reconstruct_lct])
def test_confocal_solvers_reject_non_confocal_data(solver):
    with pytest.raises(ValueError, match="capture.mode"):
        solver(_capture("single"))


def test_confocal_camera_on_inconsistent_data():
    cap = _capture("confocal")
    bad = cap.replace(laser_points=cap.laser_points + 0.01)
    with pytest.raises(ValueError, match="capture.laser_points"):
        reconstruct(bad, camera="confocal", resolution=(8, 8))
    nan = cap.replace(H=np.where(np.arange(cap.H.size).reshape(cap.H.shape) == 5, np.nan, cap.H))
    with pytest.raises(ValueError, match="NaN"):
        reconstruct(nan, camera="confocal", resolution=(8, 8))
