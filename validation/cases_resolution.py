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

Case ``resolution/separation`` (O'Toole's law as the separation criterion it is): two 2 mm
patches at (z, ±d/2), 256 SPADs, jitter γ; the Sparrow separation (smallest d at which the
midpoint of the lateral profile through the image maximum turns from a maximum into a minimum:
the quadratic coefficient of a parabola through the 5 samples nearest y = 0 changes sign; d
scanned in steps of 0.1·Δx_law, linearly interpolated) divided by Δx = √(w² + z²)·γ/(2w), for
unfiltered backprojection, the LCT (Wiener snr = 0.8, the value of O'Toole's reference code with
the same unit-L2 PSF normalisation; the full run repeats it at snr 0.25 and 2.5) and f-k
migration (Lindell's √H·τ amplitude; the full run adds f-k on H). Pass: |Sparrow/law − 1| ≤ 0.25
at every setting of the γ (3, 5, 8 cm), w (0.35, 0.5, 0.7 m) and z (0.7, 1, 1.5 m) sweeps (quick
run: γ = 8 cm, w = 0.7 m, z = 0.7 m). The single-patch FWHM and the Rayleigh separation (26.5 %
dip) are reported beside it: neither follows the law with constant 1 (LCT FWHM ≈ 1.3-1.5×,
Rayleigh ≈ 1.5-1.9×; BP FWHM ≈ 2.2-2.4×), so the law is a Sparrow-type two-point limit.

Pass criteria of ``resolution/psf`` (stated, not statistical), two per sweep:

- *scaling* (``resolution/<sweep>``): within each sweep (γ, aperture w, depth z, wavelength λ)
  the ratios measured / §9-law agree to 10 % (max |ratio/mean − 1| ≤ 0.1);
- *absolute constant* (``resolution/<sweep>/constant``): every ratio measured / law against the
  constant the geometry predicts, max |ratio / predicted − 1| ≤ CONSTANT_TOL = 3 %.
  Jitter sweeps (:func:`predicted_jitter_constant`): unfiltered confocal backprojection sums, per
  SPAD s, the patch's pulse (a Gaussian of σ = γ/2.355 in OPL) mapped to the image axis: the
  round-trip time 2 r_s changes by 2 cos θ_s per metre of depth and 2 sin θ_s per metre laterally,
  so the PSF along that axis is Σ_s w_s exp(−(a_s u)² / 2σ²) with a_s = 2 cos θ_s (axial) or
  2 |sin θ_s| (lateral), weighted by the flatland geometry of both legs, w_s = cos⁴θ_s / r_s²
  (the patch faces the wall: cos θ_s at both ends of both legs, 1/r per leg in 2D); its FWHM
  divided by the law is the predicted constant (axial ≈ 1.02–1.06, lateral ≈ 2.1–2.4: the law
  is a separation criterion, the unfiltered FWHM is about twice it). Wavelength sweep: the
  single-spot phasor PSF is the amplitude sinc of the aperture in sin θ, first zero at
  λ·√(w² + z²)/A (the small-angle λz/A times √(w² + z²)/z), FWHM 1.207 × that. The 3 % covers
  what the predictions neglect: the 3 mm bin box (≤ 0.7 % of the width at γ = 3 cm in
  quadrature), the linear interpolation of the half-maximum crossings on the 2.5–4 mm voxel
  grid, and the SPAD density, uniform in y rather than in sin θ (wavelength sweep).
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
#: |measured / predicted constant − 1| allowed for the absolute PSF constants (module docs)
CONSTANT_TOL = 0.03
SINC_FWHM = 1.2067          # FWHM / first-zero distance of |sin x / x|
#: |measured / law − 1| allowed where a measure *is* the §9 quantity (issue #3: 25 %).
RAYLEIGH_TOL = 0.25
PATCH_M = 0.002


def patch_capture(z, w, mode, gamma_m=None, *, ys=(0.0,), n_spads=64):
    """Rendered bounce-3 capture of 2 mm patches at depth z (wall at x = 1.2), centred at the
    lateral positions ``ys``, with ``n_spads`` SPADs over [−w, w] and jitter FWHM ``gamma_m``."""
    from refnlos.noise import add_noise
    from refnlos.transport import render

    sc = Scene(name="resolution-patch",
               objects=tuple(Segment((WALL_X - z, y + PATCH_M / 2), (WALL_X - z, y - PATCH_M / 2))
                             for y in ys),
               spads=SpadArray(count=n_spads, start=(WALL_X, -w), end=(WALL_X, w)),
               capture=CaptureSettings(bounce_min=3, bounce_max=3, delta_t_m=0.003,
                                       n_bins=2200))
    cap = render(sc, samples=1, seed=0, estimator="deterministic", mode=mode)
    if gamma_m:
        cap = add_noise(cap, jitter_fwhm_m=gamma_m)
    return cap


def _patch_image(cap, z, half, n, **kw):
    """(image, iy, ix, voxel size): confocal-camera reconstruction on an n × n grid of
    half-width ``half`` around the patch at depth z, and the index of its maximum."""
    from refnlos.imaging import reconstruct

    p0 = (WALL_X - z, 0.0)
    rec = reconstruct(cap, resolution=(n, n), camera="confocal",
                      extent=(p0[0] - half, p0[0] + half, p0[1] - half, p0[1] + half), **kw)
    iy, ix = np.unravel_index(np.argmax(rec.image), rec.image.shape)
    return rec.image, iy, ix, 2 * half / n


def widths(cap, z, half, n=121, **kw):
    """(axial FWHM along x, lateral FWHM along y) of the reconstruction around the patch."""
    im, iy, ix, step = _patch_image(cap, z, half, n, **kw)
    return fwhm(im[iy, :], step), fwhm(im[:, ix], step)


def first_minimum_distance(profile, step_m):
    """Half the distance between the first local minima on either side of the profile's peak
    (parabolic refinement): the Rayleigh distance of an oscillating PSF (for the amplitude sinc
    of a 1D aperture of length A, exactly λz/A). NaN when a side has no minimum."""
    p = np.asarray(profile, float)
    i0 = int(np.argmax(p))

    def side(step):
        i = i0
        while 0 < i + step < len(p) - 1:
            if p[i + step] > p[i]:
                a, b, c = p[i - 1], p[i], p[i + 1]
                den = a - 2 * b + c
                return (i + (0.5 * (a - c) / den if den > 0 else 0.0)) * step_m
            i += step
        return float("nan")

    return 0.5 * (side(1) - side(-1))


def lateral_rayleigh(cap, z, half, n, **kw):
    """Rayleigh distance (first minimum) of the lateral profile through the image maximum."""
    im, _, ix, step = _patch_image(cap, z, half, n, **kw)
    return first_minimum_distance(im[:, ix], step)


def _law_lateral_jitter(w, z, g):
    return math.sqrt(w * w + z * z) * g / (2 * w)


def predicted_jitter_constant(axis: str, z: float, w: float, gamma_m: float,
                              n_spads: int = 64) -> float:
    """FWHM of Σ_s w_s exp(−(a_s u)² / 2σ²) (module docs) divided by the §9 law: γ/2 (axial) or
    √(w² + z²)·γ/(2w) (lateral). σ = γ / 2.355 (FWHM γ of the jitter in OPL), SPADs uniform
    over [−w, w] at the wall, w_s = cos⁴θ_s / r_s², a_s = 2 cos θ_s or 2 |sin θ_s|."""
    ys = np.linspace(-w, w, n_spads)
    r = np.hypot(ys, z)
    cos, sin = z / r, np.abs(ys) / r
    wt = cos ** 4 / r ** 2
    a = 2 * cos if axis == "axial" else 2 * sin
    sig = gamma_m / (2 * math.sqrt(2 * math.log(2)))
    a_min = max(float(a[a > 0].min()) if np.any(a > 0) else 1.0, 1e-3)
    u = np.linspace(0.0, 8 * sig / a_min, 200_001)
    prof = (wt[:, None] * np.exp(-(a[:, None] * u[None, :]) ** 2 / (2 * sig * sig))).sum(0)
    i = int(np.argmax(prof <= 0.5 * prof[0]))
    f = prof[i - 1] - prof[i]
    u_half = u[i - 1] + (u[i] - u[i - 1]) * (prof[i - 1] - 0.5 * prof[0]) / f
    law = gamma_m / 2 if axis == "axial" else _law_lateral_jitter(w, z, gamma_m)
    return 2 * u_half / law


def predicted_wavelength_constant(z: float, w: float) -> float:
    """Single-spot phasor PSF FWHM / (λz/A): the sinc's 1.207 times √(w² + z²)/z."""
    return SINC_FWHM * math.sqrt(w * w + z * z) / z


@case("resolution/psf")
def psf(full: bool, out: Path):
    rows, res = [], []

    def sweep(family, points, measure, law, constant_note, predicted):
        t0 = time.perf_counter()
        ratios, pred = [], []
        for label, args in points:
            m = measure(*args)
            e = law(*args)
            ratios.append(m / e)
            pred.append(predicted(*args))
            rows.append((family, label, f"{m * 1e3:.2f}", f"{e * 1e3:.2f}", f"{m / e:.3f}"))
        r, pr = np.array(ratios), np.array(pred)
        dev = float(np.max(np.abs(r / r.mean() - 1))) if np.all(np.isfinite(r)) else float("nan")
        dev_c = float(np.max(np.abs(r / pr - 1))) if np.all(np.isfinite(r)) else float("nan")
        dt = time.perf_counter() - t0
        listing = ", ".join(f"{lab}: {x:.3f}" for (lab, _), x in zip(points, r))
        res.append(CaseResult(
            f"resolution/{family}", "REFERENCE §9 law (scaling)",
            "max |ratio / mean ratio − 1| over the sweep", dev, SCALING_TOL,
            seconds=dt / 2,
            notes=("measured/law ratios: " + listing
                   + f"; mean {r.mean():.3f} ({constant_note}).")))
        res.append(CaseResult(
            f"resolution/{family}/constant", "REFERENCE §9 law × predicted constant",
            f"max |ratio / predicted constant − 1| over the sweep (tol {CONSTANT_TOL:.0%})",
            dev_c, CONSTANT_TOL, seconds=dt / 2,
            notes=("measured/law vs predicted constant: " + ", ".join(
                f"{lab}: {x:.3f} vs {p_:.3f}" for (lab, _), x, p_ in zip(points, r, pr))
                + ". Predicted from the geometry (module docs of validation/cases_resolution)"
                  "; before this check only the scaling was tested.")))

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
          lambda g: g / 2, "expected constant 1: FWHM_z = γ/2",
          lambda g: predicted_jitter_constant("axial", 1.0, 0.5, g))
    sweep("lateral_jitter", [(f"γ={g * 100:g} cm", (g,)) for g in gammas],
          lambda g: widths(cap_for(1.0, 0.5, "confocal", g), 1.0, 0.25, filter="none")[1],
          lambda g: _law_lateral_jitter(0.5, 1.0, g),
          "O'Toole's law is a separation criterion; the unfiltered BP FWHM constant is the "
          "predicted one of resolution/lateral_jitter/constant",
          lambda g: predicted_jitter_constant("lateral", 1.0, 0.5, g))
    if full:
        sweep("lateral_aperture", [(f"w={w:g} m", (w,)) for w in (0.35, 0.5, 0.7)],
              lambda w: widths(cap_for(1.0, w, "confocal", 0.05), 1.0, 0.25,
                               filter="none")[1],
              lambda w: _law_lateral_jitter(w, 1.0, 0.05),
              "γ = 5 cm, z = 1 m; constant as predicted in the /constant case",
              lambda w: predicted_jitter_constant("lateral", 1.0, w, 0.05))
        sweep("lateral_depth", [(f"z={z:g} m", (z,)) for z in (0.7, 1.0, 1.5)],
              lambda z: widths(cap_for(z, 0.5, "confocal", 0.05), z, 0.25, filter="none")[1],
              lambda z: _law_lateral_jitter(0.5, z, 0.05),
              "γ = 5 cm, w = 0.5 m; constant as predicted in the /constant case",
              lambda z: predicted_jitter_constant("lateral", z, 0.5, 0.05))
        sweep("axial_depth", [(f"z={z:g} m", (z,)) for z in (0.7, 1.0, 1.5)],
              lambda z: widths(cap_for(z, 0.5, "confocal", 0.05), z, 0.15, filter="none")[0],
              lambda z: 0.05 / 2, "γ = 5 cm: axial FWHM independent of depth, constant 1",
              lambda z: predicted_jitter_constant("axial", z, 0.5, 0.05))
    lams = (0.03, 0.05, 0.08) if full else (0.03, 0.08)
    z_l = 1.5
    sweep("lateral_wavelength", [(f"λ={lam * 100:g} cm", (lam,)) for lam in lams],
          lambda lam: widths(cap_for(z_l, 0.5, "single", None), z_l, 0.25, n=161,
                             filter="phasor", wavelength_m=lam, sigma_m=lam)[1],
          lambda lam: lam * z_l / 1.0,
          "law λz/A with A = 2w = 1 m, z = 1.5 m; expected FWHM constant 1.207 (sinc) × "
          "√(w² + z²)/z",
          lambda lam: predicted_wavelength_constant(z_l, 0.5))
    # The diffraction limit λz/A is the Rayleigh distance (PSF peak to first zero of the
    # aperture's sinc); measured as such it is compared with the law itself, not its scaling.
    t0 = time.perf_counter()
    ray = []
    for lam in lams:
        m = lateral_rayleigh(cap_for(z_l, 0.5, "single", None), z_l, 0.25, 321,
                             filter="phasor", wavelength_m=lam, sigma_m=lam)
        e = lam * z_l / 1.0
        ray.append(m / e)
        rows.append(("lateral_wavelength_rayleigh", f"λ={lam * 100:g} cm", f"{m * 1e3:.2f}",
                     f"{e * 1e3:.2f}", f"{m / e:.3f}"))
    ray = np.array(ray)
    res.append(CaseResult(
        "resolution/lateral_wavelength_rayleigh", "REFERENCE §9: Δx ≈ λz/A (Rayleigh distance)",
        "max |first-minimum distance / (λz/A) − 1| over the sweep",
        float(np.max(np.abs(ray - 1))) if np.all(np.isfinite(ray)) else float("nan"),
        RAYLEIGH_TOL, seconds=time.perf_counter() - t0,
        notes=("phasor (σ = λ), single laser spot, A = 2w = 1 m, z = 1.5 m; first-minimum "
               "distance / law: " + ", ".join(f"λ={lam * 100:g} cm: {x:.3f}"
                                              for lam, x in zip(lams, ray))
               + " (the FWHM of the same PSF: resolution/lateral_wavelength; an ideal sinc's "
               f"is {SINC_FWHM:.4g} λz/A)")))
    fig = plots.table(out, "resolution/psf", ["sweep", "parameter", "FWHM (mm)", "§9 law (mm)",
                                              "ratio"], rows,
                      title="PSF widths of rendered captures vs REFERENCE §9")
    res[0].figures = [fig]
    return res


