"""Reproduce the experiments of *Looking Around Flatland* (Peña, Gutierrez, Marco) from their own
configurations.

``python3 -m refnlos paper [--figure fig6] -o docs/paper [--samples-scale S]`` calls :func:`main`.

For every Flatland JSON configuration of Figs. 4–12 (``data/flatland/article_scenes``), the scene is
loaded with :func:`refnlos.load_scene`, rendered with exactly its capture block (sample count,
bounces, capture method, Δt, N_t; estimator: the loader's default ``connect``, see below) and
reconstructed with exactly its reconstruction block (camera, filter, λ, σ, 910 × 512 grid, gate
time). Two supplementary experiments follow the paper's supplement: Fig. 13 (sensor noise on the
Bunny) and Fig. 14 (exhaustive capture vs single-point illumination of the Bunny).

Each figure writes, under ``output/<fig>/``: ``<fig>.png`` (the reconstructions laid out like the
paper's figure), ``<fig>_setup.png`` (the geometry and H of every distinct capture),
``<fig>.npz`` (float32 reconstructions, x/y voxel centres and the H of every distinct capture; not
committed, reproducible by the command), and the figure's quantitative checks. ``output/README.md``
is the gallery; ``output/metrics.json`` the numbers.

Estimator. Flatland's own estimator is the *vicinity* estimator (a path vertex within r = 3.5 mm
of a SPAD deposits into it). The Flatland JSON loader selects refnlos's ``connect`` estimator
(every hidden-scene vertex connected to every SPAD, unbiased); the two agree in expectation up to
the O(r) vicinity bias (tests/transport), and ``connect`` has far less variance at the same sample
count, so the gallery uses it.

Quantitative checks. Every figure has one or more :class:`Check` with a threshold derived from
the physics of the experiment (stated in ``Check.rule``); the helpers ``band_energy_fraction``,
``localisation_gain``, ``facet_modulation``, ``segment_visibility`` etc. are plain functions on
arrays so that tests/validation/test_paper.py can evaluate them at reduced sample counts.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from .analytic import laser_spot

DATA_DIR = Path(os.environ.get("REFNLOS_FLATLAND_DATA", Path(__file__).resolve().parents[1] / "scenes" / "flatland"))
ARTICLE_DIR = DATA_DIR / "article_scenes"

#: Fig. 14: paths traced per laser spot of the exhaustive 128 × 128 Bunny capture (× samples
#: scale). 128 × 8000 = 1.02e6 paths in all, the same budget as the single-spot capture of
#: Fig. 6 (1e6 paths), so the comparison is at equal cost; about 1.5 min on 2 cores.
EXHAUSTIVE_SAMPLES_PER_SPOT = 8000

#: Fig. 13: the sensor models (jitter FWHM in ps, photon budget M_p).
NOISE_JITTER_PS = 160.0
NOISE_LEVELS = (("Reference", None, None), ("Jitter only", NOISE_JITTER_PS, None),
                ("Low noise", NOISE_JITTER_PS, 5e5), ("High noise", NOISE_JITTER_PS, 5e4))

BAND_M = 0.02          # "within 2 cm of the true geometry"
RAYLEIGH_CONTRAST = (1 - 8 / math.pi ** 2) / (1 + 8 / math.pi ** 2)  # 0.105, see facet_modulation


# ================================================================================================
# Figure definitions
# ================================================================================================
@dataclass
class PanelSpec:
    """One reconstruction of a figure: a label and its Flatland configuration (relative to
    ``ARTICLE_DIR``)."""

    label: str
    config: str


@dataclass
class FigureSpec:
    key: str
    title: str
    panels: List[PanelSpec]
    ncols: int
    caption: str
    row_labels: Optional[List[str]] = None
    col_labels: Optional[List[str]] = None
    #: panels shown a second time with a logarithmic display (4 decades)
    log_panels: Tuple[int, ...] = ()


def _p(label, cfg):
    return PanelSpec(label, cfg)


FIGURES: Dict[str, FigureSpec] = {
    "fig4": FigureSpec("fig4", "Fig. 4 — filters on the Rotated segment", [
        _p("Laplacian", "fig4/Laplacian.json"), _p("LoG", "fig4/LoG.json"),
        _p("Phasor (λ = 4 cm, σ = 3 cm)", "fig4/Phasor-based.json")], 3,
        "The same capture (64 SPADs over [−1, 1] m, 1e6 paths) reconstructed with the confocal "
        "camera and the three filters."),
    "fig5": FigureSpec("fig5", "Fig. 5 — Three segments", [
        _p("Three segments (phasor λ = 4 cm)", "fig5/Three segments.json")], 1,
        "Three diffuse segments (ρ = 0.8); the lower-left one turns its normal away from the "
        "SPAD aperture."),
    "fig6": FigureSpec("fig6", "Fig. 6 — confocal vs non-confocal capture of the Bunny", [
        _p("Confocal setup", "fig6/Confocal setup.json"),
        _p("Non-confocal setup", "fig6/Non-confocal setup.json")], 2,
        "128 SPADs over [−1, 1] m, 1e6 paths (per laser spot), phasor λ = 6 cm."),
    "fig7": FigureSpec("fig7", "Fig. 7 — camera models on the Infinity mirror", [
        _p("Confocal camera", "fig7/Confocal camera.json"),
        _p("Time-gated camera (t = 0)", "fig7/Time-gated camera.json")], 3,
        "A diffuse segment parallel to the wall; wall–segment inter-reflections (bounces 5, 7, "
        "…) are part of the capture window [3, 11]. Third picture: the confocal camera on a "
        "log scale (4 decades) shows the inter-reflection images at x = −0.4 and −1.2 m.",
        log_panels=(0,)),
    "fig8": FigureSpec("fig8", "Fig. 8 — third, fourth and all bounces (Three segments, faceted)", [
        _p("3rd bounce", "fig8/3rd-bounce.json"), _p("4th bounce", "fig8/4th-bounce.json"),
        _p("All bounces [3, 11]", "fig8/All bounces.json"),
        _p("VARIANT (not in the paper): 4th bounce + a mirror", "fig8/4th-bounce.json")], 4,
        "Three segments modified with 1.54 cm facets, 5.0e6 paths, phasor λ = 4 cm. The fourth "
        "panel is an added variant, not a configuration of the paper: the 4th-bounce "
        "configuration with one flat Mirror segment added on the line through the laser spot "
        "(drawn in its setup picture)."),
    "fig9": FigureSpec("fig9", "Fig. 9 — facet size vs virtual wavelength (Custom segment)", [
        _p(f"{f}, λ = {w}", f"fig9/{c} {w}.json")
        for f, c in (("1.47 cm facets", "1.4cm-facets"), ("5 cm facets", "5cm-facets"),
                     ("no facets", "Non-faceted"))
        for w in ("2cm", "6cm", "10cm")], 3,
        "A 1.5 m segment at y = 0.8 m, faceted with 1.47 cm or 5 cm zig-zag facets or plain; "
        "phasor λ = σ = 2, 6, 10 cm.",
        row_labels=["1.47 cm facets", "5 cm facets", "no facets"],
        col_labels=["λ = 2 cm", "λ = 6 cm", "λ = 10 cm"]),
    "fig10": FigureSpec("fig10", "Fig. 10 — reflectance of the hidden object", [
        _p("Diffuse", "fig10/Diffuse.json"), _p("Rough mirror σ = 0.4", "fig10/Mid roughness.json"),
        _p("Rough mirror σ = 0.2", "fig10/Low roughness.json"),
        _p("Perfect mirror", "fig10/Perfect mirror.json")], 4,
        "The Line segment with four materials, 1e7 paths, phasor λ = 3 cm."),
    "fig11": FigureSpec("fig11", "Fig. 11 — facet size × material (Line, faceted)", [
        _p(f"{fs}, {m}", f"fig11/{c}_{k}.json")
        for fs, c in (("10 cm", "10cm"), ("3.33 cm", "33mm"), ("2 cm", "2cm"))
        for m, k in (("diffuse", "diff"), ("rough σ = 0.4", "rough"), ("mirror", "mirror"))], 3,
        "The Line segment re-faceted with 10, 3.33 and 2 cm facets of a diffuse, rough "
        "(σ = 0.4) or mirror material, 1e7 paths, phasor λ = 3 cm.",
        row_labels=["10 cm facets", "3.33 cm facets", "2 cm facets"],
        col_labels=["diffuse", "rough mirror σ = 0.4", "mirror"]),
    "fig12": FigureSpec("fig12", "Fig. 12 — roughness of the relay wall", [
        _p("Diffuse wall", "fig12/Diffuse.json"),
        _p("Rough-mirror wall σ = 0.4", "fig12/Mid roughness.json"),
        _p("σ = 0.2, laser at y = 0", "fig12/Low roughness 1.json"),
        _p("σ = 0.2, laser at y = −0.25", "fig12/Low roughness 2.json")], 4,
        "The Line segment behind a diffuse or rough-mirror relay wall, 1e7 paths, phasor "
        "λ = 3 cm. In 'laser at y = −0.25' the wall's specular reflection of the laser hits "
        "the segment."),
    "fig13": FigureSpec("fig13", "Fig. 13 (supplement) — sensor noise on the Bunny", [
        _p(name, "fig6/Non-confocal setup.json") for name, _, _ in NOISE_LEVELS], 4,
        "The non-confocal Bunny capture of Fig. 6 with jitter (FWHM 160 ps = 4.80 cm of OPL) and "
        "Poisson counting noise for a photon budget of 5e5 / 5e4 photons "
        "(refnlos.noise.add_noise)."),
    "fig14": FigureSpec("fig14", "Fig. 14 (supplement) — exhaustive capture vs single-point "
                        "illumination of the Bunny", [
        _p("Single laser spot (wall centre)", "fig6/Non-confocal setup.json"),
        _p("Exhaustive 128 × 128", "fig6/Non-confocal setup.json")], 2,
        "The 128 SPAD points over [−1, 1] m are also the laser spots of the exhaustive capture; "
        "its reconstruction sums the confocal-camera backprojection over all 128 × 128 "
        "(laser, SPAD) pairs."),
}


# ================================================================================================
# Geometry helpers and metrics (plain functions on arrays)
# ================================================================================================
def scene_segments(scene) -> np.ndarray:
    """(n, 2, 2) segments of the hidden geometry of ``scene``."""
    from refnlos.scene.geometry import flatten_scene

    soup = flatten_scene(scene)
    return np.stack([np.asarray(soup.p0, float), np.asarray(soup.p1, float)], axis=1)


def distance_map(x_m: np.ndarray, y_m: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Exact Euclidean distance (metres) from every voxel centre (y rows, x columns) to the
    nearest of ``segments`` ((n, 2, 2))."""
    X, Y = np.meshgrid(np.asarray(x_m, float), np.asarray(y_m, float))
    P = np.stack([X.ravel(), Y.ravel()], axis=1)
    best = np.full(len(P), np.inf)
    segs = np.asarray(segments, float).reshape(-1, 2, 2)
    for a, b in segs:
        d = b - a
        L2 = float(d @ d)
        t = np.clip(((P - a) @ d) / L2, 0.0, 1.0) if L2 > 0 else np.zeros(len(P))
        q = a + t[:, None] * d
        np.minimum(best, np.hypot(P[:, 0] - q[:, 0], P[:, 1] - q[:, 1]), out=best)
    return best.reshape(X.shape)


def band_energy_fraction(image: np.ndarray, dist: np.ndarray, band_m: float = BAND_M) -> float:
    """Σ I² within ``band_m`` of the true geometry / Σ I² over the whole grid (signed images:
    their ringing counts as energy too)."""
    e = np.asarray(image, np.float64) ** 2
    tot = e.sum()
    return float(e[dist <= band_m].sum() / tot) if tot > 0 else 0.0


def localisation_gain(image: np.ndarray, dist: np.ndarray, band_m: float = BAND_M,
                      region: Optional[np.ndarray] = None) -> float:
    """Mean |I| within ``band_m`` of the geometry / mean |I| elsewhere (inside ``region``, default
    the whole grid). 1 means the image carries no information about where the object is."""
    a = np.abs(np.asarray(image, np.float64))
    reg = np.ones(a.shape, bool) if region is None else region
    inb = (dist <= band_m) & reg
    out = (dist > band_m) & reg
    m_out = a[out].mean() if out.any() else 0.0
    return float(a[inb].mean() / m_out) if m_out > 0 else math.inf


