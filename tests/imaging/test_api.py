"""reconstruct() input validation, params, progressive(), video and the Reconstruction object."""
import numpy as np
import pytest

from _imaging_synth import point_capture
from refnlos.imaging import progressive, reconstruct, reconstruct_video

EXT = (0.2, 1.19, -0.5, 0.5)
RES = (60, 60)


@pytest.fixture(scope="module")
def cap():
    return point_capture([(0.7, 0.1)], mode="confocal", n_bins=1600)


@pytest.mark.parametrize("kw,match", [
    (dict(camera="pinhole"), "camera"),
    (dict(filter="gauss"), "filter"),
    (dict(wavelength_m=-0.03), "wavelength_m"),
    (dict(wavelength_m=0.005), "Nyquist"),
    (dict(sigma_m=0.0), "sigma_m"),
    (dict(cycles=-1), "cycles"),
    (dict(resolution=(0, 10)), "resolution"),
    (dict(resolution=(10.5, 10)), "resolution"),
    (dict(extent=(1, 0, -1, 1)), "extent"),
    (dict(interpolation="cubic"), "interpolation"),
    (dict(filter="log", log_size_px=0), "log_size_px"),
    (dict(camera="steady-state", gate_time_m=0.5), "gate_time_m"),
    (dict(camera="steady-state", steady_gate_stride=0), "steady_gate_stride"),
    (dict(gate_time_m=float("nan")), "gate_time_m"),
])
def test_bad_settings_name_the_parameter(cap, kw, match):
    settings = dict(resolution=RES, extent=EXT)
    settings.update(kw)
    with pytest.raises(ValueError, match=match):
        reconstruct(cap, **settings)


def test_bad_captures(cap):
    nan = cap.replace(H=np.where(np.arange(cap.n_bins) == 5, np.nan, cap.H))
    with pytest.raises(ValueError, match="NaN"):
        reconstruct(nan, resolution=RES, extent=EXT)
    wrong = cap.replace(laser_points=cap.spad_points + 0.01)
    with pytest.raises(ValueError, match="laser_points"):
        reconstruct(wrong, resolution=RES, extent=EXT)
    with pytest.raises(TypeError, match="Capture"):
        reconstruct(np.zeros((4, 4)))
    ex = point_capture([(0.7, 0.1)], mode="exhaustive", n_spads=8, n_lasers=3, n_bins=1600)
    ex.laser_points = ex.laser_points[:2]     # corrupt after construction: mode mismatch
    with pytest.raises(ValueError, match="laser"):
        reconstruct(ex, resolution=RES, extent=EXT)


def test_params_record_settings_and_aliases(cap):
    rec = reconstruct(cap, camera="Confocal", filter="Phasor-based", wavelength_m=0.04,
                      cycles=4, resolution=RES, extent=EXT)
    assert rec.camera == "confocal" and rec.filter == "phasor"
    assert rec.params["wavelength_m"] == 0.04
    assert rec.params["sigma_m"] == pytest.approx(4 * 0.04 / 6)
    assert rec.params["resolution"] == RES and rec.params["extent"] == EXT
    assert rec.params["mode"] == "confocal" and rec.params["delta_t_m"] == cap.delta_t_m
    # the fft and direct phasor convolutions give the same image
    rec2 = reconstruct(cap, wavelength_m=0.04, cycles=4, resolution=RES, extent=EXT,
                       phasor_method="direct")
    np.testing.assert_allclose(rec2.image, rec.image, rtol=1e-5, atol=1e-6 * rec.image.max())
    assert rec.normalized().max() == pytest.approx(1.0)
    l, r, b, t = rec.extent
    assert (l, r, b, t) == pytest.approx(EXT)


def test_progressive_is_the_running_mean(cap):
    rng = np.random.default_rng(3)
    batches = [cap.replace(H=(cap.H * rng.uniform(0.5, 1.5)).astype(np.float32), samples=s)
               for s in (100, 300, 600)]
    recs = list(progressive(iter(batches), resolution=RES, extent=EXT))
    assert [r.params["batches"] for r in recs] == [1, 2, 3]
    assert recs[-1].params["samples"] == 1000
    mean = sum(b.H.astype(np.float64) * b.samples for b in batches) / 1000
    ref = reconstruct(cap.replace(H=mean.astype(np.float32)), resolution=RES, extent=EXT)
    np.testing.assert_allclose(recs[-1].image, ref.image, rtol=1e-5, atol=1e-6 * ref.image.max())
    first = reconstruct(batches[0], resolution=RES, extent=EXT)
    np.testing.assert_allclose(recs[0].image, first.image, rtol=1e-6)


def test_video_validation(cap):
    with pytest.raises(ValueError, match="steady-state"):
        reconstruct_video(cap, [0.1], camera="steady-state", resolution=RES, extent=EXT)
    with pytest.raises(ValueError, match="gate_times_m"):
        reconstruct_video(cap, [], resolution=RES, extent=EXT)
    vid = reconstruct_video(cap, [0.0, 0.1], filter="laplacian", resolution=RES, extent=EXT)
    assert vid.frames.shape == (2, RES[1], RES[0])
    assert vid.frame(1).params["gate_time_m"] == 0.1