# --- lateral jitter limit as a two-point separation (O'Toole's criterion) -------------------

#: Wiener SNR of the LCT: the value of the reference LCT code (O'Toole et al. 2018,
#: ``cnlos_reconstruction.m``: ``snr = 8e-1``), whose PSF has the same unit-L2 normalisation as
#: :func:`refnlos.imaging.reconstruct_lct` (mean |ĥ|² = 1). Fixed, not tuned per setting; the
#: full run repeats the LCT at a decade around it (``LCT_SNR_DECADE``).
LCT_SNR = 0.8
LCT_SNR_DECADE = (0.25, 0.8, 2.5)
SEPARATION_TOL = 0.25
SEPARATION_SPADS = 256          # 3.9 mm pitch at w = 0.5: the LCT/f-k lateral grid
BP_GRID = 241                   # unfiltered BP voxels over ±0.25 m (2.1 mm)
RAYLEIGH_DIP = 0.265            # the dip of Rayleigh's criterion (two sinc² at their first zero)


def lateral_image(method, cap, z, *, half_y=0.25, half_x=0.15, snr=LCT_SNR):
    """(image[y, x], y_m, x_m) of ``method`` cropped to |y| ≤ half_y, |x − x_patch| ≤ half_x.

    ``bp``: unfiltered confocal backprojection on a BP_GRID² grid; ``lct``: Wiener LCT with
    ``snr``; ``fk``: f-k migration (Lindell's amplitude √H·τ); ``fk_linear``: f-k on H itself.
    LCT and f-k images live on the SPAD grid (y) × Δt/2 (x)."""
    from refnlos.imaging import reconstruct, reconstruct_fk, reconstruct_lct

    x0 = WALL_X - z
    if method == "bp":
        r = reconstruct(cap, resolution=(BP_GRID, BP_GRID), camera="confocal", filter="none",
                        extent=(x0 - half_x, x0 + half_x, -half_y, half_y))
    elif method == "lct":
        r = reconstruct_lct(cap, snr=snr, max_depth_m=z + 2 * half_x)
    elif method in ("fk", "fk_linear"):
        r = reconstruct_fk(cap, max_depth_m=z + 2 * half_x,
                           amplitude_scaling=(method == "fk"))
    else:
        raise ValueError(f"method: {method!r} is not one of 'bp', 'lct', 'fk', 'fk_linear'")
    mx = np.abs(r.x_m - x0) <= half_x
    my = np.abs(r.y_m) <= half_y
    return np.asarray(r.image, float)[np.ix_(my, mx)], r.y_m[my], r.x_m[mx]