def profile_across(image, x_m, y_m, p0, p1, half_width_m=0.15, step_m=None):
    """Mean intensity profile across the segment p0–p1: for offsets u along its normal in
    [−half_width_m, half_width_m], the mean of the (bilinearly sampled) image over the central
    60 % of the segment. Returns (u, profile)."""
    from scipy.ndimage import map_coordinates

    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    t = (p1 - p0) / np.linalg.norm(p1 - p0)
    n = np.array([-t[1], t[0]])
    dx = float(x_m[1] - x_m[0])
    step = step_m or dx / 2
    u = np.arange(-half_width_m, half_width_m + step / 2, step)
    s = np.linspace(0.2, 0.8, 41)
    pts = p0[None, None, :] + (s[None, :, None] * (p1 - p0)[None, None, :]) + \
        u[:, None, None] * n[None, None, :]
    ix = (pts[..., 0] - x_m[0]) / dx
    iy = (pts[..., 1] - y_m[0]) / float(y_m[1] - y_m[0])
    vals = map_coordinates(np.asarray(image, np.float64), [iy.ravel(), ix.ravel()], order=1)
    return u, vals.reshape(len(u), len(s)).mean(axis=1)


def fwhm(u: np.ndarray, prof: np.ndarray) -> float:
    """Full width at half maximum of the central peak of a profile (linear interpolation)."""
    prof = np.asarray(prof, float)
    i = int(np.argmax(prof))
    h = prof[i] / 2
    lo = i
    while lo > 0 and prof[lo] > h:
        lo -= 1
    hi = i
    while hi < len(prof) - 1 and prof[hi] > h:
        hi += 1
    if prof[lo] > h or prof[hi] > h:
        return math.inf

    def cross(a, b):
        return u[a] + (h - prof[a]) * (u[b] - u[a]) / (prof[b] - prof[a])

    return float(cross(hi - 1, hi) - cross(lo, lo + 1))


def line_sharpness(image, x_m, y_m, p0, p1, dist, signed: bool, half_width_m: float = 0.15,
                   step_m: float = 0.001, background_m: float = 0.1) -> Dict[str, float]:
    """Sharpness of the image of the segment p0–p1, measured on the line's *envelope* so that a
    signed image (Laplacian, LoG: a central lobe with negative side lobes) and a magnitude image
    (phasor |field|) are compared as the same quantity.

    Cross-sections along the normal (offsets u in ±``half_width_m``, at 61 points over the
    central 60 % of the segment). The envelope of a section is its analytic-signal magnitude
    |S + i·Hilbert(S)| for a ``signed`` image, |S| otherwise.

    Returns
    -------
    dict with ``fwhm_envelope_m`` (FWHM of the mean envelope), ``fwhm_signed_m`` (FWHM of the mean
    section itself, its central lobe for a signed image), ``ridge_rms_m`` (RMS over sections of
    the envelope maximum's offset from the true line: localisation), ``snr`` ((mean |I| within
    1 cm of the segment − mean |I| of the background) / std |I| of the background; background =
    the hidden side x < 1.15 m farther than ``background_m`` from the segment).
    """
    from scipy.ndimage import map_coordinates
    from scipy.signal import hilbert

    img = np.asarray(image, np.float64)
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    t = (p1 - p0) / np.linalg.norm(p1 - p0)
    n = np.array([-t[1], t[0]])
    u = np.arange(-half_width_m, half_width_m + step_m / 2, step_m)
    sfr = np.linspace(0.2, 0.8, 61)
    pts = p0[None, None] + sfr[None, :, None] * (p1 - p0)[None, None] + \
        u[:, None, None] * n[None, None]
    dx, dy = float(x_m[1] - x_m[0]), float(y_m[1] - y_m[0])
    S = map_coordinates(img, [((pts[..., 1] - y_m[0]) / dy).ravel(),
                              ((pts[..., 0] - x_m[0]) / dx).ravel()], order=1).reshape(pts.shape[:2])
    env = np.abs(hilbert(S, axis=0)) if signed else np.abs(S)
    prof = S.mean(axis=1)
    sgn = 1.0 if prof[int(np.argmin(np.abs(u)))] >= 0 else -1.0
    ridge = u[np.argmax(env, axis=0)]
    a = np.abs(img)
    X, _ = np.meshgrid(x_m, y_m)
    bg = (dist > background_m) & (X < 1.15)
    return {"fwhm_envelope_m": fwhm(u, env.mean(axis=1)), "fwhm_signed_m": fwhm(u, sgn * prof),
            "ridge_rms_m": float(np.sqrt(np.mean(ridge ** 2))),
            "snr": float((a[dist <= 0.01].mean() - a[bg].mean()) / a[bg].std())}


def segment_visibility(image, dist_to_each: Sequence[np.ndarray], band_m=0.01) -> List[float]:
    """Mean |I| within ``band_m`` of each segment, divided by the image maximum."""
    a = np.abs(np.asarray(image, np.float64))
    m = a.max()
    return [float(a[d <= band_m].mean() / m) if m > 0 else 0.0 for d in dist_to_each]


def segment_uniformity(image, x_m, y_m, p0, p1, band_m: float = BAND_M) -> float:
    """How evenly the image covers the segment p0–p1: the local maximum of |I| within ``band_m``
    sampled at 65 points over the central 80 % of the segment, 10th / 90th percentile. A
    Lambertian segment's image varies only with the smooth geometric factors (≈ 1); a specular
    lobe sends light back to the aperture from a part of the segment only (→ 0)."""
    from scipy.ndimage import map_coordinates, maximum_filter

    dx = float(x_m[1] - x_m[0])
    a = maximum_filter(np.abs(np.asarray(image, np.float64)),
                       size=2 * int(round(band_m / dx)) + 1)
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    s = np.linspace(0.1, 0.9, 65)
    p = p0 + s[:, None] * (p1 - p0)
    v = map_coordinates(a, [(p[:, 1] - y_m[0]) / float(y_m[1] - y_m[0]),
                            (p[:, 0] - x_m[0]) / dx], order=1)
    hi = np.percentile(v, 90)
    return float(np.percentile(v, 10) / hi) if hi > 0 else 0.0


def normal_hits_aperture(p0, p1, wall_x: float, aperture: Tuple[float, float],
                         toward=(1.0, 0.0)) -> bool:
    """Does the normal ray from the segment's midpoint (oriented toward ``toward``) hit the relay
    wall x = wall_x within the SPAD aperture? (The 'missing cone' criterion: a diffuse surface is
    reconstructed by backprojection when its normal points into the aperture.)"""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    t = p1 - p0
    n = np.array([-t[1], t[0]]) / np.linalg.norm(t)
    if n @ np.asarray(toward) < 0:
        n = -n
    if n[0] <= 0:
        return False
    c = 0.5 * (p0 + p1)
    y = c[1] + (wall_x - c[0]) * n[1] / n[0]
    return aperture[0] <= y <= aperture[1]


