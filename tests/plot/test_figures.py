"""Figures a researcher can read (issue #34): the reconstruction figure's axes, colour bar,
diverging map for signed images, the set-up overlay at the right pixels, the hatched mirror
region, and H with metre / nanosecond axes. Expectations are computed here, independently of
the plotting code (voxel edges, wall line, SPAD cells, c = 299 792 458 m/s)."""
from __future__ import annotations

import numpy as np
import pytest
from matplotlib import colormaps, colors

from refnlos.capture import Capture
from refnlos.io.images import ImageData
from refnlos.plot.capture import (figure_layout, plot_H, plot_reconstruction,
                                  reconstruction_figure, value_norm)
from refnlos.plot.setup import (LASER_OVERLAY_COLOR, SPAD_OVERLAY_COLOR, WALL_OVERLAY_COLOR,
                                behind_wall_polygon, setup_of)
from refnlos.scene.model import RelayWall, Scene, Segment, SpadArray

EXTENT = (-1.78, 1.78, -1.0, 1.0)


def grid(nx=182, ny=102, extent=EXTENT):
    """refnlos's voxel centres: x0 + (i + 1/2)·(x1 − x0)/nx."""
    x0, x1, y0, y1 = extent
    return (x0 + (np.arange(nx) + 0.5) * (x1 - x0) / nx,
            y0 + (np.arange(ny) + 0.5) * (y1 - y0) / ny)


def image(values, filt="phasor", camera="confocal", phase=None, **params):
    x, y = grid(values.shape[1], values.shape[0])
    p = dict(gate_time_m=0.0)
    p.update(params)
    return ImageData(image=np.asarray(values, np.float32), phase=phase, x_m=x, y_m=y,
                     camera=camera, filter=filt, params=p)


def scene():
    return Scene(name="t", objects=(Segment((0.0, 0.2), (0.0, -0.2)),))


def rgb(h):
    return tuple(int(round(255 * c)) for c in colors.to_rgb(h))


def drawn(fig):
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


def has_colour(buf, px, py, colour, r=1):
    """Whether the display point (px, py) or a pixel within r of it has exactly ``colour``
    (Agg snaps straight lines and markers to pixel centres: up to half a pixel)."""
    row, col = int(buf.shape[0] - py), int(px)
    win = buf[row - r:row + r + 1, col - r:col + r + 1].reshape(-1, 3)
    return bool(np.any(np.all(win == np.array(colour), axis=1)))


def pixel(buf, ax, x, y):
    """The pixel (row, col) of the data point (x, y) in the drawn buffer (display y is up)."""
    px, py = ax.transData.transform((x, y))
    return buf[int(buf.shape[0] - py), int(px)]


# -- labels ------------------------------------------------------------------------------------
def test_reconstruction_figure_names_its_axes_quantity_and_unit():
    img = np.zeros((102, 182))
    img[50, 90] = 2.0
    fig = reconstruction_figure(image(img, wavelength_m=0.06, sigma_m=0.03), setup=scene())
    ax, cax = fig.axes[0], fig.axes[1]
    assert ax.get_xlabel() == "x (m)" and ax.get_ylabel() == "y (m)"
    assert cax.get_ylabel() == "|I| = |Σ_s H_f| (rad⁻¹ for 1 W of laser)"
    assert ax.get_title() == "confocal / phasor (λ = 6 cm, σ = 3 cm)"
    labels = ax.get_legend_handles_labels()[1]
    assert labels == ["behind the relay wall (mirror image)", "relay wall", "64 SPADs",
                      "laser spot"]
    # the limits are the voxel edges (the extent), and the image is shown in absolute units
    assert ax.get_xlim() == pytest.approx((-1.78, 1.78), abs=1e-12)
    assert ax.get_ylim() == pytest.approx((-1.0, 1.0), abs=1e-12)
    im = ax.get_images()[0]
    assert (im.norm.vmin, im.norm.vmax) == (0.0, 2.0) and im.cmap.name.startswith("hot")
    # the time-gated camera says its gate, in metres and ns (t_g / c)
    fig = reconstruction_figure(image(img, "none", "time-gated", gate_time_m=0.6))
    assert fig.axes[0].get_title() == "time-gated / none, gate t_g = 0.6 m (2.001 ns)"
    assert fig.axes[1].get_ylabel() == "I = |Σ_s H| (rad⁻¹ for 1 W of laser)"
    # LoG adds px⁻² (MATLAB's kernel is h·(x² + y² − 2σ²)/σ⁴ in pixels); an imported image's
    # own unit wins
    fig = reconstruction_figure(image(img - 0.5, "log"))
    assert fig.axes[1].get_ylabel() == "LoG of the backprojection (rad⁻¹ for 1 W of laser, px⁻²)"
    fig = reconstruction_figure(image(img, "laplacian", value_unit="Flatland raw"))
    assert fig.axes[1].get_ylabel() == "Laplacian of the backprojection (Flatland raw)"


