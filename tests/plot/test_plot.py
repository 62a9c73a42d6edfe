"""Headless figures: scenes with every shape type, H pictures, reconstructions."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import matplotlib.colors as mcolors
import numpy as np
import pytest
from PIL import Image

from refnlos.capture import Capture
from refnlos.plot.capture import (plot_H, plot_reconstruction, save_H_png,
                                  save_reconstruction_png)
from refnlos.plot.scene import MATERIAL_COLORS, plot_scene, save_scene_png
from refnlos.scene.model import (AreaEmitter, BeamEmitter, Box, Circle, ConeEmitter, Dielectric,
                                 Diffuse, LaserEmitter, Lens, Mirror, PointEmitter, Polygon,
                                 Polyline, Prism, RoughDielectric, RoughMirror, Scene, Segment,
                                 SHAPE_TYPES)

ROOT = Path(__file__).parents[2]


def every_shape_scene(**kw) -> Scene:
    objs = (
        Segment((0, 0.2), (0, -0.2)),
        Polyline(((0.3, 0.3), (0.4, 0.5), (0.5, 0.3)), Mirror()),
        Polygon(((-0.3, -0.25), (-0.25, -0.5), (-0.325, -0.75)), RoughMirror()),
        Box(0.125, 0.25, 0.1, 0.4, Diffuse(0.8), rotation_deg=10),
        Circle((-0.95, 0.25), 0.4),
        Lens("biconvex", (-0.5, -0.3), 0.3, 0.1, 0.5, 0.5, Dielectric(1.5)),
        Prism((0.6, -0.6), 0.2, RoughDielectric()),
    )
    assert {type(o) for o in objs} == set(SHAPE_TYPES.values())
    return Scene(name="every shape", objects=objs, **kw)


def rgb_set(path):
    pic = np.asarray(Image.open(path).convert("RGB")).reshape(-1, 3)
    return pic, {tuple(c) for c in np.unique(pic, axis=0)}


def hex_rgb(h):
    return tuple(int(round(255 * c)) for c in mcolors.to_rgb(h))


def test_scene_png_has_every_material_colour(tmp_path):
    p = tmp_path / "scene.png"
    save_scene_png(every_shape_scene(), p, dpi=100)
    im = Image.open(p)
    assert im.format == "PNG" and im.size == (820, 420)  # figsize (8.2, 4.2) at 100 dpi
    pic, colours = rgb_set(p)
    for kind, c in MATERIAL_COLORS.items():
        assert hex_rgb(c) in colours, kind  # every material kind is drawn in its colour
    assert hex_rgb("#8c564b") in colours  # relay wall
    assert np.mean(np.all(pic == 255, axis=1)) < 0.97  # not a blank page


def test_scene_with_emitters_and_no_wall(tmp_path):
    sc = every_shape_scene(wall=None, emitters=(
        PointEmitter((-1.5, 0.8)), ConeEmitter((-1.5, -0.8), 45.0), BeamEmitter((-1.5, 0.0)),
        LaserEmitter((-1.5, 0.4), -10.0), AreaEmitter((-1.7, -0.5), (-1.7, 0.5))))
    ax = plot_scene(sc)
    labels = ax.get_legend_handles_labels()[1]
    assert "emitter" in labels and not any("relay wall" in s for s in labels)
    assert "laser device" not in labels  # devices belong to the wall setup
    p = tmp_path / "e.png"
    save_scene_png(sc, p)
    _, colours = rgb_set(p)
    assert hex_rgb("#bcbd22") in colours


def test_scene_confocal_draws_scan(tmp_path):
    ax = plot_scene(every_shape_scene().with_capture(mode="confocal"))
    labels = ax.get_legend_handles_labels()[1]
    assert "laser scan (confocal)" in labels and "64 SPADs" in labels
    x0, x1 = ax.get_xlim()
    assert x0 < -1.79 and x1 > 1.79 and ax.get_aspect() == 1.0


def make_capture(mode="single", S=8, T=60):
    rng = np.random.default_rng(1)
    sp = np.stack([np.full(S, 1.2), np.linspace(-0.5, 0.5, S)], axis=1)
    lp = sp if mode == "confocal" else np.array([[1.2, 0.0]])
    shape = (S, T)
    if mode == "exhaustive":
        lp = sp[:3]
        shape = (3, S, T)
    return Capture(H=rng.random(shape), mode=mode, spad_points=sp,
                   spad_normals=np.tile([-1.0, 0], (S, 1)), laser_points=lp,
                   laser_normals=np.tile([-1.0, 0], (len(lp), 1)), laser_origin=(0, -0.6),
                   sensor_origin=(0, -0.6), delta_t_m=0.01, t_start_m=0.4)


def test_plot_H_axes_are_spads_and_metres(tmp_path):
    """H against the SPAD position (m; 8 SPADs from y = -0.5 to 0.5, cells 1/7 m tall, so the
    picture spans -0.5 - 1/14 .. 0.5 + 1/14) and time (OPL m from t_start 0.4 to 0.4 + 60 ×
    0.01), in absolute values (no normalisation)."""
    cap = make_capture()
    ax = plot_H(cap)
    im = ax.get_images()[0]
    assert im.get_array().shape == (8, 60)
    h = 0.5 / 7
    assert np.allclose(im.get_extent(), [0.4, 1.0, -0.5 - h, 0.5 + h], rtol=0, atol=1e-12)
    assert np.array_equal(np.asarray(im.get_array()), cap.H.astype(np.float64))
    assert ax.get_ylabel() == "SPAD position y (m)"
    ex = make_capture("exhaustive")
    ax = plot_H(ex, laser_index=2)
    assert np.allclose(ax.get_images()[0].get_array(), ex.H[2])
    with pytest.raises(ValueError, match="laser_index"):
        plot_H(ex, laser_index=3)
    save_H_png(cap, tmp_path / "h.png", tone="log")
    assert Image.open(tmp_path / "h.png").size[0] > 100


def test_plot_reconstruction_extent_and_overlay(tmp_path):
    from types import SimpleNamespace

    x = np.linspace(-1.0, 1.0, 41)
    y = np.linspace(-0.5, 0.5, 21)
    img = np.zeros((21, 41))
    img[15, 30] = 3.0
    rec = SimpleNamespace(image=img, phase=None, x_m=x, y_m=y, camera="confocal",
                          filter="none", params={})
    sc = every_shape_scene()
    ax = plot_reconstruction(rec, overlay_scene=sc)
    im = ax.get_images()[0]
    assert np.allclose(im.get_extent(), [-1.025, 1.025, -0.525, 0.525])
    assert im.get_array()[15, 30] == 3.0 and im.origin == "lower"
    assert len(ax.collections) == 1  # the overlay's hidden geometry
    assert ax.get_title() == "confocal / none"
    save_reconstruction_png(rec, tmp_path / "r.png", overlay_scene=sc)
    pic, _ = rgb_set(tmp_path / "r.png")
    near_cyan = (pic[:, 0] < 40) & (pic[:, 1] > 215) & (pic[:, 2] > 215)
    assert near_cyan.sum() > 200  # the overlaid outlines


def test_no_pyplot_and_no_gui_backend():
    code = ("import sys; import refnlos.plot.scene, refnlos.plot.capture, refnlos.io.images;"
            "from refnlos.plot.scene import plot_scene; from refnlos.scene.model import Scene;"
            "plot_scene(Scene()); print('matplotlib.pyplot' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"
