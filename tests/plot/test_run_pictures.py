"""The pictures `refnlos run` / `reconstruct` write: image.png is the figure (axes, colour bar,
set-up), image_raw.png is the old bare picture bit for bit, --raw writes only the bare one, and
the figure a forked picture worker draws equals the one drawn in-process."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from matplotlib import colormaps
from PIL import Image

from _cli_helpers import cli, scene_and_capture, tiny_scene
from refnlos import api
from refnlos.io.hdf5 import read_capture
from refnlos.io.images import load_image, save_image
from refnlos.plot.capture import figure_layout
from refnlos.plot.outputs import FIGURE_DPI, save_reconstruction_figure
from refnlos.plot.setup import setup_of

ROOT = Path(__file__).resolve().parents[2]
GRID = ["--grid", "24x16", "--extent", "-0.6", "0.6", "-0.5", "0.5"]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    return scene_and_capture(tmp_path_factory.mktemp("pics"), tiny_scene())


def bare_rgb(img: np.ndarray, y_m: np.ndarray, tone: str = "linear") -> np.ndarray:
    """The old raw picture computed here: I / max I (clipped to [0, 1]; √ for tone sqrt),
    entry ⌊v·256⌋ of matplotlib's 256-entry "hot" table, top row = largest y."""
    v = np.clip(np.asarray(img, np.float64) / float(np.max(img)), 0.0, 1.0)
    if tone == "sqrt":
        v = np.sqrt(v)
    lut = colormaps["hot"](np.arange(256), bytes=True)[:, :3]
    rgb = lut[np.clip((v * 256).astype(int), 0, 255)]
    return rgb[::-1] if y_m[-1] > y_m[0] else rgb


def test_run_writes_the_figure_and_the_raw_picture(capsys, files, tmp_path):
    d, scene_path, _ = files
    out = tmp_path / "out"
    rc, stdout, err = cli(capsys, "run", scene_path, "-o", out, "--samples", "5000",
                          "--no-progress", "--tone", "sqrt", *GRID)
    assert rc == 0, err
    for name in ("capture.h5", "image.npz", "image.png", "image_raw.png", "scene.png"):
        assert (out / name).exists() and stdout.count(f"wrote {out / name}") == 1, name
    rec = load_image(out / "image.npz")
    # image_raw.png: the bytes the old `run` wrote as image.png (save_image of the image) ...
    old = tmp_path / "old.png"
    save_image(old, rec, tone="sqrt")
    assert (out / "image_raw.png").read_bytes() == old.read_bytes()
    # ... whose pixels are the bare picture computed here, one per voxel
    raw = np.asarray(Image.open(out / "image_raw.png").convert("RGB"))
    assert raw.shape == (16, 24, 3)
    assert np.array_equal(raw, bare_rgb(rec.image, rec.y_m, "sqrt"))
    # image.png: the figure (fixed layout at FIGURE_DPI), not the bare picture
    (w, h), _, _ = figure_layout((-0.6, 0.6, -0.5, 0.5))
    fig = Image.open(out / "image.png")
    assert fig.size == (round(w * FIGURE_DPI), round(h * FIGURE_DPI))


def test_run_raw_writes_only_the_bare_picture(capsys, files, tmp_path):
    d, scene_path, _ = files
    out = tmp_path / "out"
    overlay = d / "tiny.toml"
    rc, stdout, err = cli(capsys, "run", scene_path, "-o", out, "--samples", "5000",
                          "--no-progress", "--raw", "--overlay", overlay, *GRID)
    assert rc == 0, err
    assert not (out / "image_raw.png").exists()
    rec = load_image(out / "image.npz")
    old = tmp_path / "old.png"
    save_image(old, rec, overlay=api.load_scene(overlay))
    assert (out / "image.png").read_bytes() == old.read_bytes()


def test_reconstruct_png_is_a_figure_unless_raw(capsys, files, tmp_path):
    d, _, cap_path = files
    a, b = tmp_path / "fig.png", tmp_path / "bare.png"
    rc, _, err = cli(capsys, "reconstruct", cap_path, "-o", a, *GRID, "--filter", "laplacian")
    assert rc == 0, err
    rc, _, err = cli(capsys, "reconstruct", cap_path, "-o", b, *GRID, "--filter", "laplacian",
                     "--raw")
    assert rc == 0, err
    assert Image.open(b).size == (24, 16)
    (w, h), _, _ = figure_layout((-0.6, 0.6, -0.5, 0.5))
    assert Image.open(a).size == (round(w * FIGURE_DPI), round(h * FIGURE_DPI))


def test_worker_process_draws_the_same_figure(files, tmp_path):
    """`refnlos run` as a process draws image.png in its forked picture worker: pixel for
    pixel the figure drawn in this process from the files it wrote; every file announced
    once; nothing left behind."""
    d, scene_path, _ = files
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, "-m", "refnlos", "run", str(scene_path), "-o", str(out),
                        "--samples", "3000", "--no-progress", *GRID],
                       capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
    assert p.returncode == 0, p.stderr
    for name in ("image.png", "image_raw.png", "scene.png", "image.npz"):
        assert p.stdout.count(f"{name}\n") == 1, p.stdout
    here = tmp_path / "here.png"
    scene = api.load_scene(scene_path)
    save_reconstruction_figure(here, load_image(out / "image.npz"),
                               setup=setup_of(read_capture(out / "capture.h5"), scene))
    a = np.asarray(Image.open(out / "image.png").convert("RGB"))
    b = np.asarray(Image.open(here).convert("RGB"))
    assert a.shape == b.shape and np.array_equal(a, b)
    assert not list(out.glob("*.tmp*")), list(out.iterdir())
