"""Validation group ``resolution/``: measured PSF widths vs REFERENCE §9.

Captures are *rendered* by refnlos: a 2 mm diffuse patch parallel to the wall at depth z, 64
SPADs over the aperture [−w, w], 3 mm bins, bounce 3 with the ``deterministic`` estimator (the
engine's bounce-3 quadrature: noise-free, so the widths carry no Monte Carlo error). Sensor
jitter γ (FWHM, OPL metres) is applied with :func:`refnlos.noise.add_noise`. The image is
reconstructed around the patch and the FWHM measured along x (axial, depth) and y (lateral)
through the maximum (linear interpolation of the half-maximum crossings).

Laws (REFERENCE §9), with the constants the PSF's FWHM carries:

- axial, jitter (confocal, unfiltered backprojection): FWHM_z = γ/2 (c·γ/2, γ as OPL);
- lateral, jitter (confocal, unfiltered): O'Toole's Δx = √(w² + z²)·γ/(2w) is a *separation*
  criterion; the FWHM of unfiltered backprojection follows the same law with a constant ≈ 2;
- lateral, phasor wavelength λ (single laser spot, σ = λ): FWHM = 1.207·λz/A, A = 2w (the
  amplitude sinc of the aperture; the bare §9 law λz/A up to its FWHM constant 1.207).

Pass criterion (stated, not statistical): the *scaling* — within each sweep (γ, aperture w,
depth z, wavelength λ) the ratios measured / §9-law agree to 10 % (max |ratio/mean − 1| ≤ 0.1).
The ratios themselves (the constants) are reported honestly in the table.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from refnlos.imaging.metrics import fwhm
from refnlos.scene.model import CaptureSettings, Scene, Segment, SpadArray

from . import plots
from .report import CaseResult
from .suite import case

WALL_X = 1.2
SCALING_TOL = 0.10
PATCH_M = 0.002


def patch_capture(z, w, mode, gamma_m=None):
    from refnlos.noise import add_noise
    from refnlos.transport import render

    sc = Scene(name="resolution-patch",
               objects=(Segment((WALL_X - z, PATCH_M / 2), (WALL_X - z, -PATCH_M / 2)),),
               spads=SpadArray(count=64, start=(WALL_X, -w), end=(WALL_X, w)),
               capture=CaptureSettings(bounce_min=3, bounce_max=3, delta_t_m=0.003,
                                       n_bins=2200))
    cap = render(sc, samples=1, seed=0, estimator="deterministic", mode=mode)
    if gamma_m:
        cap = add_noise(cap, jitter_fwhm_m=gamma_m)
    return cap


def widths(cap, z, half, n=121, **kw):
    """(axial FWHM along x, lateral FWHM along y) of the reconstruction around the patch."""
    from refnlos.imaging import reconstruct

    p0 = (WALL_X - z, 0.0)
    rec = reconstruct(cap, resolution=(n, n), camera="confocal",
                      extent=(p0[0] - half, p0[0] + half, p0[1] - half, p0[1] + half), **kw)
    iy, ix = np.unravel_index(np.argmax(rec.image), rec.image.shape)
    step = 2 * half / n
    return fwhm(rec.image[iy, :], step), fwhm(rec.image[:, ix], step)


def _law_lateral_jitter(w, z, g):
    return math.sqrt(w * w + z * z) * g / (2 * w)


@case("resolution/psf")
def psf(full: bool, out: Path):
    rows, res = [], []

    def sweep(family, points, measure, law, constant_note):
        t0 = time.perf_counter()
        ratios = []
        for label, args in points:
            m = measure(*args)
            e = law(*args)
            ratios.append(m / e)
            rows.append((family, label, f"{m * 1e3:.2f}", f"{e * 1e3:.2f}", f"{m / e:.3f}"))
        r = np.array(ratios)
        dev = float(np.max(np.abs(r / r.mean() - 1))) if np.all(np.isfinite(r)) else float("nan")
        res.append(CaseResult(
            f"resolution/{family}", "REFERENCE §9 law (scaling)",
            "max |ratio / mean ratio − 1| over the sweep", dev, SCALING_TOL,
            seconds=time.perf_counter() - t0,
            notes=("measured/law ratios: " + ", ".join(f"{lab}: {x:.3f}" for (lab, _), x in
                                                       zip(points, r))
                   + f"; mean {r.mean():.3f} ({constant_note}).")))

    gammas = (0.03, 0.05, 0.08) if full else (0.03, 0.08)

    # axial vs jitter (confocal, unfiltered), z = 1, w = 0.5
    caps = {}

    def cap_for(z, w, mode, g):
        key = (z, w, mode, g)
        if key not in caps:
            caps[key] = patch_capture(z, w, mode, g)
        return caps[key]

    sweep("axial_jitter", [(f"γ={g * 100:g} cm", (g,)) for g in gammas],
          lambda g: widths(cap_for(1.0, 0.5, "confocal", g), 1.0, 0.15, filter="none")[0],
          lambda g: g / 2, "expected constant 1: FWHM_z = γ/2")
    sweep("lateral_jitter", [(f"γ={g * 100:g} cm", (g,)) for g in gammas],
          lambda g: widths(cap_for(1.0, 0.5, "confocal", g), 1.0, 0.25, filter="none")[1],
          lambda g: _law_lateral_jitter(0.5, 1.0, g),
          "O'Toole's law is a separation criterion; unfiltered BP FWHM constant ≈ 2")
    if full:
        sweep("lateral_aperture", [(f"w={w:g} m", (w,)) for w in (0.35, 0.5, 0.7)],
              lambda w: widths(cap_for(1.0, w, "confocal", 0.05), 1.0, 0.25,
                               filter="none")[1],
              lambda w: _law_lateral_jitter(w, 1.0, 0.05),
              "γ = 5 cm, z = 1 m; constant ≈ 2 as above")
        sweep("lateral_depth", [(f"z={z:g} m", (z,)) for z in (0.7, 1.0, 1.5)],
              lambda z: widths(cap_for(z, 0.5, "confocal", 0.05), z, 0.25, filter="none")[1],
              lambda z: _law_lateral_jitter(0.5, z, 0.05),
              "γ = 5 cm, w = 0.5 m; constant ≈ 2 as above")
        sweep("axial_depth", [(f"z={z:g} m", (z,)) for z in (0.7, 1.0, 1.5)],
              lambda z: widths(cap_for(z, 0.5, "confocal", 0.05), z, 0.15, filter="none")[0],
              lambda z: 0.05 / 2, "γ = 5 cm: axial FWHM independent of depth, constant 1")
    lams = (0.03, 0.05, 0.08) if full else (0.03, 0.08)
    z_l = 1.5
    sweep("lateral_wavelength", [(f"λ={lam * 100:g} cm", (lam,)) for lam in lams],
          lambda lam: widths(cap_for(z_l, 0.5, "single", None), z_l, 0.25, n=161,
                             filter="phasor", wavelength_m=lam, sigma_m=lam)[1],
          lambda lam: lam * z_l / 1.0,
          "law λz/A with A = 2w = 1 m, z = 1.5 m; expected FWHM constant 1.207 (sinc)")
    fig = plots.table(out, "resolution/psf", ["sweep", "parameter", "FWHM (mm)", "§9 law (mm)",
                                              "ratio"], rows,
                      title="PSF widths of rendered captures vs REFERENCE §9")
    res[0].figures = [fig]
    return res