def test_the_unit_of_an_imported_capture_reaches_the_colour_bar():
    """An image of a capture whose H is not refnlos's (metadata H_unit, e.g. Flatland's raw
    scale) names that unit; LoG still adds px⁻²."""
    sp = np.stack([np.full(4, 1.2), np.linspace(-0.3, 0.3, 4)], axis=1)
    cap = Capture(H=np.ones((4, 5)), mode="single", spad_points=sp,
                  spad_normals=np.tile([-1.0, 0.0], (4, 1)), laser_points=[[1.2, 0.0]],
                  laser_normals=[[-1.0, 0.0]], laser_origin=(0, -0.6), sensor_origin=(0, -0.6),
                  delta_t_m=0.003, metadata={"H_unit": "Flatland raw units"})
    img = np.zeros((102, 182))
    img[3, 3] = 1.0
    fig = reconstruction_figure(image(img, "none"), setup=cap)
    assert fig.axes[1].get_ylabel() == "I = |Σ_s H| (Flatland raw units)"
    fig = reconstruction_figure(image(img - 0.1, "log"), setup=cap)
    assert fig.axes[1].get_ylabel() == "LoG of the backprojection (Flatland raw units, px⁻²)"


def test_fixed_layout_keeps_the_image_aspect():
    """No layout engine: the axes box has the extent's aspect (3.56 : 2), the colour bar sits
    right of it, at the same height."""
    (w, h), ax, cb = figure_layout(EXTENT)
    assert (ax[2] * w) / (ax[3] * h) == pytest.approx(3.56 / 2.0, rel=1e-12)
    assert cb[0] > ax[0] + ax[2] and cb[1] == ax[1] and cb[3] == ax[3]
    fig = reconstruction_figure(image(np.ones((102, 182))))
    bb = fig.axes[0].get_window_extent()
    assert bb.width / bb.height == pytest.approx(3.56 / 2.0, rel=1e-6)


# -- signed images --------------------------------------------------------------------------------
@pytest.mark.parametrize("tone", ["linear", "sqrt", "log"])
def test_signed_images_get_a_diverging_map_centred_on_zero(tone):
    """Laplacian / LoG images are signed: the limits are ±max|I| (here min −1, max 3 → ±3),
    zero maps to 0.5 (the diverging map's centre) whatever the tone, and a voxel of value 0 is
    drawn in the colour of the map's centre."""
    img = np.zeros((102, 182))
    img[10, 10], img[60, 60] = -1.0, 3.0
    ax = reconstruction_figure(image(img, "laplacian"), tone=tone).axes[0]
    im = ax.get_images()[0]
    assert im.cmap.name.startswith("RdBu_r")
    assert (im.norm.vmin, im.norm.vmax) == (-3.0, 3.0)
    assert float(im.norm(0.0)) == pytest.approx(0.5, abs=1e-12)
    assert float(im.norm(3.0)) == pytest.approx(1.0) and float(im.norm(-3.0)) == pytest.approx(0.0)
    centre = colormaps["RdBu_r"](0.5)
    assert np.allclose(im.to_rgba(np.array([[0.0]]))[0, 0], centre)
    if tone == "linear":   # 1.5 sits three quarters up
        assert float(im.norm(1.5)) == pytest.approx(0.75)
    # a non-negative image keeps Flatland's "hot" from 0 to its maximum
    im2 = reconstruction_figure(image(np.abs(img), "none")).axes[0].get_images()[0]
    assert im2.cmap.name.startswith("hot") and (im2.norm.vmin, im2.norm.vmax) == (0.0, 3.0)


def test_real_part_of_a_phasor_image_is_signed():
    """part='real' shows Re(|I|·exp(iφ)): for |I| = 2 and φ = 2π/3, Re = −1."""
    mag = np.full((102, 182), 0.5)
    mag[40, 40] = 2.0
    ph = np.zeros_like(mag)
    ph[40, 40] = 2 * np.pi / 3
    ax = reconstruction_figure(image(mag, phase=ph), part="real").axes[0]
    im = ax.get_images()[0]
    arr = np.asarray(im.get_array())
    assert arr[40, 40] == pytest.approx(-1.0, abs=1e-6) and arr[0, 0] == pytest.approx(0.5)
    assert (im.norm.vmin, im.norm.vmax) == pytest.approx((-1.0, 1.0))
    assert float(im.norm(0.0)) == pytest.approx(0.5)
    assert ax.figure.axes[1].get_ylabel() == "Re I (rad⁻¹ for 1 W of laser)"


