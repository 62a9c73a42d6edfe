"""``refnlos live --overlay CONFIG`` draws the scene's geometry over every refreshed PNG, as
``refnlos reconstruct --overlay`` (``save_image(..., overlay=scene)``) draws it. Run time: ~5 s."""
from __future__ import annotations

import numpy as np
from PIL import Image

import refnlos
from refnlos.cli import main
from refnlos.imaging import progressive, voxel_grid
from refnlos.io.images import render_rgb

ARGS = ["--samples", "20000", "--batch-size", "10000", "--seed", "3", "--grid", "91x51",
        "--no-progress"]
CYAN = (0, 255, 255)


def _png(path):
    return np.asarray(Image.open(path).convert("RGB"))


def test_live_draws_the_overlay(tmp_path, capsys):
    plain, over = tmp_path / "plain.png", tmp_path / "over.png"
    assert main(["live", "Line", "-o", str(plain), *ARGS]) == 0
    assert main(["live", "Line", "-o", str(over), "--overlay", "Line", *ARGS]) == 0
    a, b = _png(plain), _png(over)
    assert a.shape == b.shape == (51, 91, 3)
    cyan = np.all(b == CYAN, axis=-1)
    assert cyan.any() and not np.all(a == CYAN, axis=-1).any()
    # Outside the drawn segments the two pictures are the same reconstruction (same seed).
    assert np.array_equal(a[~cyan], b[~cyan])
    # The relay wall x = 1.2 m, y in [-1, 1] is the column nearest 1.2 m of the default extent
    # (-1.78, 1.78) x (-1, 1): every row of it is cyan. The hidden segment x = 0,
    # y in [-0.2, 0.2] is cyan at the centre column, and nowhere far from it along x.
    x_m, y_m = voxel_grid((91, 51), (-1.78, 1.78, -1.0, 1.0))   # voxel centres (metres)
    col = int(np.argmin(np.abs(x_m - 1.2)))
    assert cyan[:, col].all()
    centre = int(np.argmin(np.abs(x_m)))
    rows = np.flatnonzero(cyan[::-1, centre])                  # PNG rows are y-down
    assert rows.size and np.all(np.abs(y_m[rows]) <= 0.2 + 2 / 51)
    # Exactly the documented overlay picture of the final running estimate.
    scene = refnlos.load_scene("Line")
    kw = refnlos.reconstruction_kwargs(scene.reconstruction)
    kw.update(resolution=(91, 51))
    recs = list(progressive(refnlos.render_progressive(scene, samples=20000, seed=3,
                                                       batch_size=10000), **kw))
    assert np.array_equal(b, render_rgb(recs[-1], overlay=scene))


def test_live_bad_overlay_fails_before_rendering(tmp_path, capsys):
    rc = main(["live", "Line", "-o", str(tmp_path / "x.png"), "--overlay", "No such scene",
               *ARGS])
    assert rc == 2 and not (tmp_path / "x.png").exists()
    assert "No such scene" in capsys.readouterr().err
