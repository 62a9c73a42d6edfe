"""Image-quality metrics of a reconstruction against the :class:`GroundTruth` (plain NumPy).

Notation: image I[iy, ix] on the voxel centres v; I⁺ = max(I, 0) / max(I⁺) (signed images, e.g.
the Laplacian filter's, keep their positive lobe; an all-zero image detects nothing). d(v) is the
distance to the nearest hidden surface, d_vis(v) the distance to the nearest *visible* surface
sample, S_vis the visible surface samples, τ the detection ``threshold`` (default 0.5) and δ the
``tolerance_m`` (default 2 voxels).

Detected points D (``detector``):
  ``threshold``: voxels with I⁺ ≥ τ;
  ``ridge``: voxels with I⁺ ≥ τ that are a maximum along at least one of the four grid directions
  (horizontal, vertical, two diagonals), I⁺(v) ≥ I⁺(v ± e) with at least one strict inequality
  (non-maximum suppression; a plateau along a direction is no maximum along it).

Metrics (units in the names; NaN when undefined, e.g. no detection):
  localisation_mean_m  = mean_{v∈D} d(v)
  localisation_p95_m   = 95th percentile_{v∈D} d(v)
  completeness         = |{s ∈ S_vis : min_{v∈D} |s − v| ≤ δ}| / |S_vis|
  chamfer_m            = ½ (mean_{v∈D} d_vis(v) + mean_{s∈S_vis} min_{v∈D} |s − v|)
  sbr                  = mean(I⁺ | d_vis ≤ δ) / mean(I⁺ | d > 2δ)   (signal-to-background; +inf
                         when the background is exactly 0)
  energy_near          = Σ_{d_vis ≤ δ} I⁺ / Σ I⁺
  two_point_contrast   = 1 − m / min(a, b) on resolution targets: the profile of I⁺ along the
                         segment joining the two patch centres c₁ → c₂ (bilinear, 201 samples),
                         a, b its maxima over the first and last quarter, m its minimum over the
                         middle half; clipped to [0, 1]. The pair is *resolved* when the
                         contrast ≥ ``resolution_dip`` (default 0.2, i.e. a 20 % dip, between
                         Sparrow's 0 and Rayleigh's 26 %).
  runtime_s, peak_memory_mib: wall time of the method call and the peak growth of the worker's
                         resident set during it (sampled every 1 ms, Dr.Jit buffers included;
                         memory the process had already reserved is not counted again),
                         measured by the executor.

A perfect image (I = 1 on the voxels with d ≤ h/2, h the voxel side) scores localisation ≤ h/2,
completeness 1, energy_near 1 and sbr = +inf; an image shifted by s scores localisation ≈ s;
uniform noise scores localisation ≈ the mean of d over the grid, energy_near ≈ the area fraction
of the band d_vis ≤ δ and sbr ≈ 1 (tests/compare/test_metrics.py).
"""
from __future__ import annotations

import math
from typing import Dict, Optional, Sequence

import numpy as np

IMAGE_METRICS = ("localisation_mean_m", "localisation_p95_m", "completeness", "chamfer_m",
                 "sbr", "energy_near", "two_point_contrast")
COST_METRICS = ("runtime_s", "peak_memory_mib")
ALL_METRICS = IMAGE_METRICS + COST_METRICS
#: Metrics that need a ground truth (all image metrics); imported captures without one get none.
NEEDS_GROUND_TRUTH = IMAGE_METRICS
DETECTORS = ("threshold", "ridge")
UNITS = {"localisation_mean_m": "m", "localisation_p95_m": "m", "completeness": "1",
         "chamfer_m": "m", "sbr": "1", "energy_near": "1", "two_point_contrast": "1",
         "runtime_s": "s", "peak_memory_mib": "MiB"}
#: Whether a larger value is better (for the report's rankings).
HIGHER_IS_BETTER = {"localisation_mean_m": False, "localisation_p95_m": False,
                    "completeness": True, "chamfer_m": False, "sbr": True, "energy_near": True,
                    "two_point_contrast": True, "runtime_s": False, "peak_memory_mib": False}


