"""Sellmeier dispersion: a narrow beam through a BK7 prism leaves at the angle Snell's law gives
for n(λ) (traced independently in NumPy), at two wavelengths; white light spreads."""
import math

import numpy as np
import pytest

from refnlos.scene.geometry import flatten_scene
from refnlos.scene.model import (BK7_SELLMEIER_B, BK7_SELLMEIER_C, BeamEmitter, Dielectric,
                                 Prism, Scene, SceneBounds)
from refnlos.transport import render_fluence
from refnlos.transport.scene_data import TransportError, prepare

ORIGIN, ANGLE_DEG = (-0.9, -0.233), 20.0     # hits the left face at ~50° incidence
GLASS = Dielectric(1.5, BK7_SELLMEIER_B, BK7_SELLMEIER_C)
SC = Scene(name="prism", wall=None, objects=(Prism((0.0, 0.0), 0.4, GLASS),),
           emitters=(BeamEmitter(ORIGIN, ANGLE_DEG, 0.004),),
           bounds=SceneBounds(half_size=(1.0, 1.0)))
X_MEASURE = 0.9


def _snell_trace(n):
    """NumPy: the central ray refracted (no reflection) through the prism segments; returns y
    where it crosses x = X_MEASURE."""
    soup = flatten_scene(SC)
    a = math.radians(ANGLE_DEG)
    o, d = np.array(ORIGIN), np.array([math.cos(a), math.sin(a)])
    inside = False
    for _ in range(2):
        best = None
        for p0, p1 in zip(soup.p0, soup.p1):
            e = p1 - p0
            den = d[0] * e[1] - d[1] * e[0]
            if abs(den) < 1e-12:
                continue
            w = p0 - o
            t = (w[0] * e[1] - w[1] * e[0]) / den
            u = (w[0] * d[1] - w[1] * d[0]) / den
            if t > 1e-9 and 0 <= u <= 1 and (best is None or t < best[0]):
                best = (t, e)
        t, e = best
        o = o + t * d
        nrm = np.array([e[1], -e[0]]) / np.linalg.norm(e)
        if nrm @ d > 0:
            nrm = -nrm                      # facing the incoming ray
        eta = n if inside else 1.0 / n      # η = n_i / n_t
        ci = -(d @ nrm)
        s2 = eta ** 2 * (1 - ci ** 2)
        assert s2 < 1, "TIR in the reference path"
        d = eta * d + (eta * ci - math.sqrt(1 - s2)) * nrm
        d /= np.linalg.norm(d)
        inside = not inside
        o = o + 1e-9 * d
    return o[1] + (X_MEASURE - o[0]) * d[1] / d[0]


def _beam_centre(img, extent, y_guess, half=0.05):
    x0, x1, y0, y1 = extent
    H, W = img.shape
    col = int((X_MEASURE - x0) / (x1 - x0) * W)
    ys = y1 - (np.arange(H) + 0.5) * (y1 - y0) / H
    prof = img[:, col]
    win = np.abs(ys - y_guess) < half
    return float((prof[win] * ys[win]).sum() / prof[win].sum()), prof, ys


@pytest.mark.parametrize("lam_nm", [420.0, 700.0])
def test_prism_deviation_follows_snell(lam_nm):
    n = GLASS.ior_at(lam_nm * 1e-3)
    y_ref = _snell_trace(n)
    extent = (-1.0, 1.0, -1.0, 1.0)
    img = render_fluence(SC, resolution=(1000, 1000), extent=extent, samples=400_000, seed=1,
                         max_bounces=4, wavelength_nm=lam_nm)
    y, _, _ = _beam_centre(img, extent, y_ref)
    # Pixel 2 mm, beam 4 mm wide: the centroid is good to a fraction of a pixel.
    assert abs(y - y_ref) < 1.5e-3, (y, y_ref)
    # The two wavelengths exit > 1 cm apart at x = 0.9, so this distinguishes n(λ).
    other = _snell_trace(GLASS.ior_at((1120.0 - lam_nm) * 1e-3))
    assert abs(other - y_ref) > 0.01


def test_white_beam_spreads_over_the_visible_range():
    extent = (-1.0, 1.0, -1.0, 1.0)
    img = render_fluence(SC, resolution=(1000, 1000), extent=extent, samples=400_000, seed=2,
                         max_bounces=4)
    y_blue = _snell_trace(GLASS.ior_at(0.380))
    y_red = _snell_trace(GLASS.ior_at(0.780))
    _, prof, ys = _beam_centre(img, extent, 0.5 * (y_blue + y_red))
    lo, hi = sorted((y_blue, y_red))
    band = (ys > lo - 0.003) & (ys < hi + 0.003)
    near = np.abs(ys - 0.5 * (lo + hi)) < 0.1
    # Nearly all transmitted light at this column lies in the 380–780 nm band, and the band
    # is filled (not one line).
    assert prof[band].sum() > 0.97 * prof[near].sum()
    assert np.count_nonzero(prof[band] > 0.2 * prof[band].max()) > 0.5 * band.sum()


def test_bad_sellmeier_is_named():
    bad = Dielectric(1.5, (1.0, 0.0, 0.0), (0.3, 0.0, 0.0))   # pole at λ = 0.548 µm
    sc = SC.replace(objects=(Prism((0.0, 0.0), 0.4, bad),))
    with pytest.raises(TransportError, match="sellmeier"):
        prepare(sc, "single", need_nlos=False)