def test_value_norm_rules():
    n = value_norm(np.array([0.0, 4.0]), "log", log_decades=2)
    assert isinstance(n, colors.LogNorm) and (n.vmin, n.vmax) == pytest.approx((0.04, 4.0))
    n = value_norm(np.array([-2.0, 1.0]), "sqrt")
    assert float(n(0.0)) == pytest.approx(0.5) and float(n(2.0)) == pytest.approx(1.0)
    assert float(n(0.5)) == pytest.approx(0.5 + 0.5 * np.sqrt(0.5 / 2.0))
    assert value_norm(np.zeros(3)).vmax == 1.0   # an all-zero image has a usable scale


# -- the overlay at the right pixels -----------------------------------------------------------------
def test_overlay_lands_on_the_image_pixels_of_the_wall_spads_and_laser_spot():
    """The relay wall x = 1.2 is drawn over the voxel column that holds x = 1.2; the SPADs
    (64 cell centres of y ∈ [−0.5, 0.5]) and the laser spot (where the ray (0, −0.6) →
    (1.1988720173535785, 0) meets x = 1.2) are drawn at their data positions, read through
    the axes' data → pixel transform and checked against that transform rebuilt from the
    axes' pixel box and limits."""
    nx, ny = 182, 102
    x, y = grid(nx, ny)
    col = int(np.argmin(np.abs(x - 1.2)))
    dx = 3.56 / nx
    assert abs(x[col] - 1.2) <= dx / 2          # the voxel that holds the wall line
    img = np.zeros((ny, nx))
    img[:, col] = 1.0
    plain = reconstruction_figure(image(img, "none"))            # no overlay
    over = reconstruction_figure(image(img, "none"), setup=scene())
    a, b = drawn(plain), drawn(over)
    ax = over.axes[0]
    bb = ax.get_window_extent()
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()

    def expect(px, py):   # data → display pixels from the axes box and limits
        return (bb.x0 + (px - x0) / (x1 - x0) * bb.width,
                bb.y0 + (py - y0) / (y1 - y0) * bb.height)

    # the bright (white: hot(1)) voxel column of the plain figure, on the row of y = 0.8
    row = int(a.shape[0] - expect(0.0, 0.8)[1])
    inside = slice(int(np.ceil(bb.x0)) + 1, int(bb.x1) - 1)   # the axes, not the page
    bright = np.nonzero(np.all(a[row, inside] >= 250, axis=1))[0] + inside.start
    assert len(bright) and np.ptp(bright) < 6   # one voxel column, a few pixels wide
    wall_px = expect(1.2, 0.8)
    assert np.allclose(ax.transData.transform((1.2, 0.8)), wall_px, atol=1e-6)
    assert bright.min() - 1 <= int(wall_px[0]) <= bright.max() + 1
    assert has_colour(b, *wall_px, rgb(WALL_OVERLAY_COLOR))   # away from the SPADs
    assert not has_colour(a, *wall_px, rgb(WALL_OVERLAY_COLOR), r=3)
    # the voxel column's edges in pixels: the image is where the extent says
    left, _ = expect(x[col] - dx / 2, 0.8)
    right, _ = expect(x[col] + dx / 2, 0.8)
    assert abs(bright.min() - left) <= 1.0 and abs(bright.max() + 1 - right) <= 1.0
    # SPADs: cell centres −0.5 + (i + 1/2)/64
    for i in (0, 20, 45, 63):
        ys = -0.5 + (i + 0.5) / 64
        px, py = expect(1.2, ys)
        assert np.allclose(ax.transData.transform((1.2, ys)), (px, py), atol=1e-6)
        assert has_colour(b, px, py, rgb(SPAD_OVERLAY_COLOR)), i
    # the laser spot: y = −0.6 + 1.2 · 0.6 / 1.1988720173535785
    ly = -0.6 + 1.2 * 0.6 / 1.1988720173535785
    st = setup_of(scene())
    assert st.laser_spots[0] == pytest.approx((1.2, ly), abs=1e-12)
    px, py = expect(1.2, ly)
    assert has_colour(b, px, py, rgb(LASER_OVERLAY_COLOR))
    # in front of the wall nothing changes; behind it the mirror region is shaded
    assert tuple(pixel(a, ax, 0.0, 0.9)) == tuple(pixel(b, ax, 0.0, 0.9))
    zero = tuple(int(v) for v in colormaps["hot"](0.0, bytes=True)[:3])   # hot(0)
    assert tuple(pixel(a, ax, 1.5, 0.9)) == zero
    shaded = pixel(b, ax, 1.5, 0.9).astype(int)
    assert np.all(shaded > np.array(zero) + 20)   # lighter: grey shade / hatch over black


