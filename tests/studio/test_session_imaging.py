"""The studio's cancellable imaging (issue #34): an image computed in blocks is the image
:func:`refnlos.api.reconstruct` computes in one call; the steady-state camera is imaged on a
coarser grid with a notice; an edit or Stop ends an image between blocks; paths/s is the
tracing rate."""
from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from refnlos import api
from refnlos.studio import session as sm
from refnlos.studio.session import Session, decode_frame

# the blocks of an image behind the relay wall each warn (the studio hides it; pytest shows it)
pytestmark = pytest.mark.filterwarnings("ignore:extent. the grid")


@pytest.fixture(scope="module")
def line_capture():
    sc = api.load_scene("Line")
    return sc, api.render(sc, samples=20_000)


class _Probe(Session):
    """A session that is never run by a pool: its imaging is called directly."""

    def __init__(self, scene, capture):
        self.sent = []
        super().__init__("probe", self.sent.append, lambda b: None, scene,
                         pool=_NoPool())
        self.capture = capture
        self._pending = None        # the first scene taken (nothing waits)


class _NoPool:
    def wake(self, s):
        pass

    def leave(self, s):
        return True


@pytest.mark.parametrize("camera,filt", [("confocal", "phasor"), ("time-gated", "none"),
                                         ("confocal", "laplacian"), ("confocal", "log"),
                                         ("steady-state", "phasor")])
def test_an_image_in_blocks_is_the_image_in_one_call(line_capture, monkeypatch, camera, filt):
    sc, cap = line_capture
    res = (40, 24) if camera == "steady-state" else (100, 52)
    rs = dataclasses.replace(sc.reconstruction, camera=camera, filter=filt, resolution=res,
                             gate_time_m=0.4 if camera == "time-gated" else 0.0)
    scene = sc.replace(reconstruction=rs)
    want = api.reconstruct(cap, **api.reconstruction_kwargs(rs))
    monkeypatch.setattr(sm, "STRIP_ABOVE_S", 0.0)
    monkeypatch.setattr(sm, "STRIP_S", 1e-12)          # the smallest blocks: 8 x 8 voxels
    monkeypatch.setattr(sm, "MAX_BLOCKS", 10 ** 6)
    monkeypatch.setattr(sm, "STEADY_FRAME_S", 1e9)
    p = _Probe(scene, cap)
    got, notice, _ = p._reconstruct()
    assert notice is None and got.params["blocks"] > 4
    assert got.image.shape == want.image.shape
    np.testing.assert_allclose(got.x_m, want.x_m, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got.y_m, want.y_m, rtol=0, atol=1e-12)
    # the same voxels; the kernels compute a voxel's position in float32 from its block's
    # origin, so single voxels differ by float rounding (measured: <= 1.2e-4 of the maximum
    # after the Laplacian, 2.5e-5 otherwise)
    m = float(np.abs(want.image).max())
    np.testing.assert_allclose(got.image, want.image, rtol=0, atol=3e-4 * m)
    assert np.mean(np.abs(got.image - want.image)) < 1e-5 * m
    assert (got.phase is None) == (want.phase is None)
    assert got.filter == want.filter and got.camera == want.camera


def test_steady_state_on_a_large_grid_is_coarsened_and_says_so(line_capture, monkeypatch):
    sc, cap = line_capture
    rs = dataclasses.replace(sc.reconstruction, camera="steady-state", resolution=(910, 512))
    p = _Probe(sc.replace(reconstruction=rs), cap)
    monkeypatch.setattr(sm, "STEADY_FRAME_S", 0.3)
    t0 = time.perf_counter()
    rec, notice, dt = p._reconstruct()
    wall = time.perf_counter() - t0
    ny, nx = rec.image.shape
    assert nx * ny < 910 * 512 / 50 and abs(nx / ny - 910 / 512) < 0.2
    assert "steady-state" in notice and "910×512" in notice and f"{nx}×{ny}" in notice
    assert wall < 10.0, wall      # 0.3 s planned; ~130 s at 910 x 512


def test_an_edit_or_stop_ends_an_image_between_blocks(line_capture, monkeypatch):
    sc, cap = line_capture
    rs = dataclasses.replace(sc.reconstruction, camera="steady-state", resolution=(160, 90))
    p = _Probe(sc.replace(reconstruction=rs), cap)
    monkeypatch.setattr(sm, "STEADY_FRAME_S", 1e9)
    calls = []
    real = sm.api.reconstruct

    class _Api:
        def __getattr__(self, name):
            return getattr(api, name)

        def reconstruct(self, *a, **k):
            calls.append(time.perf_counter())
            if len(calls) == 3:
                p._stop = True          # Stop pressed while the third block runs
            return real(*a, **k)

    monkeypatch.setattr(sm, "api", _Api())
    with pytest.raises(sm._Cancelled):
        p._reconstruct()
    assert len(calls) == 3
    assert any(m.get("state") == "imaging" for m in p.sent)    # the page was told


def test_frames_report_the_tracing_rate_and_the_imaging_time():
    sc = api.load_scene("Line")
    sc = sc.replace(capture=dataclasses.replace(sc.capture, samples=30_000),
                    reconstruction=dataclasses.replace(sc.reconstruction,
                                                       resolution=(128, 72)))
    msgs, frames = [], []
    s = Session("t", msgs.append, lambda b: frames.append(decode_frame(b)), sc)
    try:
        t0 = time.monotonic()
        while not any(m.get("state") == "done" for m in msgs) and time.monotonic() - t0 < 60:
            time.sleep(0.02)
        done = [m for m in msgs if m.get("state") == "done"][0]
        h = frames[-1][0]
        assert h["samples"] == 30_000 and done["paths_per_s"] == h["paths_per_s"]
        # paths over the time in batches: at least the wall-clock rate
        assert h["paths_per_s"] >= h["samples"] / h["elapsed_s"] * 0.99
        assert h["recon_s"] > 0 and h["labels"]["image"].endswith("(rad⁻¹ for 1 W of laser)")
        assert h["setup"]["wall"] == [[1.2, -1.0], [1.2, 1.0]] and len(h["setup"]["spads"]) == 64
        assert h["spad_axis"]["label"] == "SPAD position y (m)"
    finally:
        s.close()
