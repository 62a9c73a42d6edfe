"""Reconstruction files (.npy/.npz/.h5 lossless), PNG pictures (size, normalisation, y up,
tone, colormap, overlay), phase pictures, videos, atomic writes."""
from __future__ import annotations

import os
from types import SimpleNamespace

import matplotlib
import numpy as np
import pytest
from PIL import Image

from refnlos.io import images
from refnlos.io.images import (ImageData, ImageFileError, load_image, save_image,
                               save_phase_png, save_video, tone_map)

HOT = matplotlib.colormaps["hot"]


def hot_rgb(v):
    return np.array(HOT(v, bytes=True)[:3])


def make_recon(nx=37, ny=21, seed=0):
    rng = np.random.default_rng(seed)
    x = np.linspace(-1.78, 1.78, nx)
    y = np.linspace(-1.0, 1.0, ny)
    img = rng.random((ny, nx), dtype=np.float32)
    img[0, 0] = np.float32(1e-45)  # a subnormal: lossless means bit for bit
    img[3, 30] = 2.0  # the maximum, in the lower half (small y)
    phase = rng.uniform(-np.pi, np.pi, (ny, nx)).astype(np.float32)
    # duck typing: any object with the Reconstruction attributes
    return SimpleNamespace(image=img, phase=phase, x_m=x, y_m=y, camera="confocal",
                           filter="phasor", params={"wavelength_m": 0.03, "sigma_m": 1e-5,
                                                    "resolution": [nx, ny]})


@pytest.mark.parametrize("ext", [".npz", ".h5"])
def test_npz_h5_round_trip_is_lossless(tmp_path, ext):
    rec = make_recon()
    p = tmp_path / f"img{ext}"
    save_image(p, rec)
    back = load_image(p)
    assert back.image.dtype == np.float32
    assert np.array_equal(back.image.view(np.uint32), rec.image.view(np.uint32))
    assert np.array_equal(back.phase.view(np.uint32), rec.phase.view(np.uint32))
    assert np.array_equal(back.x_m, rec.x_m) and np.array_equal(back.y_m, rec.y_m)
    assert back.camera == "confocal" and back.filter == "phasor"
    assert back.params == rec.params


def test_npy_and_plain_array(tmp_path):
    arr = np.arange(12, dtype=np.float64).reshape(3, 4) / 7
    save_image(tmp_path / "a.npy", arr)
    assert np.array_equal(np.load(tmp_path / "a.npy"), arr)
    back = load_image(tmp_path / "a.npy")
    assert back.x_m is None and np.array_equal(back.image, arr)
    save_image(tmp_path / "a.npz", arr)  # no coordinates: stored without them
    b = load_image(tmp_path / "a.npz")
    assert b.x_m is None and b.phase is None and b.camera is None and b.params == {}
    assert np.array_equal(b.image, arr) and b.image.dtype == np.float64


def test_png_size_max_and_y_up(tmp_path):
    rec = make_recon()
    p = tmp_path / "img.png"
    save_image(p, rec)
    pic = np.asarray(Image.open(p).convert("RGB"))
    ny, nx = rec.image.shape
    assert pic.shape == (ny, nx, 3)
    # the maximum (row 3 = y near -0.7) is white and at the bottom of the picture (y up)
    assert np.array_equal(pic[ny - 1 - 3, 30], [255, 255, 255])
    assert np.array_equal(pic[ny - 1 - 3, 30], hot_rgb(1.0))
    white = np.all(pic == 255, axis=-1)
    assert white.sum() == 1
    # every pixel is the hot colour of image / max
    want = HOT(rec.image.astype(np.float64) / 2.0, bytes=True)[..., :3][::-1]
    assert np.array_equal(pic, want)