def facet_modulation(image, x_m, y_m, y0: float, period_m: float, x_range: Tuple[float, float],
                     half_band_m: float) -> float:
    """Michelson-like modulation depth of the reconstruction along a horizontal faceted segment
    at the facet period: the profile P(x) = max over |y − y0| ≤ half_band_m of I(x, y), divided by
    its running mean over one period, and C = 2 |⟨(P / P̄ − 1) e^{−2πi x / period}⟩| over a window
    of a whole number of periods inside ``x_range``.

    Resolution threshold: two incoherent point images exactly at the Rayleigh separation leave a
    dip of 8/π² of the peak, i.e. a modulation (1 − 8/π²)/(1 + 8/π²) = 0.10; a periodic pattern
    whose fundamental is weaker than that is not resolved (:data:`RAYLEIGH_CONTRAST`)."""
    from scipy.ndimage import uniform_filter1d

    x_m = np.asarray(x_m, float)
    dx = float(x_m[1] - x_m[0])
    rows = np.abs(np.asarray(y_m) - y0) <= half_band_m
    P = np.abs(np.asarray(image, np.float64))[rows].max(axis=0)
    w = max(1, int(round(period_m / dx)))
    Pm = uniform_filter1d(P, w, mode="nearest")
    lo, hi = min(x_range), max(x_range)
    k = int((hi - lo) // period_m)
    sel = (x_m >= hi - k * period_m) & (x_m <= hi)
    q = P[sel] / np.maximum(Pm[sel], 1e-300) - 1.0
    ph = np.exp(-2j * np.pi * x_m[sel] / period_m)
    return float(2 * abs(np.mean(q * ph)))


def profile_peaks(line: np.ndarray, x: np.ndarray, min_rel: float = 0.05,
                  min_sep_m: float = 0.1) -> List[Tuple[float, float]]:
    """Local maxima (x, value / max) of a 1-D profile above ``min_rel`` of its maximum, at least
    ``min_sep_m`` apart, brightest first."""
    v = np.asarray(line, float)
    m = v.max()
    idx = [i for i in range(1, len(v) - 1) if v[i] >= v[i - 1] and v[i] > v[i + 1]
           and v[i] >= min_rel * m]
    idx.sort(key=lambda i: -v[i])
    out: List[int] = []
    for i in idx:
        if all(abs(x[i] - x[j]) >= min_sep_m for j in out):
            out.append(i)
    return [(float(x[i]), float(v[i] / m)) for i in out]


def box_mask(x_m, y_m, box):
    """Voxels inside (x0, x1, y0, y1)."""
    X, Y = np.meshgrid(x_m, y_m)
    return (X >= box[0]) & (X <= box[1]) & (Y >= box[2]) & (Y <= box[3])


def mirror_points(p, a, b) -> np.ndarray:
    """Reflection of the points ``p`` (..., 2) about the line through ``a`` and ``b``."""
    p, a, b = (np.asarray(v, float) for v in (p, a, b))
    t = (b - a) / np.linalg.norm(b - a)
    q = a + ((p - a) @ t)[..., None] * t
    return 2 * q - p


def legs_blocked(P, Q, segments, eps: float = 1e-6) -> np.ndarray:
    """For each leg P[i] → Q[i]: does it cross one of ``segments`` ((m, 2, 2))? Crossings within
    ``eps`` (in the leg's parameter) of its two ends do not count (a leg starts and ends on a
    surface)."""
    P = np.asarray(P, float).reshape(-1, 2)
    Q = np.asarray(Q, float).reshape(-1, 2)
    segs = np.asarray(segments, float).reshape(-1, 2, 2)
    out = np.zeros(len(P), bool)
    a, c = segs[:, 0], segs[:, 1] - segs[:, 0]
    for i0 in range(0, len(P), 4096):
        p = P[i0:i0 + 4096, None, :]
        d = Q[i0:i0 + 4096, None, :] - p
        den = d[..., 0] * c[None, :, 1] - d[..., 1] * c[None, :, 0]
        w = a[None] - p
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (w[..., 0] * c[None, :, 1] - w[..., 1] * c[None, :, 0]) / den
            u = (w[..., 0] * d[..., 1] - w[..., 1] * d[..., 0]) / den
        hit = (np.abs(den) > 1e-15) & (t > eps) & (t < 1 - eps) & (u >= 0) & (u <= 1)
        out[i0:i0 + 4096] = hit.any(axis=1)
    return out


def sample_segments(segments, n_per: int = 8):
    """``n_per`` points at the cell centres of every segment ((m, 2, 2)): (points (m·n_per, 2),
    unit normals, index of the segment of each point)."""
    segs = np.asarray(segments, float).reshape(-1, 2, 2)
    u = (np.arange(n_per) + 0.5) / n_per
    pts = segs[:, None, 0] + u[None, :, None] * (segs[:, None, 1] - segs[:, None, 0])
    t = segs[:, 1] - segs[:, 0]
    n = np.stack([-t[:, 1], t[:, 0]], 1) / np.linalg.norm(t, axis=1)[:, None]
    return (pts.reshape(-1, 2), np.repeat(n, n_per, axis=0),
            np.repeat(np.arange(len(segs)), n_per))


def specular_paths(sources, source_normals, mirrors, spads, laser_spot, occluders,
                   source_segment=None) -> Dict[str, np.ndarray]:
    """The fourth-bounce paths l → A → B* → s whose second hidden vertex B* obeys the mirror law
    on one of the lines ``mirrors`` ((m, 2, 2)).

    For a fixed first scatterer A, r_AB + r_Bs along B's line is stationary exactly at the
    specular point B* (the point where A' → s, A' = A mirrored about the line, crosses it), with
    the value |A' − s|. Such a path exists when B* lies inside the segment, A and s are on the
    same side of its line, A is lit by the laser spot ``laser_spot`` and sends light to B* from
    its lit side (``source_normals``), and none of the legs l → A, A → B*, B* → s is blocked by
    ``occluders``. ``source_segment`` (index of the segment each source lies on) excludes B = A's
    own segment.

    Returns
    -------
    dict of arrays over the valid (source, mirror, SPAD) triples: ``ia``, ``ib``, ``js`` and
    ``image`` (A', (n, 2)), ``point`` (B*, (n, 2)).
    """
    A = np.asarray(sources, float)
    nA = np.asarray(source_normals, float)
    M = np.asarray(mirrors, float).reshape(-1, 2, 2)
    S = np.asarray(spads, float)
    l = np.asarray(laser_spot, float)
    lit = ~legs_blocked(np.repeat(l[None], len(A), 0), A, occluders)
    side_l = np.sign(((l - A) * nA).sum(1))
    res: Dict[str, list] = {k: [] for k in ("ia", "ib", "js", "image", "point")}
    for ib, (a, b) in enumerate(M):
        L = float(np.linalg.norm(b - a))
        t = (b - a) / L
        n = np.array([-t[1], t[0]])
        Ap = mirror_points(A, a, b)
        sa, ss = (A - a) @ n, (S - a) @ n
        ok = (np.sign(sa)[:, None] == np.sign(ss)[None, :]) & (np.abs(sa)[:, None] > 1e-9)
        d = S[None, :, :] - Ap[:, None, :]
        with np.errstate(divide="ignore", invalid="ignore"):   # s − A' parallel to the line
            lam = -((Ap - a) @ n)[:, None] / (d @ n)
            P = Ap[:, None, :] + lam[..., None] * d
            u = ((P - a) @ t) / L
            ok &= (u > 0) & (u < 1) & lit[:, None]
            if source_segment is not None:
                ok &= (np.asarray(source_segment) != ib)[:, None]
            ok &= np.sign(((P - A[:, None, :]) * nA[:, None, :]).sum(-1)) == side_l[:, None]
        ia, js = np.nonzero(ok)
        if not len(ia):
            continue
        Pk = P[ia, js]
        vis = ~legs_blocked(A[ia], Pk, occluders) & ~legs_blocked(Pk, S[js], occluders)
        res["ia"].append(ia[vis])
        res["js"].append(js[vis])
        res["ib"].append(np.full(int(vis.sum()), ib))
        res["image"].append(Ap[ia[vis]])
        res["point"].append(Pk[vis])
    return {k: (np.concatenate(v) if v else
                (np.zeros((0, 2)) if k in ("image", "point") else np.zeros(0, int)))
            for k, v in res.items()}


def relative_field_error(noisy_field, ref_field) -> float:
    """||F_noisy / a − F_ref|| / ||F_ref|| with the least-squares scale a (the photon budget over
    ΣH): the reconstruction is linear in H, so this is the relative image error due to noise."""
    f = np.asarray(noisy_field, np.complex128).ravel()
    r = np.asarray(ref_field, np.complex128).ravel()
    a = np.vdot(r, f) / np.vdot(r, r)
    return float(np.linalg.norm(f / a - r) / np.linalg.norm(r))


#: Fig. 14 boxes (metres, x0, x1, y0, y1), from the Bunny's segments (data/flatland
#: bunny_segments.csv): the right ear (the part of the contour above the head, x > 0.555) and
#: the head (the contour between the neck and the ears, 0.02 < y < 0.24, x > 0.6).
BUNNY_EAR_BOX = (0.555, 0.735, 0.24, 0.41)
BUNNY_HEAD_BOX = (0.60, 0.86, 0.02, 0.245)


def bunny_feature_contrast(image, x_m, y_m, dist, box, band_m=0.01,
                           relative_to_max: bool = False) -> float:
    """Mean |I| on the Bunny contour (within ``band_m``) inside ``box`` / mean |I| of the
    background (voxels of the hidden half-space x < 1.2 m farther than 5 cm from the Bunny), or
    / the image maximum (its display level) with ``relative_to_max``."""
    a = np.abs(np.asarray(image, np.float64))
    X, _ = np.meshgrid(x_m, y_m)
    band = max(band_m, 0.5 * float(x_m[1] - x_m[0]) * math.sqrt(2))
    feat = box_mask(x_m, y_m, box) & (dist <= band)
    if relative_to_max:
        return float(a[feat].mean() / a.max())
    bg = (dist > 0.05) & (X < 1.2)
    return float(a[feat].mean() / a[bg].mean())


# ================================================================================================
# Running a figure
# ================================================================================================
#: the three states of a check in the gallery
HOLDS, REFUTED, DISPLAY = "holds", "refuted", "display-only"

#: checks whose value is noisy enough to need a margin: their figures are re-rendered with
#: NOISE_SEEDS − 1 further seeds by :func:`noise_margins` (gallery runs only)
NOISE_SEEDS = 4
NOISE_K = 3.0
NOISE_FIGURES = ("fig4", "fig10", "fig11", "fig12", "fig13")


@dataclass
class Check:
    """One quantitative check: a measured ``value`` against ``threshold`` (``op``: '>' or '<').

    ``kind``: ``"claim"`` (a statement of the paper, or a physics prediction, that the
    measurement either supports or refutes) or ``"display"`` (a property of the displayed
    picture only, reported, never counted as support). ``expect``: the state this reproduction
    established (``holds``, or ``refuted`` where the paper's statement does not hold, said so in
    the findings); :attr:`as_expected` is what the exit status and the tests gate on.
    ``noisy``: the value moves from seed to seed; ``margin`` = NOISE_K × its seed-to-seed
    standard deviation ``spread`` (set by :func:`noise_margins`), and the claim holds only
    beyond ``threshold ± margin``; inside the margin it is not supported (refuted at this noise).
    """

    name: str
    value: float
    op: str
    threshold: float
    rule: str
    kind: str = "claim"
    expect: str = HOLDS
    noisy: bool = False
    margin: float = 0.0
    spread: Optional[float] = None
    n_seeds: int = 1

    @property
    def state(self) -> str:
        if self.kind == "display":
            return DISPLAY
        v, t, m = self.value, self.threshold, self.margin
        ok = v > t + m if self.op == ">" else v < t - m
        return HOLDS if bool(ok) else REFUTED

    @property
    def as_expected(self) -> bool:
        return self.state == (DISPLAY if self.kind == "display" else self.expect)

    @property
    def passed(self) -> bool:
        """Kept for callers: the claim holds (display-only checks never 'pass')."""
        return self.state == HOLDS

    def criterion(self) -> str:
        m = (f" + {self.margin:.3g}" if self.op == ">" else f" − {self.margin:.3g}") \
            if self.margin else ""
        noise = ""
        if self.spread is not None:
            noise = (f" (margin {NOISE_K:g} × seed-to-seed std {self.spread:.3g} over "
                     f"{self.n_seeds} seeds)")
        return f"{self.value:.4g} {self.op} {self.threshold:.4g}{m}{noise}"

    def line(self) -> str:
        flag = "" if self.as_expected else " [UNEXPECTED: expected " + (
            DISPLAY if self.kind == "display" else self.expect) + "]"
        return f"{self.state.upper()} {self.name}: {self.criterion()}{flag}"


@dataclass
class PanelResult:
    label: str
    config: str
    recon: object
    capture_key: str
    samples: int
    render_s: float
    recon_s: float
    shared_with: Optional[str] = None
    notes: str = ""
    scene: object = None  # the panel's own scene (its reconstruction block)


@dataclass
class FigureResult:
    spec: FigureSpec
    panels: List[PanelResult]
    captures: Dict[str, Tuple[object, object]]  # key -> (scene, capture)
    checks: List[Check] = field(default_factory=list)
    numbers: Dict[str, object] = field(default_factory=dict)
    wall_s: float = 0.0


def _config_dict(path: Path) -> dict:
    return json.loads(path.read_text(encoding="utf-8-sig"))


def _capture_key(path: Path, samples: int, extra: str = "") -> str:
    d = _config_dict(path)
    d.pop("reconstruction", None)
    d.pop("superimpose_geometry", None)
    return json.dumps(d, sort_keys=True) + f"|{samples}|{extra}"


def scaled(n: int, scale: float) -> int:
    return max(1, int(round(n * scale)))


class Runner:
    """Renders (cached per identical capture block and sample count: the loader gives every
    configuration seed 0, so identical blocks give identical captures) and reconstructs."""

    def __init__(self, samples_scale: float = 1.0, resolution=None, log=print, seed: int = 0):
        self.scale = float(samples_scale)
        self.resolution = resolution
        self.log = log
        #: 0: the configurations' own seed (the gallery); other values: the noise-margin reruns
        self.seed = int(seed)
        self.cache: Dict[str, Tuple[object, object, str]] = {}

    def scene(self, config: str):
        import refnlos

        return refnlos.load_scene(ARTICLE_DIR / config)

    def capture(self, config: str, label: str, scene=None, samples=None, mode=None):
        """(scene, capture, render seconds, key, shared_with)."""
        import refnlos

        path = ARTICLE_DIR / config
        scene = scene if scene is not None else refnlos.load_scene(path)
        n = scaled(scene.capture.samples, self.scale) if samples is None else int(samples)
        key = _capture_key(path, n, (mode or "") + (f"|seed{self.seed}" if self.seed else ""))
        if key in self.cache:
            sc, cap, first = self.cache[key]
            return scene, cap, 0.0, key, first
        if mode is not None:
            scene = dataclasses.replace(scene, capture=dataclasses.replace(scene.capture,
                                                                           mode=mode))
        t0 = time.perf_counter()
        cap = refnlos.render(scene, samples=n, **({"seed": self.seed} if self.seed else {}))
        dt = time.perf_counter() - t0
        self.log(f"  render {config} ({scene.capture.mode if mode is None else mode}, {n} paths"
                 f"{' per spot' if (mode or scene.capture.mode) != 'single' else ''}): "
                 f"{dt:.1f} s")
        if cap.mode != "exhaustive":
            self.cache[key] = (scene, cap, label)
        return scene, cap, dt, key, None

    def recon_kwargs(self, scene, **over):
        from refnlos import api

        kw = api.reconstruction_kwargs(scene.reconstruction)
        if self.resolution is not None:
            kw["resolution"] = tuple(self.resolution)
        kw.update(over)
        return kw

    def reconstruct(self, capture, scene, **over):
        import refnlos

        t0 = time.perf_counter()
        rec = refnlos.reconstruct(capture, **self.recon_kwargs(scene, **over))
        return rec, time.perf_counter() - t0


def _run_standard(spec: FigureSpec, runner: Runner) -> FigureResult:
    panels, captures = [], {}
    for p in spec.panels:
        scene, cap, rt, key, shared = runner.capture(p.config, p.label)
        rec, rs = runner.reconstruct(cap, scene)
        captures.setdefault(key, (scene, cap))
        panels.append(PanelResult(p.label, p.config, rec, key, int(cap.samples), rt, rs, shared,
                                  scene=scene))
    return FigureResult(spec, panels, captures)


#: Fig. 8 variant (not in the paper): a flat Mirror segment on the line through the laser spot
#: x_l, turned FIG8_MIRROR_ANGLE_DEG below the direction from x_l to the object (−x), over
#: x ∈ FIG8_MIRROR_X_M. Why this placement: (1) x_l on the mirror line makes the mirror image
#: of the laser spot x_l itself, so |x_l − A| = |x_l − A'|: a specular path x_l → A → B* → s
#: (length |x_l − A| + |A' − s|) has exactly the confocal camera's time for the voxel A', which
#: must then be imaged at A' with no laser-leg offset; (2) x_l is seen from the mirror at grazing
#: incidence, so the mirror adds no x_l → mirror → object paths; (3) 20° puts the image of the
#: vertical segment, (0.15, −0.62)–(0.41, −0.92), inside the reconstruction grid and > 10 cm
#: from every real surface and from the laser device; (4) x ∈ [0.55, 1.12] covers the specular
#: points B* of the vertical segment for the SPADs y > 0 (those on the object's side of the
#: mirror line). The price: the mirror hides the object from the SPADs y < 0.
FIG8_MIRROR_ANGLE_DEG = 20.0
FIG8_MIRROR_X_M = (0.55, 1.12)


def fig8_mirror_segment(spot, angle_deg: float = FIG8_MIRROR_ANGLE_DEG,
                        x_range_m: Tuple[float, float] = FIG8_MIRROR_X_M) -> np.ndarray:
    """(2, 2) end points of the Fig. 8 variant's mirror: on the line through ``spot`` at
    ``angle_deg`` below the −x direction, between x = x_range_m[1] and x_range_m[0]."""
    a = math.radians(angle_deg)
    u = np.array([-math.cos(a), -math.sin(a)])
    spot = np.asarray(spot, float)
    return np.stack([spot + u * (spot[0] - x) / math.cos(a) for x in
                     (x_range_m[1], x_range_m[0])])


def fig8_mirror_scene(scene):
    """The Fig. 8 variant: ``scene`` plus the mirror of :func:`fig8_mirror_segment`."""
    from refnlos.scene.model import Mirror, Segment

    m = fig8_mirror_segment(laser_spot(scene))
    return scene.replace(objects=tuple(scene.objects) + (
        Segment(p0=tuple(map(float, m[0])), p1=tuple(map(float, m[1])), material=Mirror()),))


def _run_fig8(spec: FigureSpec, runner: Runner) -> FigureResult:
    import refnlos

    paper_spec = dataclasses.replace(spec, panels=spec.panels[:3])
    res = _run_standard(paper_spec, runner)
    res.spec = spec
    pv = spec.panels[3]
    scene = fig8_mirror_scene(runner.scene(pv.config))
    n = scaled(scene.capture.samples, runner.scale)
    t0 = time.perf_counter()
    cap = refnlos.render(scene, samples=n)
    rt = time.perf_counter() - t0
    runner.log(f"  render fig8 mirror variant ({n} paths): {rt:.1f} s")
    rec, rs = runner.reconstruct(cap, scene)
    key = f"fig8 mirror variant|{n}"
    res.captures[key] = (scene, cap)
    m = fig8_mirror_segment(laser_spot(scene))
    res.panels.append(PanelResult(pv.label, pv.config, rec, key, int(cap.samples), rt, rs, None,
                                  "plus a Mirror segment ({:.3f}, {:.3f})–({:.3f}, {:.3f}) on "
                                  "the line through the laser spot".format(*m.ravel()),
                                  scene=scene))
    return res


def _run_fig13(spec: FigureSpec, runner: Runner) -> FigureResult:
    from refnlos.noise import add_noise

    scene, cap, rt, key, shared = runner.capture(spec.panels[0].config, "Fig. 6 non-confocal")
    panels = []
    captures = {key: (scene, cap)}
    for i, (name, jit, photons) in enumerate(NOISE_LEVELS):
        t0 = time.perf_counter()
        c = cap if jit is None else add_noise(cap, jitter_fwhm_ps=jit, photons=photons,
                                              seed=13 + runner.seed)
        tn = time.perf_counter() - t0
        rec, rs = runner.reconstruct(c, scene)
        notes = "" if jit is None else (f"jitter FWHM {jit:g} ps" + (
            f", {photons:.0e} photons" if photons else "") + f" (noise {tn:.1f} s)")
        k = key if jit is None else f"{key}|noise{i}"
        if jit is not None:
            captures[k] = (scene, c)
        panels.append(PanelResult(name, spec.panels[0].config, rec, k, int(cap.samples),
                                  rt if i == 0 else 0.0, rs + tn,
                                  (shared or None) if i == 0 else "Reference", notes))
    return FigureResult(spec, panels, captures)


def _run_fig14(spec: FigureSpec, runner: Runner) -> FigureResult:
    cfg = spec.panels[0].config
    scene, cap1, rt1, key1, shared = runner.capture(cfg, "single")
    rec1, rs1 = runner.reconstruct(cap1, scene)
    n = scaled(EXHAUSTIVE_SAMPLES_PER_SPOT, runner.scale)
    sceneX, capX, rtX, keyX, _ = runner.capture(cfg, "exhaustive", samples=n, mode="exhaustive")
    recX, rsX = runner.reconstruct(capX, sceneX)
    panels = [PanelResult(spec.panels[0].label, cfg, rec1, key1, int(cap1.samples), rt1, rs1,
                          shared),
              PanelResult(spec.panels[1].label, cfg, recX, keyX, int(capX.samples), rtX, rsX,
                          None, f"{n} paths per laser spot × 128 spots "
                                f"= {128 * n:.3g} paths")]
    # keep only one laser row of the exhaustive H for the npz / picture (218 MB in full)
    return FigureResult(spec, panels, {key1: (scene, cap1), keyX: (sceneX, capX)})


# ================================================================================================
# Checks per figure
# ================================================================================================
def _dist(res: FigureResult, i: int = 0, segments=None):
    r = res.panels[i].recon
    if segments is None:
        scene = res.captures[res.panels[i].capture_key][0]
        segments = scene_segments(scene)
    return distance_map(r.x_m, r.y_m, segments)


def display_contrast(image: np.ndarray, dist: np.ndarray, band_m: float = BAND_M) -> float:
    """Contrast of the *displayed* picture (Flatland's normalisation, REFERENCE §5: by the maximum
    for magnitude images, min–max for the signed Laplacian / LoG images): mean displayed value
    within ``band_m`` of the geometry / median displayed value elsewhere."""
    from refnlos.io.images import tone_map

    v = tone_map(image, "linear")
    bg = float(np.median(v[dist > band_m]))
    return float(v[dist <= band_m].mean() / max(bg, 1e-6))


def checks_fig4(res: FigureResult) -> None:
    scene = res.captures[res.panels[0].capture_key][0]
    cap = res.captures[res.panels[0].capture_key][1]
    d = _dist(res)
    seg = scene_segments(scene)[0]
    fr, dc, sharp = {}, {}, {}
    for p in res.panels:
        r = p.recon
        fr[p.label] = band_energy_fraction(r.image, d)
        dc[p.label] = display_contrast(r.image, d)
        sharp[p.label] = line_sharpness(r.image, r.x_m, r.y_m, seg[0], seg[1], d,
                                        signed=r.complex_image is None)
    lap, log_, ph = (p.label for p in res.panels)
    # predicted phasor envelope width: the time τ = |x_l − x| + |x − s| changes across the line
    # at |∂τ/∂u| = |n·(x − x_l)/|x − x_l| + n·(x − s)/|x − s||; a Gaussian pulse of σ in time is
    # a Gaussian of σ / |∂τ/∂u| across the line (FWHM 2.355 σ / ⟨|∂τ/∂u|⟩ over the SPADs)
    rec_ph = res.panels[2].scene.reconstruction
    c = 0.5 * (seg[0] + seg[1])
    tng = (seg[1] - seg[0]) / np.linalg.norm(seg[1] - seg[0])
    nrm = np.array([-tng[1], tng[0]])
    xl = np.asarray(cap.laser_points[0], float)
    sp = np.asarray(cap.spad_points, float)
    dtau = np.abs(nrm @ (c - xl) / np.linalg.norm(c - xl)
                  + ((c - sp) @ nrm) / np.linalg.norm(c - sp, axis=1))
    pred_ph = 2 * math.sqrt(2 * math.log(2)) * float(rec_ph.sigma_m) / float(dtau.mean())
    res.numbers.update({
        "energy_within_2cm": fr, "display_contrast": dc,
        "fwhm_envelope_m": {k: v["fwhm_envelope_m"] for k, v in sharp.items()},
        "fwhm_signed_m": {k: v["fwhm_signed_m"] for k, v in sharp.items()},
        "ridge_rms_m": {k: v["ridge_rms_m"] for k, v in sharp.items()},
        "snr": {k: v["snr"] for k, v in sharp.items()},
        "phasor_envelope_fwhm_predicted_m": pred_ph})
    res.checks += [
        Check("fig4 energy-within-2cm phasor / Laplacian", fr[ph] / fr[lap], ">", 1.0,
              "the phasor filter band-passes the data in time before backprojection; the 3x3 "
              "Laplacian high-passes the backprojected image, its ellipse tails and noise alike"),
        Check("fig4 SNR of the line phasor / Laplacian", sharp[ph]["snr"] / sharp[lap]["snr"],
              ">", 1.0, "as above; SNR = (mean |I| on the line − background mean) / background "
              "std, a signal-to-artefact ratio here (the background is backprojection "
              "artefacts: the same at 1e5 and 1e6 paths)"),
        Check("fig4 displayed contrast phasor / LoG (display only)", dc[ph] / dc[log_], ">", 1.0,
              "the phasor image is a magnitude (background 0); a signed image-space filter "
              "leaves the background at its mid-level in Flatland's min–max display",
              kind="display"),
        Check("fig4 displayed contrast phasor / Laplacian (display only)", dc[ph] / dc[lap], ">",
              1.0, "as above", kind="display"),
        Check("fig4 the paper's 'the phasor filter gives the sharpest image', against the LoG: "
              "line width (envelope FWHM) phasor / LoG", sharp[ph]["fwhm_envelope_m"]
              / sharp[log_]["fwhm_envelope_m"], "<", 1.0,
              f"REFUTED by this reproduction: the LoG (σ = 1.5 px = 5.9 mm) acts on a "
              f"backprojection with 3 mm time bins; the phasor field's envelope is its σ = 3 cm "
              f"pulse mapped across the line, FWHM ≈ 2.355 σ / ⟨|∂τ/∂u|⟩ = "
              f"{pred_ph * 1000:.0f} mm for this geometry", expect=REFUTED),
        Check("fig4 phasor envelope FWHM / its prediction 2.355 σ / ⟨|∂τ/∂u|⟩, |ratio − 1|",
              abs(sharp[ph]["fwhm_envelope_m"] / pred_ph - 1.0), "<", 0.25,
              "the incoherent-sum estimate ignores the phase variation across SPADs, which "
              "narrows the coherent sum somewhat; 25 %")]


def checks_fig5(res: FigureResult) -> None:
    scene = res.captures[res.panels[0].capture_key][0]
    r = res.panels[0].recon
    segs = scene_segments(scene)
    dists = [distance_map(r.x_m, r.y_m, s[None]) for s in segs]
    vis = segment_visibility(r.image, dists)
    ap = (scene.spads.start[1], scene.spads.end[1])
    pred = [normal_hits_aperture(s[0], s[1], scene.wall.p0[0], ap) for s in segs]
    res.numbers.update({"segment_visibility": vis, "normal_hits_aperture": pred})
    vis_in = min(v for v, p in zip(vis, pred) if p)
    vis_out = max([v for v, p in zip(vis, pred) if not p] or [0.0])
    res.checks.append(Check(
        "fig5 dimmest in-aperture segment / brightest out-of-aperture segment",
        vis_in / max(vis_out, 1e-12), ">", 1.0,
        "a diffuse segment whose normal ray hits the wall inside the SPAD aperture is "
        "reconstructed, one whose normal points outside it falls in the missing cone"))


def checks_fig6(res: FigureResult) -> None:
    d = _dist(res)
    g = {p.label: localisation_gain(p.recon.image, d) for p in res.panels}
    a, b = (p.recon.normalized().ravel() for p in res.panels)
    corr = float(np.corrcoef(a, b)[0, 1])
    res.numbers.update({"localisation_gain": g, "correlation": corr})
    for lab, v in g.items():
        res.checks.append(Check(f"fig6 localisation gain ({lab})", v, ">", 1.0,
                                "mean |I| within 2 cm of the Bunny above the mean elsewhere "
                                "(1 = no information on the object's location)"))


def checks_fig7(res: FigureResult) -> None:
    out = {}
    for p in res.panels:
        r = p.recon
        iy = int(np.argmin(np.abs(r.y_m)))
        line = r.image[max(iy - 2, 0):iy + 3].mean(axis=0)
        sel = r.x_m < 1.2
        out[p.label] = profile_peaks(line[sel], r.x_m[sel], min_rel=1e-4)[:6]
    conf, tg = (p.label for p in res.panels)
    res.numbers["peaks_along_y0"] = out
    # confocal camera: the segment at x = 0.4 and its image through the wall-segment cavity
    # (bounce 5: x = 1.2 - 2 * 0.8 = -0.4)
    c = out[conf]
    res.checks.append(Check("fig7 confocal camera: |brightest peak x − 0.4| (m)",
                            abs(c[0][0] - 0.4) if c else math.inf, "<", 0.03,
                            "the confocal camera focuses the third bounce on the segment "
                            "(x = 0.4 m); tolerance 3 cm ≈ λ"))
    sec = [x for x, v in c[1:] if x < 0.2]
    res.checks.append(Check("fig7 confocal camera: |inter-reflection peak x − (−0.4)| (m)",
                            abs(sec[0] + 0.4) if sec else math.inf, "<", 0.05,
                            "bounce 5 (wall → segment → wall → segment) looks like a segment "
                            "1.6 m behind the wall, x = −0.4 m"))
    # time-gated camera at t = 0: focuses the virtual laser spot mirrored by the segment,
    # x = 2 * 0.4 - 1.2 = -0.4
    t = out[tg]
    res.checks.append(Check("fig7 time-gated camera (t=0): |brightest peak x − (−0.4)| (m)",
                            abs(t[0][0] + 0.4) if t else math.inf, "<", 0.05,
                            "at gate 0 the time-gated camera images where the light seems to "
                            "come from: the laser spot mirrored by the segment line, x = −0.4 m"))


def checks_fig8(res: FigureResult) -> None:
    from refnlos.scene.facets import FLATLAND_MODIFIABLE_SEGMENTS

    base = np.array(FLATLAND_MODIFIABLE_SEGMENTS["Three segments"], float)  # vertical, upper, lower
    names = ("vertical", "upper", "lower")
    scene4 = res.captures[res.panels[1].capture_key][0]
    facets = scene_segments(scene4)                          # 3 × 26 facets, in base order
    nf = len(facets) // 3
    s1 = base[0]                                             # (0, 0.2)–(0, −0.2): first segment
    r3, r4, ra, rv = (p.recon for p in res.panels)
    x, y = r3.x_m, r3.y_m
    lam = float(scene4.reconstruction.wavelength_m)
    X, Y = np.meshgrid(x, y)
    e3, e4 = (np.asarray(r.image, np.float64) ** 2 for r in (r3, r4))

    def frac(e, m):
        return float(e[m].sum() / e.sum())

    def peak(r, mask=None):
        img = np.where(X < 1.15, np.asarray(r.image, float), 0.0)
        if mask is not None:
            img = np.where(mask, img, 0.0)
        iy, ix = np.unravel_index(int(np.argmax(img)), img.shape)
        return np.array([x[ix], y[iy]])

    p3, p4 = peak(r3), peak(r4)
    d_true = distance_map(x, y, facets)
    # -- where the paper's 4th-bounce energy goes -----------------------------------------------
    bins = ((0, 0.01), (0.01, 0.02), (0.02, 0.05), (0.05, 0.1), (0.1, 0.3), (0.3, math.inf))
    energy_by_distance = {f"{lo * 100:g}-{hi * 100:g} cm": {
        "3rd": frac(e3, (d_true >= lo) & (d_true < hi)),
        "4th": frac(e4, (d_true >= lo) & (d_true < hi))} for lo, hi in bins}
    per_seg = {}
    for k, name in enumerate(names):
        a, b = base[k]
        t = (b - a) / np.linalg.norm(b - a)
        n = np.array([-t[1], t[0]])
        n = n if n[0] > 0 else -n                             # toward the wall
        rel = np.stack([X - a[0], Y - a[1]], -1)
        off, along = rel @ n, (rel @ t) / np.linalg.norm(b - a)
        dk = distance_map(x, y, facets[k * nf:(k + 1) * nf])
        inside = (along > 0) & (along < 1) & (d_true > BAND_M)
        behind = inside & (off < -BAND_M) & (off > -0.06)
        near = (dk <= 0.03) & (along > 0.05) & (along < 0.95)
        per_seg[name] = {
            "on_2cm": {"3rd": frac(e3, dk <= BAND_M), "4th": frac(e4, dk <= BAND_M)},
            "behind_2_6cm": {"3rd": frac(e3, behind), "4th": frac(e4, behind)},
            "offset_toward_wall_m": {
                lab: float((e * off)[near].sum() / e[near].sum()) for lab, e in
                (("3rd", e3), ("4th", e4))}}
    # mirror images of each segment about every other segment's line
    mirror_masks = {}
    for kb in range(3):
        for ka in range(3):
            if ka != kb:
                img = mirror_points(facets[ka * nf:(ka + 1) * nf].reshape(-1, 2),
                                    *base[kb]).reshape(-1, 2, 2)
                mirror_masks[f"{names[ka]} about {names[kb]}"] = distance_map(x, y, img) <= BAND_M
    mirror_energy = {}
    union = {excl: np.zeros(X.shape, bool) for excl in (BAND_M, lam)}
    for key, m in mirror_masks.items():
        mirror_energy[key] = {}
        for excl in (BAND_M, lam):
            mm = m & (d_true > excl)
            union[excl] |= mm
            mirror_energy[key][f"beyond {excl * 100:g} cm"] = {"3rd": frac(e3, mm),
                                                               "4th": frac(e4, mm)}
    mirror_union = {f"beyond {excl * 100:g} cm": {"3rd": frac(e3, m), "4th": frac(e4, m)}
                    for excl, m in union.items()}
    # -- can the specular condition be met? ----------------------------------------------------
    spads = np.asarray(res.captures[res.panels[1].capture_key][1].spad_points, float)
    lspot = np.asarray(res.captures[res.panels[1].capture_key][1].laser_points[0], float)
    A, nA, ia = sample_segments(base, 200)
    sp_lines = specular_paths(A, nA, base, spads, lspot, base, source_segment=ia)
    A, nA, ia = sample_segments(facets, 8)
    sp_fac = specular_paths(A, nA, facets, spads, lspot, facets, source_segment=ia)
    seg_a, seg_b = ia[sp_fac["ia"]] // nf, sp_fac["ib"] // nf
    cross = seg_a != seg_b
    adjacent = (np.abs(ia[sp_fac["ia"]] - sp_fac["ib"]) == 1) & ~cross
    ix = np.clip(np.round((sp_fac["image"][:, 0] - x[0]) / (x[1] - x[0])).astype(int), 0,
                 len(x) - 1)
    iy = np.clip(np.round((sp_fac["image"][:, 1] - y[0]) / (y[1] - y[0])).astype(int), 0,
                 len(y) - 1)
    cross_mask = np.zeros(X.shape, bool)
    cross_mask[iy[cross], ix[cross]] = True
    from scipy.ndimage import binary_dilation

    cross_mask = binary_dilation(cross_mask, iterations=3) & (d_true > lam)
    def toward_wall(k):
        t = (base[k][1] - base[k][0]) / np.linalg.norm(base[k][1] - base[k][0])
        n = np.array([-t[1], t[0]])
        return n if n[0] > 0 else -n

    groove_depth = np.array([-(img - base[k][0]) @ toward_wall(k) for img, k in
                             zip(sp_fac["image"][adjacent], seg_b[adjacent])])
    specular = {
        "tested_triples_lines": int(len(sample_segments(base, 200)[0]) * 3 * len(spads)),
        "valid_between_segment_lines": int(len(sp_lines["ia"])),
        "facet_triples_valid": int(len(sp_fac["ia"])),
        "facet_share_adjacent_facets_same_groove": float(adjacent.mean()) if len(adjacent) else 0.0,
        "facet_share_between_segments": float(cross.mean()) if len(cross) else 0.0,
        "groove_image_depth_behind_segment_line_m": [float(groove_depth.min()), float(groove_depth.max())]
        if len(groove_depth) else [],
        "cross_segment_image_centroid": sp_fac["image"][cross].mean(0).tolist() if cross.any()
        else [],
        "cross_segment_image_energy": {"3rd": frac(e3, cross_mask), "4th": frac(e4, cross_mask)}}
    # -- the variant: a mirror on the line through the laser spot -------------------------------
    scene_v = res.captures[res.panels[3].capture_key][0]
    mseg = scene_segments(scene_v)[-1]
    image_geom = mirror_points(facets.reshape(-1, 2), *mseg).reshape(-1, 2, 2)
    d_img = distance_map(x, y, image_geom)
    d_real_v = distance_map(x, y, np.concatenate([facets, mseg[None]]))
    away = d_real_v > lam
    pv = peak(rv, away)
    iyv, ixv = int(np.argmin(np.abs(y - pv[1]))), int(np.argmin(np.abs(x - pv[0])))
    loc_err = float(d_img[iyv, ixv])
    ev = np.asarray(rv.image, np.float64) ** 2
    at_image = (d_img <= BAND_M) & away
    lpts = facets.reshape(-1, 2)
    mismatch = float(np.max(np.abs(np.linalg.norm(lpts - lspot, axis=1)
                                   - np.linalg.norm(image_geom.reshape(-1, 2) - lspot, axis=1))))
    A, nA, ia = sample_segments(facets, 8)
    sp_v = specular_paths(A, nA, mseg[None], spads, lspot, np.concatenate([facets, mseg[None]]))
    variant = {
        "mirror_segment": mseg.tolist(),
        "laser_leg_mismatch_max_m": mismatch,
        "specular_triples_via_mirror": int(len(sp_v["ia"])),
        "spads_seeing_the_mirror_image": int(np.unique(sp_v["js"]).size),
        "peak_away_from_real_geometry": pv.tolist(),
        "peak_value_over_image_max": float(np.asarray(rv.image)[iyv, ixv] / np.max(rv.image)),
        "peak_distance_to_mirror_image_m": loc_err,
        "energy_at_mirror_image": {"variant": frac(ev, at_image), "paper 4th": frac(e4, at_image),
                                   "paper 3rd": frac(e3, at_image)}}
    # intensity-weighted x of the image near the first segment (|y| < 0.15, within 5 cm)
    d1 = distance_map(x, y, base[:1])
    near = (d1 < 0.05) & (np.abs(Y) < 0.15)
    xbar = [float(((np.asarray(r.image, float) ** 2) * X)[near].sum()
                  / (np.asarray(r.image, float) ** 2)[near].sum()) for r in (r3, r4, ra)]
    res.numbers.update({
        "peak_3rd": p3.tolist(), "peak_4th": p4.tolist(),
        "xbar_near_first_segment": dict(zip(("3rd", "4th", "all"), xbar)),
        "energy_by_distance_from_geometry": energy_by_distance,
        "energy_per_segment": per_seg,
        "energy_on_mirror_images_of_segments": mirror_energy,
        "energy_on_mirror_images_union": mirror_union,
        "specular_configurations": specular,
        "mirror_variant": variant})
    res.checks += [
        Check("fig8 4th-bounce minus 3rd-bounce image position at the first segment, x (m)",
              xbar[1] - xbar[0], "<", 0.0,
              "a fourth-bounce path l → A → B → s through a diffuse B is focused near its last "
              "scatterer B, delayed by r_lA + r_AB − r_lB ≥ 0 (triangle inequality): the "
              "confocal camera places it on or behind the geometry, away from the wall"),
        Check("fig8 4th-bounce peak x − first-segment x (m)", float(p4[0] - s1[0][0]), "<", 0.0,
              "same delay argument: the 4th-bounce peak lies behind the first segment's line"),
        Check("fig8 paper geometry: specular paths l → A → B* → s between the three segments' "
              "lines", float(specular["valid_between_segment_lines"]), "<", 0.5,
              f"the stationary point of r_AB + r_Bs (mirror law on B's line) must lie on B and "
              f"be seen from the SPADs for the 4th bounce to image A' (A mirrored about B); "
              f"tested {specular['tested_triples_lines']} (A, B, SPAD) triples, visibility and "
              f"lit sides included: none exists in the Z geometry"),
        Check("fig8 paper config: energy on the mirror images of the segments about each "
              "other's lines (beyond λ of the geometry), 4th / 3rd bounce",
              mirror_union[f"beyond {lam * 100:g} cm"]["4th"]
              / max(mirror_union[f"beyond {lam * 100:g} cm"]["3rd"], 1e-30), "<", 1.0,
              "no specular configuration, so no 4th-bounce image there: its energy is at or "
              "below the 3rd-bounce image's (side lobes and noise) at the same voxels; within λ "
              "of the geometry the voxels belong to the segments' own images (point spread ≈ λ)"),
        Check("fig8 VARIANT: distance of the 4th-bounce peak (beyond λ of any real surface) "
              "from the analytic mirror image of the object (m)", loc_err, "<", lam / 2,
              "the mirror lies on a line through the laser spot, so |l − A| = |l − A'|: the "
              "specular paths arrive at |l − A| + |A' − s|, exactly the confocal camera's time "
              "for the voxel A'; tolerance λ/2 = 2 cm"),
        Check("fig8 VARIANT: energy within 2 cm of the mirror image, variant / paper 4th bounce",
              variant["energy_at_mirror_image"]["variant"]
              / max(variant["energy_at_mirror_image"]["paper 4th"], 1e-30), ">", 1.0,
              "with a specular second scatterer the mirror image of the object is formed; "
              "without it (the paper's diffuse Z) nothing is there")]


def checks_fig9(res: FigureResult) -> None:
    C = {}
    periods = {"1.47 cm facets": 2 * 1.5 / 102, "5 cm facets": 2 * 1.5 / 30}
    for p in res.panels:
        fs, lam = p.label.split(", ")
        r = p.recon
        C[p.label] = {name: facet_modulation(r.image, r.x_m, r.y_m, 0.8, per, (-1.2, -0.05),
                                             0.5 * per + 0.02) for name, per in periods.items()}
    res.numbers["facet_modulation"] = C
    own = {k: v[k.split(", ")[0]] for k, v in C.items() if not k.startswith("no facets")}
    res.numbers["own_period_modulation"] = own
    res.checks += [
        Check("fig9 1.47 cm facets at λ = 2 cm: modulation", own["1.47 cm facets, λ = 2cm"], ">",
              RAYLEIGH_CONTRAST, "resolved: fundamental modulation above the Rayleigh dip 0.10"),
        Check("fig9 1.47 cm facets at λ = 6 cm: modulation", own["1.47 cm facets, λ = 6cm"], "<",
              RAYLEIGH_CONTRAST, "not resolved: the 2.9 cm facet period is below λ = 6 cm"),
        Check("fig9 5 cm facets at λ = 6 cm: modulation", own["5 cm facets, λ = 6cm"], ">",
              RAYLEIGH_CONTRAST, "resolved: the 10 cm facet period is above λ = 6 cm"),
        Check("fig9 5 cm facets at λ = 10 cm / λ = 2 cm modulation",
              own["5 cm facets, λ = 10cm"] / max(own["5 cm facets, λ = 2cm"], 1e-12), "<", 1.0,
              "longer virtual wavelengths resolve less"),
    ]
    for lam in ("2cm", "6cm", "10cm"):
        v = C[f"no facets, λ = {lam}"]["1.47 cm facets"]
        res.checks.append(Check(f"fig9 plain segment at λ = {lam}: modulation at the 2.9 cm "
                                "period (control)", v, "<", RAYLEIGH_CONTRAST,
                                "no facets, no periodic component"))


def _uniformity_checks(res: FigureResult, order: List[int], prefix: str, rule: str) -> None:
    d = _dist(res)
    seg = scene_segments(res.captures[res.panels[0].capture_key][0])[0]
    u = [segment_uniformity(p.recon.image, p.recon.x_m, p.recon.y_m, seg[0], seg[1])
         for p in res.panels]
    g = [localisation_gain(p.recon.image, d) for p in res.panels]
    res.numbers["segment_uniformity"] = {p.label: v for p, v in zip(res.panels, u)}
    res.numbers["localisation_gain"] = {p.label: v for p, v in zip(res.panels, g)}
    for a, b in zip(order[:-1], order[1:]):
        res.checks.append(Check(f"{prefix} uniformity '{res.panels[a].label}' / "
                                f"'{res.panels[b].label}'", u[a] / max(u[b], 1e-12), ">", 1.0,
                                rule))


def checks_fig10(res: FigureResult) -> None:
    d = _dist(res)
    seg = scene_segments(res.captures[res.panels[0].capture_key][0])[0]
    clutter = {p.label: 1.0 - band_energy_fraction(p.recon.image, d) for p in res.panels}
    res.numbers["energy_outside_2cm"] = clutter
    res.numbers["segment_uniformity"] = {
        p.label: segment_uniformity(p.recon.image, p.recon.x_m, p.recon.y_m, seg[0], seg[1])
        for p in res.panels}
    dif, mid, low, mir = (p.label for p in res.panels)
    rule = ("backprojection assumes light scattered into every direction; a narrow lobe sends "
            "each segment point's light to few SPADs, whose ellipses are not cancelled by "
            "the others: more energy off the segment (arcs)")
    res.checks += [
        Check("fig10 energy off the segment: mirror / rough σ = 0.2", clutter[mir] / clutter[low],
              ">", 1.0, rule),
        Check("fig10 energy off the segment: rough σ = 0.2 / diffuse", clutter[low] / clutter[dif],
              ">", 1.0, rule),
        Check("fig10 |energy off the segment: rough σ = 0.4 / diffuse − 1|",
              abs(clutter[mid] / clutter[dif] - 1.0), "<", 0.05,
              "the σ = 0.4 lobe (normal distribution sech²(θ/2σ²), 2σ² = 0.32 rad, reflected "
              "lobe ≈ 60° wide) is wider than the ±23° the SPAD aperture subtends: "
              "indistinguishable from diffuse")]


def checks_fig11(res: FigureResult) -> None:
    d = _dist(res)
    g = {p.label: localisation_gain(p.recon.image, d) for p in res.panels}
    res.numbers["localisation_gain"] = g
    for fs in ("10 cm", "3.33 cm", "2 cm"):
        res.checks.append(Check(f"fig11 {fs} facets: gain diffuse / mirror",
                                g[f"{fs}, diffuse"] / g[f"{fs}, mirror"], ">", 1.0,
                                "diffuse facets scatter toward every SPAD, mirror facets only "
                                "along their specular directions"))


def checks_fig12(res: FigureResult) -> None:
    _uniformity_checks(res, [0, 1, 2], "fig12",
                       "the relay wall must scatter the laser spot and the hidden light in every "
                       "direction; a rough-mirror wall (σ 0.4, then σ 0.2) sends it into a lobe "
                       "around the specular direction and only part of the segment is imaged")
    sig = [float(np.abs(p.recon.complex_image).max()) if p.recon.complex_image is not None
           else float(p.recon.image.max()) for p in res.panels]
    res.numbers["peak_field"] = {p.label: v for p, v in zip(res.panels, sig)}
    res.checks.append(Check("fig12 σ = 0.2 wall: image peak, laser aimed at y = −0.25 / y = 0",
                            sig[3] / max(sig[2], 1e-30), ">", 1.0,
                            "aimed at y = −0.25 m the wall's specular reflection of the laser "
                            "hits the segment (mirror path (0, −0.6) → (1.2, −0.25) → (0, 0.1)); "
                            "aimed at y = 0 it passes above it (y = 0.6)"))


def checks_fig13(res: FigureResult) -> None:
    ref = res.panels[0].recon
    errs = {}
    for p in res.panels[1:]:
        errs[p.label] = relative_field_error(p.recon.complex_image, ref.complex_image)
    jit = res.panels[1].recon
    # the noise part relative to the jitter-only image (same blur), linear in H
    nerr = {p.label: relative_field_error(p.recon.complex_image, jit.complex_image)
            for p in res.panels[2:]}
    res.numbers.update({"relative_error_vs_reference": errs,
                        "relative_noise_error_vs_jitter_only": nerr})
    ratio = nerr["High noise"] / nerr["Low noise"]
    res.numbers["noise_error_ratio_high_low"] = ratio
    res.checks += [
        Check("fig13 noise error ratio (5e4 vs 5e5 photons) / √10", ratio / math.sqrt(10), ">",
              0.8, "Poisson counts: the image is linear in H, the noise std grows as √M_p, "
                   "the signal as M_p, so the relative error scales as 1/√M_p (×√10)"),
        Check("fig13 noise error ratio (5e4 vs 5e5 photons) / √10 ", ratio / math.sqrt(10), "<",
              1.25, "as above (upper bound)")]


def checks_fig14(res: FigureResult) -> None:
    from refnlos.scene.builtin import builtin_scene

    segs = scene_segments(builtin_scene("Bunny"))
    r1 = res.panels[0].recon
    d = distance_map(r1.x_m, r1.y_m, segs)
    out = {}
    for name, box in (("ear", BUNNY_EAR_BOX), ("head", BUNNY_HEAD_BOX)):
        out[name] = {p.label: bunny_feature_contrast(p.recon.image, p.recon.x_m, p.recon.y_m,
                                                     d, box) for p in res.panels}
    res.numbers["feature_contrast"] = out
    res.numbers["feature_level_vs_image_max"] = {
        name: {p.label: bunny_feature_contrast(p.recon.image, p.recon.x_m, p.recon.y_m, d, box,
                                               relative_to_max=True) for p in res.panels}
        for name, box in (("ear", BUNNY_EAR_BOX), ("head", BUNNY_HEAD_BOX))}
    s, x = res.panels[0].label, res.panels[1].label
    for name in ("ear", "head"):
        res.checks.append(Check(f"fig14 {name} contrast: exhaustive / single spot",
                                out[name][x] / out[name][s], ">", 1.0,
                                "illuminating from 128 spots adds the directions that reach the "
                                "parts of the contour a single spot leaves in the missing cone"))


CHECKS: Dict[str, Callable[[FigureResult], None]] = {
    "fig4": checks_fig4, "fig5": checks_fig5, "fig6": checks_fig6, "fig7": checks_fig7,
    "fig8": checks_fig8, "fig9": checks_fig9, "fig10": checks_fig10, "fig11": checks_fig11,
    "fig12": checks_fig12, "fig13": checks_fig13, "fig14": checks_fig14}

RUNNERS: Dict[str, Callable[[FigureSpec, Runner], FigureResult]] = {
    "fig8": _run_fig8, "fig13": _run_fig13, "fig14": _run_fig14}


def run_figure(key: str, runner: Runner) -> FigureResult:
    """Render, reconstruct and check one figure (no files written)."""
    if key not in FIGURES:
        raise ValueError(f"--figure: {key!r} is not one of {', '.join(FIGURES)}")
    spec = FIGURES[key]
    t0 = time.perf_counter()
    res = RUNNERS.get(key, _run_standard)(spec, runner)
    CHECKS[key](res)
    res.wall_s = time.perf_counter() - t0
    return res


# ================================================================================================
# Output: pictures, npz, README
# ================================================================================================
def _fig(nrows, ncols, w, h):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w * ncols, h * nrows), layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(nrows, ncols, squeeze=False)


