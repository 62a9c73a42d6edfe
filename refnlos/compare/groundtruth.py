"""Ground truth of a hidden scene on a reconstruction grid.

For a scene's hidden geometry (segments; circles and polygons flattened by
:func:`refnlos.scene.geometry.flatten_scene`) and a voxel grid:

- ``distance_m[iy, ix]``: exact Euclidean distance from the voxel centre (x_m[ix], y_m[iy]) to
  the nearest hidden segment, d(v) = min_k min_{t∈[0,1]} |v − (a_k + t (b_k − a_k))|.
- surface samples ``points`` (m, 2): the segments sampled at a spacing ``ds`` ≤ h/4 (h the
  smaller voxel side), at the centres of equal sub-intervals.
- ``visible`` (m,): a sample p is *visible* when a third-bounce path laser spot → p → SPAD
  exists with both legs unoccluded by the hidden geometry: for a ``confocal`` capture some SPAD
  x_s sees p (x_s → p → x_s); for ``single`` / ``exhaustive`` some laser spot and some SPAD see
  p. A leg is occluded when it crosses another hidden segment strictly between its end points
  (its own segment excluded).
- ``visible_distance_m[iy, ix]``: distance from the voxel centre to the nearest visible sample
  (error ≤ ds/2 ≤ h/8 from the sampling); +inf where nothing is visible.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, Optional

import numpy as np


@dataclass
class GroundTruth:
    """The rasterised hidden geometry (module docstring for the definitions).

    Attributes
    ----------
    x_m, y_m : (nx,), (ny,) voxel centres (metres).
    distance_m : (ny, nx) distance to the nearest hidden surface (metres).
    visible_distance_m : (ny, nx) distance to the nearest visible surface sample (metres).
    points : (m, 2) surface samples (metres); ``visible`` (m,) bool.
    sample_spacing_m : spacing ds of the samples (metres).
    info : family information (e.g. ``targets`` of a resolution target).
    """

    x_m: np.ndarray
    y_m: np.ndarray
    distance_m: np.ndarray
    visible_distance_m: np.ndarray
    points: np.ndarray
    visible: np.ndarray
    sample_spacing_m: float
    info: Dict = field(default_factory=dict)

    @property
    def voxel_m(self) -> float:
        """The larger voxel side h (metres)."""
        return float(max(_step(self.x_m), _step(self.y_m)))

    @property
    def visible_points(self) -> np.ndarray:
        return self.points[self.visible]


def _step(a):
    return float(a[1] - a[0]) if len(a) > 1 else math.inf


def point_segment_distance(points: np.ndarray, p0: np.ndarray, p1: np.ndarray,
                           chunk: int = 1 << 22) -> np.ndarray:
    """(n,) distance from each of ``points`` (n, 2) to the nearest segment p0[k]–p1[k]."""
    points = np.asarray(points, float).reshape(-1, 2)
    out = np.full(len(points), np.inf)
    if len(p0) == 0:
        return out
    d = p1 - p0
    dd = np.maximum((d * d).sum(1), 1e-300)
    step = max(1, chunk // max(len(p0), 1))
    for i in range(0, len(points), step):
        q = points[i:i + step, None, :] - p0[None, :, :]
        t = np.clip((q * d[None]).sum(-1) / dd[None], 0.0, 1.0)
        r = q - t[..., None] * d[None]
        out[i:i + step] = np.sqrt((r * r).sum(-1).min(1))
    return out


def sample_segments(p0: np.ndarray, p1: np.ndarray, spacing_m: float):
    """Samples at the centres of ceil(L/ds) equal parts of each segment: (points, seg index)."""
    pts, idx = [], []
    for k, (a, b) in enumerate(zip(p0, p1)):
        n = max(1, int(math.ceil(np.linalg.norm(b - a) / spacing_m)))
        t = (np.arange(n) + 0.5) / n
        pts.append(a[None] + t[:, None] * (b - a)[None])
        idx.append(np.full(n, k))
    if not pts:
        return np.zeros((0, 2)), np.zeros(0, int)
    return np.concatenate(pts), np.concatenate(idx)


def unoccluded(points: np.ndarray, own: np.ndarray, sources: np.ndarray, p0: np.ndarray,
               p1: np.ndarray, eps: float = 1e-9, chunk: int = 1 << 22) -> np.ndarray:
    """(n, q) bool: the segment points[i] → sources[j] crosses no segment k ≠ own[i] strictly
    inside (parameters in (eps, 1 − eps) on both)."""
    n, q, m = len(points), len(sources), len(p0)
    out = np.ones((n, q), bool)
    if m == 0 or n == 0:
        return out
    e = p1 - p0                                                  # (m, 2)
    step = max(1, chunk // max(q * m, 1))
    for i in range(0, n, step):
        P = points[i:i + step]                                   # (b, 2)
        r = sources[None, :, :] - P[:, None, :]                  # (b, q, 2)
        w = p0[None, None, :, :] - P[:, None, None, :]           # (b, 1, m, 2)
        den = r[..., None, 0] * e[None, None, :, 1] - r[..., None, 1] * e[None, None, :, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (w[..., 0] * e[None, None, :, 1] - w[..., 1] * e[None, None, :, 0]) / den
            u = (w[..., 0] * r[..., None, 1] - w[..., 1] * r[..., None, 0]) / den
        hit = (np.abs(den) > 1e-15) & (t > eps) & (t < 1 - eps) & (u > eps) & (u < 1 - eps)
        hit &= own[i:i + step, None, None] != np.arange(m)[None, None, :]
        out[i:i + step] = ~hit.any(-1)
    return out


def ground_truth(scene, x_m: np.ndarray, y_m: np.ndarray, mode: Optional[str] = None,
                 info: Optional[dict] = None) -> GroundTruth:
    """The :class:`GroundTruth` of ``scene``'s hidden geometry on the voxel centres
    (``x_m``, ``y_m``) for a capture of ``mode`` (default: the scene's capture mode)."""
    from ..scene.geometry import flatten_scene

    x_m = np.asarray(x_m, float)
    y_m = np.asarray(y_m, float)
    soup = flatten_scene(scene)
    p0, p1 = np.asarray(soup.p0, float), np.asarray(soup.p1, float)
    X, Y = np.meshgrid(x_m, y_m)
    vox = np.stack([X.ravel(), Y.ravel()], 1)
    dist = point_segment_distance(vox, p0, p1).reshape(len(y_m), len(x_m))
    h = min(_step(x_m), _step(y_m))
    ds = h / 4 if math.isfinite(h) else 0.01
    pts, own = sample_segments(p0, p1, ds)
    mode = mode or scene.capture.mode
    spads = np.asarray(scene.spads.positions(), float)
    if mode == "confocal":
        vis = unoccluded(pts, own, spads, p0, p1).any(1)
    else:
        if mode == "exhaustive":
            lasers = np.asarray(scene.capture.laser_points or scene.spads.positions(), float)
        else:
            lasers = np.asarray([scene.laser.target], float)
        vis = unoccluded(pts, own, lasers, p0, p1).any(1) & \
            unoccluded(pts, own, spads, p0, p1).any(1)
    if vis.any():
        from scipy.spatial import cKDTree

        vdist = cKDTree(pts[vis]).query(vox)[0].reshape(dist.shape)
    else:
        vdist = np.full(dist.shape, np.inf)
    return GroundTruth(x_m, y_m, dist, vdist, pts, vis, float(ds), dict(info or {}))
