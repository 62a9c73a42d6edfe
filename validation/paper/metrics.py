"""Geometry helpers and image metrics of the figures (plain functions on arrays).

Part of :mod:`validation.paper` (split by concern from the former single module).
"""
from __future__ import annotations

import math
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from refnlos.imaging.metrics import fwhm

from .specs import BAND_M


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
    return {"fwhm_envelope_m": fwhm(env.mean(axis=1), x=u), "fwhm_signed_m": fwhm(sgn * prof, x=u),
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