def lateral_profile(image, y_m):
    """Normalised lateral profile p(y) through the image maximum (the column at its depth)."""
    iy, ix = np.unravel_index(np.argmax(image), image.shape)
    return image[:, ix] / image[iy, ix]


def two_point_measures(profile, y_m):
    """(curvature, dip) of a two-point lateral profile at the midpoint y = 0.

    ``curvature``: the quadratic coefficient of a least-squares parabola through the 5 samples
    nearest y = 0 (Sparrow: the two points are resolved when it turns positive, i.e. the
    midpoint becomes a local minimum). ``dip``: 1 − p(0)/p_peak with p(0) from the same parabola
    and p_peak the mean of the maxima left and right of y = 0 (Rayleigh: dip ≥ 0.265)."""
    c5 = np.argsort(np.abs(y_m))[:5]
    a2, _, a0 = np.polyfit(y_m[c5], profile[c5], 2)
    peak = 0.5 * (profile[y_m < 0].max() + profile[y_m > 0].max())
    return float(a2), float(1.0 - a0 / peak)


def _crossing(xs, vs, thr):
    """First upward crossing of ``thr`` by vs(xs), linearly interpolated (NaN if none)."""
    for i in range(1, len(xs)):
        if vs[i - 1] <= thr < vs[i]:
            return xs[i - 1] + (xs[i] - xs[i - 1]) * (thr - vs[i - 1]) / (vs[i] - vs[i - 1])
    return float("nan")