def test_mirror_region_is_the_half_plane_behind_the_wall():
    """Behind the default wall (normal (−1, 0)) the region is x ∈ [1.2, 1.78]; behind a wall
    through (1.0, −1)–(1.4, 1) it is the part of the box right of that line (area by the
    shoelace formula against the integral of the box right of x = 1.0 + 0.2 (y + 1))."""
    st = setup_of(scene())
    poly = behind_wall_polygon(st, EXTENT)
    assert sorted(map(tuple, np.round(poly, 12))) == [(1.2, -1.0), (1.2, 1.0), (1.78, -1.0),
                                                     (1.78, 1.0)]
    tilted = Scene(name="t", wall=RelayWall((1.0, -1.0), (1.4, 1.0)),
                   spads=SpadArray(count=8, start=(1.1, -0.5), end=(1.3, 0.5)))
    poly = behind_wall_polygon(setup_of(tilted), EXTENT)
    xs, ys = poly[:, 0], poly[:, 1]
    area = 0.5 * abs(np.dot(xs, np.roll(ys, 1)) - np.dot(ys, np.roll(xs, 1)))
    # ∫_{-1}^{1} (1.78 − (1.0 + 0.2 (y + 1))) dy = 2·0.78 − 0.2·2 = 1.16
    assert area == pytest.approx(1.16, rel=1e-12)
    n = np.asarray(setup_of(tilted).normal)
    assert np.all((poly - np.array([1.0, -1.0])) @ n <= 1e-12)
    # nothing behind a wall outside the picture
    assert len(behind_wall_polygon(st, (-1.0, 1.0, -1.0, 1.0))) == 0


def test_capture_without_a_scene_gives_the_spad_span():
    """From a capture alone the wall's ends are unknown: the SPAD span (half a spacing past
    the first and last SPAD) is drawn, labelled as such."""
    sp = np.stack([np.full(8, 1.2), np.linspace(-0.35, 0.35, 8)], axis=1)
    cap = Capture(H=np.ones((8, 10)), mode="confocal", spad_points=sp,
                  spad_normals=np.tile([-1.0, 0.0], (8, 1)), laser_points=sp,
                  laser_normals=np.tile([-1.0, 0.0], (8, 1)), laser_origin=(0, -0.6),
                  sensor_origin=(0, -0.6), delta_t_m=0.01)
    st = setup_of(cap)
    assert not st.wall_known and st.normal == pytest.approx((-1.0, 0.0))
    ends = sorted([st.wall_p0[1], st.wall_p1[1]])
    assert ends == pytest.approx([-0.4, 0.4], abs=1e-12)   # 0.35 + 0.1 / 2
    ax = plot_reconstruction(image(np.ones((102, 182)), "none"), setup=cap)
    assert "relay wall (SPAD span)" in ax.get_legend_handles_labels()[1]
    assert "laser spots = SPADs (confocal)" in ax.get_legend_handles_labels()[1]


# -- H ---------------------------------------------------------------------------------------------------
def test_H_has_spad_metres_and_time_in_metres_and_ns():
    S, T = 16, 200
    sp = np.stack([np.full(S, 1.2), -0.5 + (np.arange(S) + 0.5) / S], axis=1)
    H = np.random.default_rng(3).random((S, T))
    cap = Capture(H=H, mode="single", spad_points=sp, spad_normals=np.tile([-1.0, 0], (S, 1)),
                  laser_points=[[1.2, 0.0]], laser_normals=[[-1.0, 0.0]],
                  laser_origin=(0, -0.6), sensor_origin=(0, -0.6), delta_t_m=0.003,
                  t_start_m=1.5)
    ax = plot_H(cap)
    im = ax.get_images()[0]
    assert im.get_extent() == pytest.approx([1.5, 1.5 + T * 0.003, -0.5, 0.5], abs=1e-12)
    assert ax.get_xlabel() == "time: optical path length (m)"
    assert ax.get_ylabel() == "SPAD position y (m)"
    sec = ax.child_axes[0]
    assert sec.get_xlabel() == "time (ns)"
    # the top axis is the bottom one divided by c (1.5 m = 5.0035 ns)
    ax.figure.canvas.draw()
    lo, hi = ax.get_xlim()
    assert (lo, hi) == pytest.approx((1.5, 2.1))
    assert sec.get_xlim() == pytest.approx((1.5 / 0.299792458, 2.1 / 0.299792458), rel=1e-12)
    assert ax.figure.axes[-1].get_ylabel() == "H (rad⁻¹ for 1 W of laser)"
    # SPADs listed from the top (Flatland's order) are drawn by position, not by index
    flipped = cap.replace(H=H[::-1], spad_points=sp[::-1])
    im2 = plot_H(flipped).get_images()[0]
    assert np.array_equal(np.asarray(im2.get_array()), np.asarray(im.get_array()))
    # an imported capture's own unit
    cap.metadata["H_unit"] = "Flatland raw"
    assert plot_H(cap).figure.axes[-1].get_ylabel() == "H (Flatland raw)"
