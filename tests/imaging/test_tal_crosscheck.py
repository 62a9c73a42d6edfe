"""Cross-check against tal's backprojection (y-tal 0.20.0, tal.reconstruct.bp), built in memory.

tal's ``bp`` with the CONFOCAL_TIME_GATED camera and no filter sums H at the bin
int((d − t_start)/Δt): refnlos's confocal camera, filter ``none``, ``nearest`` interpolation.
"""
import numpy as np
import pytest

from _imaging_synth import point_capture
from refnlos.imaging import reconstruct

tal = pytest.importorskip("tal")
pytestmark = pytest.mark.validation


def _tal_data(cap, first_and_last=None):
    from validation.tal_interop import tal_capture_data

    return tal_capture_data(cap, first_and_last)


@pytest.mark.parametrize("mode", ["single", "confocal"])
def test_backprojection_matches_tal_bp(mode):
    from tal.enums import CameraSystem, VolumeFormat
    import tal.reconstruct.bp as bp

    cap = point_capture([(0.7, 0.1), (0.5, -0.25)], mode=mode, n_spads=16, n_bins=1600,
                        sigma_m=0.01)
    res, ext = (20, 16), (0.3, 1.1, -0.5, 0.5)
    rec = reconstruct(cap, filter="none", interpolation="nearest", resolution=res, extent=ext)
    X, Y = np.meshgrid(rec.x_m, rec.y_m, indexing="xy")
    vol = np.stack([X, Y, np.zeros_like(X)], -1).astype(np.float32)       # (ny, nx, 3)
    # no try/except: an error in refnlos's conversion or in tal is a failure, not a skip
    out = bp.solve(_tal_data(cap), vol.reshape(-1, 3), volume_format=VolumeFormat.N_3,
                   camera_system=CameraSystem.CONFOCAL_TIME_GATED, progress=False)
    out = np.asarray(out)
    if out.size != res[0] * res[1]:   # tal returns all gates for this camera: take t_g = 0
        out = out.reshape(-1, res[0] * res[1])[0]
    ref = np.abs(out.reshape(res[1], res[0]))
    scale = ref.max()
    # measured: identical to float32 rounding (max rel. difference 1.5e-7 over all voxels);
    # float32 distances on both sides could flip a bin in rare voxels, hence the 99%
    close = np.abs(rec.image - ref) <= 1e-5 * scale
    assert close.mean() >= 0.99
    np.testing.assert_allclose(rec.image.sum(), ref.sum(), rtol=1e-3)