def write_figure_png(res: FigureResult, path: Path, dpi: int = 80) -> None:
    from refnlos.plot._figure import save_figure
    from refnlos.plot.capture import plot_reconstruction

    spec = res.spec
    items = [(p, "linear") for p in res.panels] + [(res.panels[i], "log")
                                                   for i in spec.log_panels]
    n = len(items)
    ncols = spec.ncols
    nrows = -(-n // ncols)
    fig, axes = _fig(nrows, ncols, 4.3, 2.75)
    for i, (p, tone) in enumerate(items):
        ax = axes[i // ncols][i % ncols]
        plot_reconstruction(p.recon, ax, colorbar=False, tone=tone, log_decades=4.0)
        ax.set_title(p.label + (" (log, 4 decades)" if tone == "log" else ""), fontsize=9)
        ax.tick_params(labelsize=7)
        ax.set_xlabel("x (m)", fontsize=7)
        ax.set_ylabel("y (m)", fontsize=7)
    for j in range(n, nrows * ncols):
        axes[j // ncols][j % ncols].set_axis_off()
    fig.suptitle(spec.title, fontsize=11)
    save_figure(fig, path, dpi=dpi)


def write_setup_png(res: FigureResult, path: Path, dpi: int = 80) -> None:
    from refnlos.plot._figure import save_figure
    from refnlos.plot.capture import plot_H
    from refnlos.plot.scene import plot_scene

    keys = [k for k in res.captures]
    labels = {}
    for p in res.panels:
        labels.setdefault(p.capture_key, p.label)
    ncols = min(len(keys), 3)
    groups = -(-len(keys) // ncols)
    fig, axes = _fig(2 * groups, ncols, 4.6, 2.5)
    for i, k in enumerate(keys):
        scene, cap = res.captures[k]
        ax_s = axes[2 * (i // ncols)][i % ncols]
        ax_h = axes[2 * (i // ncols) + 1][i % ncols]
        plot_scene(scene, ax_s, legend=False)
        ax_s.set_title(f"{labels.get(k, '')}: geometry", fontsize=8)
        plot_H(cap, ax_h, colorbar=False, laser_index=len(cap.laser_points) // 2
               if cap.mode == "exhaustive" else 0)
        ax_h.set_title(f"H ({cap.mode}{', laser spot 64 of 128' if cap.mode == 'exhaustive' else ''})",
                       fontsize=8)
        hit = np.nonzero(cap.H.reshape(-1, cap.H.shape[-1]).sum(axis=0))[0]
        if len(hit):
            t1 = min(cap.t_start_m + (hit[-1] + 1) * cap.delta_t_m, cap.t_start_m +
                     cap.n_bins * cap.delta_t_m)
            t0 = cap.t_start_m + hit[0] * cap.delta_t_m
            ax_h.set_xlim(max(0.0, t0 - 0.2), min(t1, t0 + 4.0))
        for ax in (ax_s, ax_h):
            ax.tick_params(labelsize=6)
            ax.xaxis.label.set_size(7)
            ax.yaxis.label.set_size(7)
    for j in range(len(keys), groups * ncols):
        axes[2 * (j // ncols)][j % ncols].set_axis_off()
        axes[2 * (j // ncols) + 1][j % ncols].set_axis_off()
    fig.suptitle(res.spec.title + " — setups and measurements", fontsize=10)
    save_figure(fig, path, dpi=dpi)


def write_npz(res: FigureResult, path: Path) -> None:
    arrays = {}
    r0 = res.panels[0].recon
    arrays["x_m"], arrays["y_m"] = r0.x_m, r0.y_m
    for i, p in enumerate(res.panels):
        arrays[f"image_{i}"] = p.recon.image.astype(np.float32)
    labels = [p.label for p in res.panels]
    for j, (k, (scene, cap)) in enumerate(res.captures.items()):
        H = cap.H if cap.mode != "exhaustive" else cap.H[len(cap.laser_points) // 2]
        arrays[f"H_{j}"] = np.asarray(H, np.float32)
    np.savez_compressed(path, labels=np.array(labels), **arrays)


def _fmt_params(scene, samples, mode, recon_scene=None) -> str:
    c = scene.capture
    r = (recon_scene if recon_scene is not None else scene).reconstruction
    filt = r.filter
    if filt == "phasor":
        filt += f" λ = {r.wavelength_m * 100:g} cm, σ = {r.sigma_m * 100:g} cm"
    return (f"{mode}, {scene.spads.count} SPADs y ∈ [{scene.spads.start[1]:g}, "
            f"{scene.spads.end[1]:g}], bounces [{c.bounce_min}, {c.bounce_max}], "
            f"Δt = {c.delta_t_m:g} m, N_t = {c.n_bins}, {samples:.3g} paths"
            f"{' per spot' if mode != 'single' else ''}, {c.estimator}; {r.camera} camera, "
            f"{filt}, {r.resolution[0]}×{r.resolution[1]}, t_g = {r.gate_time_m:g} m")


def figure_markdown(res: FigureResult) -> str:
    spec = res.spec
    k = spec.key
    lines = [f"## {spec.title}", "", spec.caption, "", findings_markdown(k, res.numbers), "",
             f"![{k}]({k}/{k}.png)", "",
             f"<details><summary>setups and H</summary>\n\n![{k} setup]({k}/{k}_setup.png)\n\n"
             "</details>", "",
             "| panel | configuration | parameters | render (s) | reconstruct (s) |",
             "|---|---|---|---|---|"]
    for p in res.panels:
        scene, cap = res.captures[p.capture_key]
        rt = f"{p.render_s:.1f}" if p.shared_with is None else f"shared ({p.shared_with})"
        params = _fmt_params(scene, p.samples, cap.mode, p.scene)
        if p.notes:
            params += f"; {p.notes}"
        lines.append(f"| {p.label} | `{p.config}` | {params} | {rt} | {p.recon_s:.1f} |")
    lines += ["", f"Figure wall time: {res.wall_s:.1f} s.", "", "Checks:", ""]
    for c in res.checks:
        flag = "" if c.as_expected else " **(unexpected)**"
        lines.append(f"- **{c.state.upper()}**{flag} {c.name}: {c.criterion()} — {c.rule}.")
    lines += ["", "Numbers: `" + json.dumps(_jsonable(res.numbers), ensure_ascii=False) + "`", ""]
    return "\n".join(lines)


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (float, np.floating)):
        return round(float(v), 5)
    if isinstance(v, (int, np.integer)):
        return int(v)
    return v


#: What the reproduction shows, per figure (verified on the gallery's pictures and numbers).
FINDINGS: Dict[str, str] = {
    "fig5": "The vertical and the upper segments are reconstructed; the lower-left segment, "
            "whose normal ray meets the wall below the SPAD aperture, is nearly invisible "
            "(missing cone).",
    "fig6": "Both setups image the wall-facing contour of the Bunny (and its mirror image "
            "behind the planar wall, x > 1.2 m, inherent to backprojection from a line "
            "aperture); the confocal scan adds the upper ear and more of the back contour.",
    "fig9": "The 1.47 cm facets are resolved only at λ = 2 cm, the 5 cm facets at λ = 2 and "
            "6 cm, none at λ = 10 cm, and the plain segment shows no component at the facet "
            "period: the paper's result.",
    "fig10": "The diffuse and σ = 0.4 segments give the same image; σ = 0.2 and the perfect "
             "mirror put more energy off the segment (ellipse arcs of the few SPADs each point "
             "reaches). Here the segment is centred in front of the aperture, so even the "
             "mirror sends every point's specular ray into it and the segment stays visible.",
    "fig11": "Diffuse facets image the line at every facet size (the 10 cm facets as separate "
             "dashes); rough (σ = 0.4) facets are close to diffuse; mirror facets (a 45° "
             "zig-zag, i.e. 90° V-grooves) image it worst, with strong ellipse arcs.",
    "fig12": "A rough-mirror wall degrades the image: at σ = 0.4 the segment is still complete, "
             "at σ = 0.2 only the upper part, nearest the wall's specular reflection of the "
             "laser (which passes above the segment, at y = 0.6 m), stays lit. Aiming the laser "
             "so that this reflection hits the segment (y = −0.25) makes the image several "
             "times brighter and lights more of it.",
    "fig13": "Jitter of 160 ps (4.8 cm of OPL, comparable to λ = 6 cm) attenuates and blurs "
             "the phasor field but keeps the shape; 5e5 photons add little, 5e4 photons a "
             "visible speckle. The noise error grows by √10 from 5e5 to 5e4 photons, as "
             "Poisson statistics predict.",
    "fig14": "Illuminating all 128 points brings out the ear and the head, which a single "
             "laser spot at the wall centre leaves dim (their normals miss the directions that "
             "one spot lights).",
}


def _findings_fig4(n: dict) -> str:
    f, e, snr, rr = (n["fwhm_envelope_m"], n["energy_within_2cm"], n["snr"], n["ridge_rms_m"])
    lap, log_, ph = list(f)
    widest = max(f, key=f.get)
    word = "*widest*" if widest == ph else ("narrower than the " + widest)
    return (
        "As in the paper's picture, the 3×3 Laplacian leaves a low-contrast image with ringing "
        "arcs and the phasor filter a clean line on a black background. But measured fairly — "
        "every filter's line as an *envelope* (phasor |field|; the analytic-signal magnitude of "
        "the signed Laplacian / LoG sections), the measure of sharpness being the width of that "
        f"line-spread profile — the phasor line is the {word}: envelope FWHM "
        f"{f[ph] * 1e3:.1f} mm (predicted 2.355 σ / ⟨|∂τ/∂u|⟩ = "
        f"{n['phasor_envelope_fwhm_predicted_m'] * 1e3:.0f} mm from its σ = 3 cm pulse) vs "
        f"{f[log_] * 1e3:.1f} mm for the LoG (σ = 1.5 px = 5.9 mm) and {f[lap] * 1e3:.1f} mm "
        f"for the noise-dominated Laplacian. Energy within 2 cm: LoG {e[log_]:.2f}, phasor "
        f"{e[ph]:.2f}, Laplacian {e[lap]:.2f}; the line's signal-to-background ratio: LoG "
        f"{snr[log_]:.1f}, phasor {snr[ph]:.1f}, Laplacian {snr[lap]:.1f} (the background is "
        f"deterministic backprojection artefacts); ridge RMS: phasor {rr[ph] * 1e3:.1f} mm, LoG "
        f"{rr[log_] * 1e3:.1f} mm, Laplacian {rr[lap] * 1e3:.1f} mm. The checks below say which "
        "of the paper's comparisons hold at this noise: **'the phasor filter gives the sharpest "
        "image' is tested against the Laplacian and against the LoG separately; the displayed "
        "contrast (Flatland shows the signed LoG min–max, on a mid-grey background) is "
        "display-only.**")


def _findings_fig7(n: dict) -> str:
    c = n["peaks_along_y0"].get("Confocal camera", [])
    sec = [(x, v) for x, v in c[1:] if x < 0.2]
    copy = (f" (x = {sec[0][0]:.2f} m at {sec[0][1] * 100:.2g} % of the peak, log panel)"
            if sec else "")
    return ("The confocal camera focuses on the segment (x = 0.4 m); its wall–segment "
            f"inter-reflections appear as fainter copies 0.8 m further back each{copy}. The "
            "time-gated camera at t = 0 focuses the laser spot mirrored by the segment "
            "(x = −0.4 m), the 'infinity mirror' source.")


def _findings_fig8(n: dict) -> str:
    lam = "4 cm"
    ebd, ps, sp, mv = (n["energy_by_distance_from_geometry"], n["energy_per_segment"],
                       n["specular_configurations"], n["mirror_variant"])
    within = {k: ebd["0-1 cm"][k] + ebd["1-2 cm"][k] for k in ("3rd", "4th")}
    mu = n["energy_on_mirror_images_union"]
    r4 = {k: v["4th"] / max(v["3rd"], 1e-30) for k, v in mu.items()}
    far = [k for k in r4 if k != "beyond 2 cm"]
    far = far[0] if far else "beyond 2 cm"
    cse = sp["cross_segment_image_energy"]
    gd = sp["groove_image_depth_behind_segment_line_m"] or [float("nan")] * 2
    ea = mv["energy_at_mirror_image"]
    return (
        "**In the paper's configuration (diffuse Z, 1.54 cm facets) the 4th bounce does "
        f"not image a mirror reflection of the object.** {within['4th']:.0%} of its energy lies "
        f"within 2 cm of the faceted geometry (3rd bounce: {within['3rd']:.0%}): on the vertical "
        f"segment ({ps['vertical']['on_2cm']['4th']:.0%}) and the upper one "
        f"({ps['upper']['on_2cm']['4th']:.0%}), shifted "
        f"{-ps['vertical']['offset_toward_wall_m']['4th'] * 1e3:.0f} mm (vertical) and "
        f"{-ps['upper']['offset_toward_wall_m']['4th'] * 1e3:.0f} mm (upper) behind the surface "
        "(energy-weighted, within 3 cm), i.e. the inter-reflections inside the V-grooves and "
        "across the corner, imaged at their last scatterer. Specular paths l → A → B* → s "
        f"between the three segments' lines: {sp['valid_between_segment_lines']} of "
        f"{sp['tested_triples_lines']:,} tested (A, B, SPAD) triples (visibility and lit sides "
        "included). At the mirror images of the segments about each other, farther than "
        f"λ = {lam} from the geometry, the 4th-bounce energy is {r4[far]:.2g} × the 3rd-bounce "
        f"image's at the same voxels (counted from 2 cm: {r4.get('beyond 2 cm', float('nan')):.2g}"
        " ×). The facets do create specular paths: "
        f"{sp['facet_share_adjacent_facets_same_groove']:.0%} inside one groove, where the "
        "mirror image of a facet about its neighbour is the facet continued "
        f"{gd[0] * 100:.1f}–{gd[1] * 100:.1f} cm behind the segment, and "
        f"{sp['facet_share_between_segments']:.0%} between segments, whose 4th-bounce energy "
        f"is {cse['4th'] / max(cse['3rd'], 1e-30):.2g} × the 3rd bounce's there. "
        "**Variant (4th panel, not in the paper):** the same 4th-bounce configuration plus one "
        "flat Mirror on a line through the laser spot (so |x_l − A| = |x_l − A'| and the "
        "confocal camera times the mirror world exactly). Its 4th-bounce image peaks "
        f"{mv['peak_distance_to_mirror_image_m'] * 1e3:.1f} mm from the analytic mirror image of "
        f"the Z and puts {ea['variant']:.0%} of its energy within 2 cm of it (paper's "
        f"configuration: {ea['paper 4th']:.2%}): the mechanism behind the paper's statement needs "
        "a specular second scatterer whose specular point is seen from the aperture.")


#: findings whose numbers come from the run itself (res.numbers), never typed in
FINDINGS_FROM_NUMBERS: Dict[str, Callable[[dict], str]] = {
    "fig4": _findings_fig4, "fig7": _findings_fig7, "fig8": _findings_fig8}


def findings_markdown(key: str, numbers: Optional[dict] = None) -> str:
    """The per-figure findings paragraph of the gallery; for the figures of
    FINDINGS_FROM_NUMBERS every number is formatted from ``numbers`` (this run's)."""
    if key in FINDINGS_FROM_NUMBERS:
        if numbers is None:
            return ""
        try:
            return f"**Result.** {FINDINGS_FROM_NUMBERS[key](numbers)}"
        except (KeyError, IndexError, TypeError, ValueError) as e:
            return f"**Result.** (findings text unavailable: {type(e).__name__} {e})"
    return f"**Result.** {FINDINGS[key]}" if key in FINDINGS else ""


DIFFERENCES = """\
## What refnlos does differently from Flatland

- **Normalised H.** Flatland's histogram is a raw sum of deposits (no 1/N), so its brightness
  scales with the sample count and the batch size. refnlos divides by the paths traced per laser
  spot: H estimates ∫_bin L_o(x_s → x_s0, t) dt for a unit-power laser (REFERENCE §2), the same
  number at any sample count (the `--samples-scale` previews have the same H as the full run, only
  noisier).
- **Estimator.** Flatland deposits path vertices that land within r = 3.5 mm of a SPAD (vicinity
  estimator, biased by O(r)). The gallery uses the loader's default, refnlos's unbiased `connect`
  estimator (every hidden-scene vertex connected to every SPAD with a visibility test), which
  agrees with the vicinity estimator in expectation (tests/transport) at much lower variance.
- **Rough-mirror relay wall (Fig. 12).** Flatland's wall pdf hard-codes the roughness σ = 0.5 and
  evaluates it at the wrong angle, so its 'σ = 0.2' and 'σ = 0.4' walls are not the walls the
  configuration names. refnlos uses the configured roughness (`wall_roughness` 0.2 / 0.4) in its
  microfacet BSDF (refnlos/transport/microfacet.py, reciprocity and energy tests in
  tests/transport), for the laser → wall → scene and the scene → wall → sensor bounces alike.
- **Rough and mirror materials (Figs. 10, 11).** Tantalum's rough mirror has no masking and no
  D/pdf weight; refnlos's is white-furnace tested (REFERENCE §3).
- **Jitter (Fig. 13).** Flatland's noise script labels a FWHM of 0.05 m as "50 ps" (0.05 m of OPL
  is 167 ps), uses a Gaussian twice as wide as its label and a circular FFT convolution. refnlos
  takes the FWHM in ps (160 ps = 4.80 cm of OPL here), builds a bin-integrated Gaussian of that
  FWHM and convolves linearly (light pushed past the window is lost).
- **Exhaustive capture (Fig. 14).** Flatland's configurations know only the Non-confocal and
  Confocal methods; refnlos renders H[l, s, t] for 128 × 128 (laser, SPAD) pairs and the confocal camera sums the full
  ellipsoidal backprojection over all pairs.
"""


def count_states(results: List[FigureResult]) -> Dict[str, int]:
    """Checks per state (holds / refuted / display-only) and those not in their expected
    state."""
    cs = [c for r in results for c in r.checks]
    out = {st: sum(c.state == st for c in cs) for st in (HOLDS, REFUTED, DISPLAY)}
    out["unexpected"] = sum(not c.as_expected for c in cs)
    out["total"] = len(cs)
    return out


def write_readme(results: List[FigureResult], out: Path, scale: float, total_s: float,
                 figures_run: List[str], stamp: str = "git unknown (uncommitted)") -> None:
    dirty = "uncommitted" in stamp
    head = [
        f"# Looking Around Flatland, reproduced with refnlos ({stamp})",
        "",
        "Every panel is rendered and reconstructed from the paper's own Flatland configuration "
        "(`data/flatland/article_scenes/<fig>/<name>.json`, loaded with `refnlos.load_scene`) with "
        "exactly its capture and reconstruction blocks; Figs. 13–14 are the supplementary "
        "experiments. Regenerate with",
        "",
        "    flock /tmp/refnlos-heavy.lock python3 -m refnlos paper -o docs/paper"
        + ("" if scale == 1.0 else f" --samples-scale {scale:g}"),
        "",
        f"Samples scale: **{scale:g}** (× every configuration's sample count"
        + ("; the full counts" if scale == 1.0 else "") + "). "
        f"Total run time: **{total_s / 60:.1f} min** for {', '.join(figures_run)} on "
        f"{os.cpu_count()} CPU cores (LLVM backend). "
        "Render times are the engine's wall time; a capture shared by several panels (identical "
        "capture block, the loader gives every configuration seed 0) is rendered once.",
        "",
        "The float data (`<fig>/<fig>.npz`: the float32 reconstructions, voxel centres and H of "
        "each distinct capture) are not committed (tens of MB); the command above reproduces "
        "them bit for bit on the same backend. `metrics.json` holds every number below.",
        "",
    ]
    n = count_states(results)
    noisy = sorted({r.spec.key for r in results for c in r.checks if c.spread is not None})
    head += [f"Quantitative checks ({n['total']}): **{n[HOLDS]} hold, {n[REFUTED]} refuted, "
             f"{n[DISPLAY]} display-only**"
             + (f"; **{n['unexpected']} not in the state this reproduction expects**"
                if n["unexpected"] else "") + ". A claim *holds* when its value is beyond the "
             "threshold by more than its noise margin, *refuted* otherwise (the numbers are in "
             "each line); display-only checks describe the displayed picture and count as "
             "neither. " + (f"Noise margins: {NOISE_K:g} × the seed-to-seed standard deviation "
                            f"of the check's value over {NOISE_SEEDS} renders (the "
                            f"configuration's seed and {NOISE_SEEDS - 1} more) for "
                            f"{', '.join(noisy)}; the other figures' values are far from "
                            "their thresholds and carry no margin." if noisy else
                            "No noise margins in this run (seed reruns not done)."), ""]
    body = [figure_markdown(r) for r in results]
    if dirty:
        body = [b.replace("![fig", "![(uncommitted code) fig") for b in body]
    (out / "README.md").write_text("\n".join(head + body + [DIFFERENCES]), encoding="utf-8")


def noise_margins(res: FigureResult, runner: Runner, n_seeds: int = NOISE_SEEDS) -> None:
    """Re-run figure ``res`` with seeds 1 … n_seeds − 1 (same samples) and set each claim's
    ``spread`` (sample std of its value over the n_seeds renders, the gallery's included) and
    ``margin`` = NOISE_K × spread."""
    vals = {c.name: [c.value] for c in res.checks if c.kind != "display"}
    for sd in range(1, n_seeds):
        runner.log(f"  noise margin: {res.spec.key} with seed {sd}")
        r = run_figure(res.spec.key, Runner(runner.scale, runner.resolution, runner.log,
                                            seed=sd))
        for c in r.checks:
            if c.name in vals:
                vals[c.name].append(c.value)
    for c in res.checks:
        v = np.asarray(vals.get(c.name, []), float)
        if len(v) > 1 and np.all(np.isfinite(v)):
            c.spread = float(v.std(ddof=1))
            c.margin = NOISE_K * c.spread
            c.n_seeds = len(v)


def main(figures: Optional[List[str]] = None, output: str = "docs/paper",
         samples_scale: float = 1.0, noise_seeds: int = NOISE_SEEDS) -> int:
    """Run the figures (all when None), write the gallery to ``output``; exit status 0 when every
    check is in its expected state (holds, or refuted where this reproduction established that
    the paper's statement does not hold), 1 otherwise. ``noise_seeds``: renders per figure of
    NOISE_FIGURES for the noise margins (1: none). Writing ``docs/paper`` itself needs a clean
    tree (:mod:`validation.provenance`)."""
    if not (samples_scale > 0 and math.isfinite(samples_scale)):
        print(f"--samples-scale: {samples_scale!r} must be a positive number", file=sys.stderr)
        return 2
    keys = list(FIGURES) if not figures else list(figures)
    bad = [k for k in keys if k not in FIGURES]
    if bad:
        print(f"--figure: {bad[0]!r} is not one of {', '.join(FIGURES)}", file=sys.stderr)
        return 2
    if not ARTICLE_DIR.is_dir():
        print(f"paper: the Flatland configurations are missing: {ARTICLE_DIR} (set "
              "REFNLOS_FLATLAND_DATA to the folder holding article_scenes/)", file=sys.stderr)
        return 2
    from . import provenance as P

    out = Path(output)
    committed = out.resolve() == (P.ROOT / "docs" / "paper").resolve()
    stamp = P.require_clean("docs/paper/README.md", allow_dirty=not committed)
    out.mkdir(parents=True, exist_ok=True)
    runner = Runner(samples_scale)
    results = []
    t0 = time.perf_counter()
    metrics_path = out / "metrics.json"
    metrics = {}
    if figures and metrics_path.exists():
        try:
            metrics = json.loads(metrics_path.read_text())
        except ValueError:
            metrics = {}
    for k in keys:
        print(f"{k}: {FIGURES[k].title}", flush=True)
        res = run_figure(k, runner)
        if noise_seeds > 1 and k in NOISE_FIGURES:
            noise_margins(res, runner, noise_seeds)
        d = out / k
        d.mkdir(exist_ok=True)
        write_figure_png(res, d / f"{k}.png")
        write_setup_png(res, d / f"{k}_setup.png")
        write_npz(res, d / f"{k}.npz")
        for c in res.checks:
            print("  " + c.line(), flush=True)
        print(f"  {res.wall_s:.1f} s", flush=True)
        metrics[k] = dict(numbers=_jsonable(res.numbers), wall_s=round(res.wall_s, 2),
                          samples_scale=samples_scale,
                          checks=[dict(name=c.name, value=_jsonable(c.value), op=c.op,
                                       threshold=c.threshold, state=c.state, kind=c.kind,
                                       expect=c.expect, margin=_jsonable(c.margin),
                                       spread=_jsonable(c.spread), n_seeds=c.n_seeds,
                                       as_expected=c.as_expected)
                                  for c in res.checks])
        results.append(res)
        # drop the big captures of finished figures (the exhaustive H is 218 MB)
        res.captures = {kk: (s, c if c.mode != "exhaustive" else c.replace(
            H=c.H[len(c.laser_points) // 2: len(c.laser_points) // 2 + 1],
            laser_points=c.laser_points[len(c.laser_points) // 2:][:1],
            laser_normals=c.laser_normals[:1])) for kk, (s, c) in res.captures.items()}
    total = time.perf_counter() - t0
    metrics_path.write_text(json.dumps(metrics, indent=1, ensure_ascii=False))
    write_readme(results, out, samples_scale, total, keys, stamp=stamp)
    n = count_states(results)
    print(f"paper: {total / 60:.1f} min; {n[HOLDS]} hold, {n[REFUTED]} refuted, {n[DISPLAY]} "
          f"display-only, {n['unexpected']} unexpected; gallery in {out}", flush=True)
    return 0 if n["unexpected"] == 0 else 1


__all__ = ["main", "run_figure", "Runner", "FIGURES", "Check", "FigureResult", "write_figure_png",
           "write_setup_png", "write_npz", "display_contrast",
           "distance_map", "band_energy_fraction", "localisation_gain", "facet_modulation",
           "segment_visibility", "normal_hits_aperture", "profile_across", "fwhm",
           "profile_peaks", "relative_field_error", "bunny_feature_contrast", "scene_segments",
           "mirror_points", "legs_blocked", "sample_segments", "specular_paths", "line_sharpness",
           "laser_spot", "fig8_mirror_segment", "fig8_mirror_scene"]