def test_png_tones(tmp_path):
    img = np.array([[0.0, 1e-3, 0.25, 1.0]], dtype=np.float32)
    for tone, want in (("linear", [0.0, 1e-3, 0.25, 1.0]), ("sqrt", [0.0, 0.0316227766, 0.5, 1.0]),
                       ("log", [0.0, 0.0, 1 - np.log10(4) / 3, 1.0])):
        v = tone_map(img, tone)
        assert np.allclose(v[0], want, atol=1e-7), tone
        save_image(tmp_path / f"{tone}.png", img, tone=tone)
        pic = np.asarray(Image.open(tmp_path / f"{tone}.png").convert("RGB"))
        assert np.array_equal(pic[0], HOT(np.array(want), bytes=True)[:, :3])


def test_signed_image_is_shown_min_to_max(tmp_path):
    img = np.array([[-1.0, 0.0, 1.0]])  # a Laplacian-filtered image is signed
    assert np.allclose(tone_map(img), [[0.0, 0.5, 1.0]])
    assert np.allclose(tone_map(img, normalize="max"), [[0.0, 0.0, 1.0]])
    assert np.allclose(tone_map(np.array([[0.5, 1.0]])), [[0.5, 1.0]])  # not min-max


def test_png_overlay_draws_the_scene(tmp_path):
    rec = make_recon(nx=101, ny=51)
    rec.image[:] = 0.0
    seg = np.array([[[0.0, -0.6], [0.0, 0.6]]])  # vertical segment at x = 0
    save_image(tmp_path / "o.png", rec, overlay=seg)
    pic = np.asarray(Image.open(tmp_path / "o.png").convert("RGB"))
    cyan = np.all(pic == [0, 255, 255], axis=-1)
    cols = np.unique(np.nonzero(cyan)[1])
    assert list(cols) == [50]  # x_m[50] = 0
    rows = np.nonzero(cyan[:, 50])[0]
    ys = rec.y_m[::-1][rows]  # picture rows are y-flipped
    assert ys.min() == pytest.approx(-0.6, abs=0.021) and ys.max() == pytest.approx(0.6, abs=0.021)
    with pytest.raises(ImageFileError, match="coordinates"):
        save_image(tmp_path / "x.png", rec.image, overlay=seg)


def _draw_one_by_one(rgb, segments, x_m, y_m, color):
    """Reference rasteriser: each segment on its own, n points at np.linspace(0, 1, n)."""
    out = rgb.copy()
    ny, nx = out.shape[:2]
    dx = (x_m[-1] - x_m[0]) / (nx - 1) if nx > 1 else 1.0
    dy = (y_m[-1] - y_m[0]) / (ny - 1) if ny > 1 else 1.0
    for a, b in np.asarray(segments, dtype=np.float64):
        n = int(np.ceil(2 * max(abs(b[0] - a[0]) / abs(dx), abs(b[1] - a[1]) / abs(dy)))) + 2
        t = np.linspace(0.0, 1.0, n)
        px = np.rint((a[0] + t * (b[0] - a[0]) - x_m[0]) / dx).astype(np.int64)
        py = np.rint((a[1] + t * (b[1] - a[1]) - y_m[0]) / dy).astype(np.int64)
        ok = (px >= 0) & (px < nx) & (py >= 0) & (py < ny)
        out[py[ok], px[ok]] = color
    return out


def test_draw_segments_is_the_per_segment_rasteriser():
    """All segments in one NumPy pass: the same pixels as drawing them one by one (random
    segments partly outside the picture, reversed x axes, points, one-pixel pictures)."""
    rng = np.random.default_rng(3)
    for trial in range(40):
        ny, nx = (int(v) for v in rng.integers(1, 200, 2))
        x_m = np.linspace(*np.sort(rng.uniform(-2, 2, 2)), nx)
        y_m = np.linspace(*np.sort(rng.uniform(-1, 3, 2)), ny)
        if trial % 3 == 1:
            x_m = x_m[::-1]
        segs = rng.uniform(-3, 3, (int(rng.integers(0, 40)), 2, 2))
        if trial % 5 == 2 and len(segs):
            segs[0, 1] = segs[0, 0]                 # a point
        rgb = rng.integers(0, 255, (ny, nx, 3)).astype(np.uint8)
        got = images.draw_segments(rgb, segs, x_m, y_m, (0, 255, 255))
        np.testing.assert_array_equal(got, _draw_one_by_one(rgb, segs, x_m, y_m, (0, 255, 255)))
        assert got is not rgb


