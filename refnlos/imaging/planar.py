"""Shared geometry for the wave-based solvers: a planar relay wall with evenly spaced SPADs.

Wall frame: lateral coordinate a along the wall tangent u, depth z ≥ 0 along the wall normal n
(pointing into the hidden scene); a voxel is x = o + a·u + z·n. The wave-based solvers need a
*vertical* wall (n = ±x, Flatland's x = 1.2 wall) so that their (depth, lateral) grid maps onto the
(x, y) image axes; other orientations raise a clear error.
"""
from __future__ import annotations

from typing import Optional

from dataclasses import dataclass

import numpy as np


@dataclass
class PlanarWall:
    order: np.ndarray      # SPAD indices sorted by lateral coordinate
    a_m: np.ndarray        # sorted lateral coordinates (= y for a vertical wall)
    spacing_m: float       # SPAD spacing
    wall_x_m: float        # x of the wall plane
    normal_x: float        # ±1: hidden side is x = wall_x + normal_x·z


def planar_wall(capture, rtol: float = 1e-3) -> PlanarWall:
    """Check that the SPADs lie on a vertical line, evenly spaced, and return the wall frame."""
    s = capture.spad_points
    if len(s) < 2:
        raise ValueError("capture.spad_points: the wave-based solvers need >= 2 SPADs")
    span = np.ptp(s, axis=0)
    if span[0] > rtol * max(span[1], 1e-12):
        raise ValueError(
            "capture.spad_points: the wave-based solvers (rsd, fk, lct) need SPADs on a vertical "
            f"relay wall (constant x); x varies by {span[0]:.3g} m. Use reconstruct() "
            "(backprojection) for other walls")
    order = np.argsort(s[:, 1])
    a = s[order, 1]
    d = np.diff(a)
    h = float(np.mean(d))
    if h <= 0 or np.max(np.abs(d - h)) > rtol * h + 1e-12:
        raise ValueError("capture.spad_points: the wave-based solvers need evenly spaced SPADs "
                         f"(spacings range {d.min():.4g}-{d.max():.4g} m)")
    nx = float(np.mean(capture.spad_normals[:, 0]))
    if abs(nx) < 0.5:
        raise ValueError("capture.spad_normals: expected normals along ±x for a vertical wall, "
                         f"got mean x-component {nx:.3g}")
    return PlanarWall(order, a, h, float(np.mean(s[:, 0])), float(np.sign(nx)))


def device_delays(capture, laser_delta: Optional[float] = None) -> np.ndarray:
    """κ_s per SPAD (in capture order): the recorded device distances, 0 if not first_and_last.
    Single: |s − x_s0| + δ|x_l − x_l0|; confocal: |s − x_s0| + δ|s − x_l0|."""
    laser_delta = capture.laser_delta if laser_delta is None else float(laser_delta)
    if not capture.first_and_last:
        return np.zeros(capture.n_spads)
    s = capture.spad_points
    d_s = np.linalg.norm(s - capture.sensor_origin, axis=1)
    if capture.mode == "confocal":
        return d_s + laser_delta * np.linalg.norm(s - capture.laser_origin, axis=1)
    if capture.mode == "single":
        return d_s + laser_delta * float(np.linalg.norm(capture.laser_points[0]
                                                        - capture.laser_origin))
    raise ValueError(f"capture.mode: {capture.mode!r}: this solver supports 'single' and "
                     "'confocal' captures")


def resample_rows(H: np.ndarray, t_start_m: float, delta_t_m: float,
                  t_query: np.ndarray) -> np.ndarray:
    """H[j] linearly interpolated (between bin centres) at OPLs t_query[j, :] (0 outside)."""
    n = H.shape[-1]
    centres = t_start_m + (np.arange(n) + 0.5) * delta_t_m
    out = np.empty(t_query.shape, dtype=np.float64)
    for j in range(H.shape[0]):
        out[j] = np.interp(t_query[j], centres, H[j].astype(np.float64), left=0.0, right=0.0)
    return out


def to_image(vol: np.ndarray, a_m: np.ndarray, z_m: np.ndarray, wall: PlanarWall):
    """(image[iy, ix], x_m, y_m) from a volume vol[lateral, depth] on (a_m, z_m)."""
    x = wall.wall_x_m + wall.normal_x * np.asarray(z_m)
    order = np.argsort(x)
    return np.asarray(vol)[:, order], x[order], np.asarray(a_m)