def normalise(image: np.ndarray) -> np.ndarray:
    """I⁺ = max(I, 0) / max(I⁺) (zeros when the image has no positive value; NaN → 0)."""
    img = np.nan_to_num(np.asarray(image, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    img = np.maximum(img, 0.0)
    m = img.max() if img.size else 0.0
    return img / m if m > 0 else np.zeros_like(img)


def detect(image: np.ndarray, threshold: float = 0.5, detector: str = "threshold"
           ) -> np.ndarray:
    """(ny, nx) bool mask of the detected voxels (module docstring)."""
    if detector not in DETECTORS:
        raise ValueError(f"detector: {detector!r} is not one of {DETECTORS}")
    if not (0 < threshold <= 1):
        raise ValueError(f"threshold: {threshold!r} must be in (0, 1] (fraction of the maximum)")
    I = normalise(image)
    mask = I >= threshold
    if I.max() <= 0:
        return np.zeros_like(mask)
    if detector == "ridge":
        P = np.pad(I, 1, mode="constant", constant_values=-np.inf)
        c = P[1:-1, 1:-1]
        ridge = np.zeros_like(mask)
        for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
            a = P[1 + dy:P.shape[0] - 1 + dy, 1 + dx:P.shape[1] - 1 + dx]
            b = P[1 - dy:P.shape[0] - 1 - dy, 1 - dx:P.shape[1] - 1 - dx]
            ridge |= (c >= a) & (c >= b) & ((c > a) | (c > b))
        mask &= ridge
    return mask


def _profile(I, x_m, y_m, c1, c2, n=201):
    from scipy.ndimage import map_coordinates

    t = np.linspace(0.0, 1.0, n)
    pts = np.asarray(c1)[None] + t[:, None] * (np.asarray(c2) - np.asarray(c1))[None]
    fx = (pts[:, 0] - x_m[0]) / (x_m[1] - x_m[0])
    fy = (pts[:, 1] - y_m[0]) / (y_m[1] - y_m[0])
    return map_coordinates(I, [fy, fx], order=1, mode="constant", cval=0.0)


def two_point_contrast(image: np.ndarray, x_m, y_m, c1: Sequence[float],
                       c2: Sequence[float]) -> float:
    """1 − m / min(a, b) along c₁ → c₂ (module docstring); NaN when a or b is 0."""
    p = _profile(normalise(image), np.asarray(x_m), np.asarray(y_m), c1, c2)
    n = len(p)
    a, b = p[: n // 4 + 1].max(), p[-(n // 4 + 1):].max()
    m = p[n // 4: n - n // 4].min()
    lo = min(a, b)
    if not lo > 0:
        return float("nan")
    return float(np.clip(1.0 - m / lo, 0.0, 1.0))


def score(image: np.ndarray, gt, *, threshold: float = 0.5, detector: str = "threshold",
          tolerance_m: Optional[float] = None,
          metrics: Sequence[str] = IMAGE_METRICS) -> Dict[str, float]:
    """The image metrics of ``image`` (ny, nx, on the ground truth's grid) against ``gt``.

    Parameters
    ----------
    image : (ny, nx) reconstruction on the voxel centres ``gt.x_m``, ``gt.y_m``.
    gt : :class:`refnlos.compare.groundtruth.GroundTruth`.
    threshold, detector : detection of surface points (module docstring).
    tolerance_m : δ (metres); default 2 voxels.
    metrics : which of :data:`IMAGE_METRICS` to compute.

    Returns
    -------
    dict metric name → value (units in :data:`UNITS`).
    """
    image = np.asarray(image)
    if image.shape != gt.distance_m.shape:
        raise ValueError(f"image: shape {image.shape} does not match the ground truth grid "
                         f"{gt.distance_m.shape} (ny, nx)")
    unknown = [m for m in metrics if m not in IMAGE_METRICS]
    if unknown:
        raise ValueError(f"metrics: {unknown} are not image metrics {IMAGE_METRICS}")
    tol = 2.0 * gt.voxel_m if tolerance_m is None else float(tolerance_m)
    I = normalise(image)
    D = detect(image, threshold, detector)
    X, Y = np.meshgrid(gt.x_m, gt.y_m)
    det_pts = np.stack([X[D], Y[D]], 1)
    vis = gt.visible_points
    out: Dict[str, float] = {}
    nan = float("nan")
    d_det = gt.distance_m[D]
    if "localisation_mean_m" in metrics:
        out["localisation_mean_m"] = float(d_det.mean()) if d_det.size else nan
    if "localisation_p95_m" in metrics:
        out["localisation_p95_m"] = float(np.percentile(d_det, 95)) if d_det.size else nan
    s_to_d = None
    if len(vis) and len(det_pts):
        from scipy.spatial import cKDTree

        s_to_d = cKDTree(det_pts).query(vis)[0]
    if "completeness" in metrics:
        out["completeness"] = (float((s_to_d <= tol).mean()) if s_to_d is not None else
                               (0.0 if len(vis) else nan))
    if "chamfer_m" in metrics:
        out["chamfer_m"] = (float(0.5 * (gt.visible_distance_m[D].mean() + s_to_d.mean()))
                            if s_to_d is not None else nan)
    near = gt.visible_distance_m <= tol
    far = gt.distance_m > 2 * tol
    if "sbr" in metrics:
        if near.any() and far.any():
            sig, bg = I[near].mean(), I[far].mean()
            out["sbr"] = float(sig / bg) if bg > 0 else (math.inf if sig > 0 else nan)
        else:
            out["sbr"] = nan
    if "energy_near" in metrics:
        tot = I.sum()
        out["energy_near"] = float(I[near].sum() / tot) if tot > 0 else nan
    if "two_point_contrast" in metrics:
        targets = gt.info.get("targets")
        out["two_point_contrast"] = (two_point_contrast(image, gt.x_m, gt.y_m, *targets)
                                     if targets else nan)
    return out


def resolved(contrast: float, resolution_dip: float = 0.2) -> bool:
    """Whether a two-point contrast counts as resolved (contrast ≥ ``resolution_dip``)."""
    return bool(np.isfinite(contrast) and contrast >= resolution_dip)