def separations(z, w, gamma_m, variants, *, rayleigh=True, r_start=0.6, step=0.1, r_max=3.5,
                capture=patch_capture):
    """Two-point separations / O'Toole's law for each ``(method, kwargs)`` of ``variants``.

    Two patches at ±d/2 (d = r·Δx_law, r = r_start, r_start + step, … until every variant's
    criterion is crossed) are rendered once per r and reconstructed by every variant. Returns
    ``{variant: (sparrow_ratio, rayleigh_ratio)}`` (Rayleigh NaN when ``rayleigh`` is False;
    NaN also when a criterion already holds at r_start, i.e. a ratio below r_start = 0.6,
    which fails the ±25 % criterion anyway)."""
    law = _law_lateral_jitter(w, z, gamma_m)
    rs, vals = [], {k: ([], []) for k in variants}
    r = r_start
    while r <= r_max + 1e-9:
        cap = capture(z, w, "confocal", gamma_m, ys=(-r * law / 2, r * law / 2),
                      n_spads=SEPARATION_SPADS)
        rs.append(r)
        for key, (method, kw) in variants.items():
            a2, dip = two_point_measures(*_profile_of(method, cap, z, kw))
            vals[key][0].append(a2)
            vals[key][1].append(dip)
        done = all(max(a) > 0 and (not rayleigh or max(d) > RAYLEIGH_DIP)
                   for a, d in vals.values())
        if done:
            break
        r = round(r + step, 6)
    return {k: (_crossing(rs, a, 0.0), _crossing(rs, d, RAYLEIGH_DIP) if rayleigh
                else float("nan")) for k, (a, d) in vals.items()}