def test_phase_png(tmp_path):
    phase = np.array([[-np.pi, 0.0, np.pi, np.pi / 2]])
    save_phase_png(tmp_path / "ph.png", phase)
    pic = np.asarray(Image.open(tmp_path / "ph.png").convert("RGB"))
    assert pic.shape == (1, 4, 3)
    assert np.array_equal(pic[0, 0], pic[0, 2])  # cyclic: −π and π look the same
    tw = matplotlib.colormaps["twilight"]
    assert np.array_equal(pic[0, 3], tw(0.75, bytes=True)[:3])
    rec = make_recon()
    rec.phase = None
    with pytest.raises(ImageFileError, match="no phase"):
        save_phase_png(tmp_path / "ph2.png", rec)


def test_gif_video(tmp_path):
    frames = np.stack([np.full((6, 9), float(k)) for k in range(1, 5)])
    frames[:, 0, 0] = 0.0
    save_video(tmp_path / "v.gif", frames, fps=20)
    im = Image.open(tmp_path / "v.gif")
    assert im.n_frames == 4 and im.size == (9, 6)
    im.seek(3)
    last = np.asarray(im.convert("RGB"))
    assert np.array_equal(last[2, 4], [255, 255, 255])  # global scale: last frame is the max
    im.seek(0)
    first = np.asarray(im.convert("RGB"))
    assert not np.array_equal(first[2, 4], [255, 255, 255])


def test_mp4_needs_ffmpeg(tmp_path):
    try:
        import imageio_ffmpeg  # noqa: F401
        pytest.skip("imageio-ffmpeg is installed")
    except ImportError:
        pass
    with pytest.raises(ImageFileError, match="imageio-ffmpeg"):
        save_video(tmp_path / "v.mp4", np.ones((2, 4, 4)))
    assert not (tmp_path / "v.mp4").exists()


def test_bad_inputs_are_named(tmp_path):
    with pytest.raises(ImageFileError, match="extension '.jpg'"):
        save_image(tmp_path / "a.jpg", np.ones((2, 2)))
    with pytest.raises(ImageFileError, match=r"2-D \(ny, nx\)"):
        save_image(tmp_path / "a.npz", np.ones((2, 2, 2)))
    with pytest.raises(ImageFileError, match="complex"):
        save_image(tmp_path / "a.png", np.ones((2, 2), complex))
    with pytest.raises(ImageFileError, match="tone"):
        save_image(tmp_path / "a.png", np.ones((2, 2)), tone="gamma")
    with pytest.raises(ImageFileError, match="colormap"):
        save_image(tmp_path / "a.png", np.ones((2, 2)), cmap="nope")
    from refnlos.io.hdf5 import write_capture
    from _io_captures import build_capture

    write_capture(tmp_path / "cap.h5", build_capture("single"))
    with pytest.raises(ImageFileError, match="read_capture"):
        load_image(tmp_path / "cap.h5")
    assert not any(n.endswith(".tmp") for n in os.listdir(tmp_path))


def test_failed_png_write_keeps_previous_file(tmp_path, monkeypatch):
    p = tmp_path / "img.png"
    save_image(p, np.ones((3, 3)))
    before = p.read_bytes()

    def boom(path, rgb):
        with images.atomic_path(path) as tmp:
            open(tmp, "wb").write(b"\x89PNG partial")
            raise OSError("disk full")
    monkeypatch.setattr(images, "_write_png", boom)
    with pytest.raises(OSError, match="disk full"):
        save_image(p, np.zeros((3, 3)))
    assert p.read_bytes() == before and sorted(os.listdir(tmp_path)) == ["img.png"]