def _profile_of(method, cap, z, kw):
    im, y, _ = lateral_image(method, cap, z, **kw)
    return lateral_profile(im, y), y


def _separation_variants(full):
    v = {"BP (unfiltered)": ("bp", {}), f"LCT (snr {LCT_SNR:g})": ("lct", {"snr": LCT_SNR}),
         "f-k": ("fk", {})}
    if full:
        for snr in LCT_SNR_DECADE:
            v[f"LCT (snr {snr:g})"] = ("lct", {"snr": snr})
        v["f-k (linear H)"] = ("fk_linear", {})
    return v


@case("resolution/separation")
def separation(full: bool, out: Path):
    """Lateral jitter limit √(w² + z²)·γ/(2w) as O'Toole's *separation* criterion.

    Sparrow two-point separation (the smallest d at which the midpoint of two patches becomes a
    local minimum) of rendered confocal captures with jitter γ, for unfiltered backprojection,
    the LCT (Wiener, snr = LCT_SNR) and f-k migration; FWHM and the Rayleigh (26.5 % dip)
    separation are reported beside it. Pass: |Sparrow / law − 1| ≤ 0.25 at every setting."""
    t0 = time.perf_counter()
    settings = [("γ=3 cm", 1.0, 0.5, 0.03), ("γ=5 cm", 1.0, 0.5, 0.05),
                ("γ=8 cm", 1.0, 0.5, 0.08), ("w=0.35 m", 1.0, 0.35, 0.05),
                ("w=0.7 m", 1.0, 0.7, 0.05), ("z=0.7 m", 0.7, 0.5, 0.05),
                ("z=1.5 m", 1.5, 0.5, 0.05)]
    if not full:   # one setting per swept parameter, the least favourable of each sweep
        settings = [settings[i] for i in (2, 4, 5)]
    variants = _separation_variants(full)
    table = {k: [] for k in variants}
    rows = []
    for label, z, w, g in settings:
        law = _law_lateral_jitter(w, z, g)
        single = patch_capture(z, w, "confocal", g, n_spads=SEPARATION_SPADS)
        sep = separations(z, w, g, variants, rayleigh=full)
        for key, (method, kw) in variants.items():
            p, y = _profile_of(method, single, z, kw)
            f = fwhm(p, y[1] - y[0]) / law
            s, ra = sep[key]
            table[key].append((label, f, s, ra))
            rows.append((label, key, f"{law * 1e3:.1f}", f"{f:.3f}",
                         f"{s:.3f}", "-" if not np.isfinite(ra) else f"{ra:.3f}"))
    dt = time.perf_counter() - t0
    fig = plots.table(out, "resolution/separation",
                      ["setting", "method", "law (mm)", "FWHM/law", "Sparrow/law",
                       "Rayleigh/law"], rows,
                      title="Lateral jitter limit (O'Toole): measured / √(w²+z²)·γ/(2w)")

    def result(name, keys, what):
        sp = np.array([t[2] for k in keys for t in table[k]])
        dev = float(np.max(np.abs(sp - 1))) if np.all(np.isfinite(sp)) else float("nan")
        notes = "; ".join(
            f"{k}: Sparrow/law " + ", ".join(f"{lab} {s:.3f}" for lab, _, s, _ in table[k])
            + " | FWHM/law " + ", ".join(f"{f:.2f}" for _, f, _, _ in table[k])
            + ("" if not full else " | Rayleigh/law "
               + ", ".join(f"{ra:.2f}" for _, _, _, ra in table[k]))
            for k in keys)
        return CaseResult(name, "REFERENCE §9: Δx = √(w²+z²)·γ/(2w) (O'Toole 2018)",
                          "max |Sparrow separation / law − 1| over the settings", dev,
                          SEPARATION_TOL, seconds=dt / 3,
                          notes=f"{what}; {SEPARATION_SPADS} SPADs, 2 mm patches at ±d/2. "
                                + notes)

    lct_keys = [k for k in variants if k.startswith("LCT")]
    fk_keys = [k for k in variants if k.startswith("f-k")]
    res = [result("resolution/lateral_jitter_lct", lct_keys,
                  "confocal LCT, Wiener snr = 0.8 (O'Toole's reference code)"
                  + (", repeated at snr 0.25 and 2.5" if full else "")),
           result("resolution/lateral_jitter_fk", fk_keys,
                  "f-k migration (√H·τ amplitude" + ("; and on H" if full else "") + ")"),
           result("resolution/lateral_jitter_bp", ["BP (unfiltered)"],
                  "unfiltered confocal backprojection, 241² voxels over ±0.25 m")]
    res[0].figures = [fig]
    return res