def test_image_data_extent():
    d = ImageData(image=np.zeros((2, 3)), x_m=np.array([0.0, 1.0, 2.0]), y_m=np.array([0.0, 2.0]))
    assert d.extent == (-0.5, 2.5, -1.0, 3.0)


def test_real_reconstruction_classes(tmp_path):
    rmod = pytest.importorskip("refnlos.imaging.reconstruction")
    x_m, y_m = rmod.voxel_grid((12, 7), (-1.0, 1.0, -0.5, 0.5))
    img = np.zeros((7, 12), np.float32)
    img[5, 2] = 4.0
    rec = rmod.Reconstruction(img, x_m, y_m, "time-gated", "laplacian",
                              params={"gate_time_m": 1.5})
    save_image(tmp_path / "r.h5", rec)
    back = load_image(tmp_path / "r.h5")
    assert np.array_equal(back.image, img) and back.camera == "time-gated"
    assert back.extent == pytest.approx(rec.extent)
    save_image(tmp_path / "r.png", rec)
    pic = np.asarray(Image.open(tmp_path / "r.png").convert("RGB"))
    assert np.array_equal(pic[7 - 1 - 5, 2], [255, 255, 255])
    video = rmod.VideoReconstruction(np.stack([img, 2 * img, 3 * img]), [0.1, 0.2, 0.3], x_m,
                                     y_m, "time-gated", "none")
    save_video(tmp_path / "v.gif", video)
    assert Image.open(tmp_path / "v.gif").n_frames == 3


@pytest.mark.parametrize("cmap", ["hot", "gray", "inferno", "twilight", "tab10"])
def test_colorize_is_the_matplotlib_colormap(cmap):
    """colorize's table lookup gives matplotlib's colours byte for byte (edges, NaN → black)."""
    rng = np.random.default_rng(3)
    v = rng.random((60, 70))
    v.flat[:7] = [0.0, 1.0, 0.5, np.nextafter(1.0, 0.0), 1e-12, np.nan, 0.999999]
    want = matplotlib.colormaps[cmap](v, bytes=True)[..., :3]
    assert np.array_equal(images.colorize(v, cmap), want)


def test_colormap_table_comes_from_the_disk_cache(tmp_path):
    """A second process finds the colour table on disk and does not import matplotlib."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    env = dict(os.environ, REFNLOS_SETUP_CACHE_DIR=str(tmp_path / "cache"),
               PYTHONPATH=str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    code = ("import sys, numpy as np; from refnlos.io.images import colorize; "
            "c = colorize(np.linspace(0, 1, 9)[None], 'inferno'); "
            "print(int(c.sum()), 'matplotlib' in sys.modules)")
    out = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, timeout=120).stdout.split() for _ in range(2)]
    assert out[0][1] == "True" and out[1] == [out[0][0], "False"], out


@pytest.mark.parametrize("shape", [(512, 910, 3), (1, 1, 3), (3, 2, 3), (7, 1, 3)])
def test_png_encoder_round_trips_through_an_independent_decoder(shape):
    """refnlos's NumPy + zlib PNG writer against PIL's decoder: the same pixels, bit for bit,
    for noise (every byte value, the Sub filter wrapping modulo 256) and a smooth picture."""
    import io as _io

    from PIL import Image

    from refnlos.io.images import png_bytes

    rng = np.random.default_rng(sum(shape))
    noise = rng.integers(0, 256, shape, dtype=np.uint8)
    y, x = np.mgrid[:shape[0], :shape[1]]
    smooth = np.stack([x % 256, (3 * y) % 256, (x + y) % 256], -1).astype(np.uint8)
    for img in (noise, smooth):
        back = np.asarray(Image.open(_io.BytesIO(png_bytes(img))).convert("RGB"))
        assert back.shape == img.shape and np.array_equal(back, img)
    with pytest.raises(ValueError, match="height, width, 3"):
        png_bytes(noise[..., :2])
