"""The result of a reconstruction, and the voxel grid it lives on.

Conventions (REFERENCE §5): ``image[iy, ix]`` is the voxel centred at ``(x_m[ix], y_m[iy])``; y
increases with ``iy`` (display with ``origin="lower"``). Voxel centres of a grid of ``(nx, ny)``
voxels over the extent ``(x0, x1, y0, y1)`` metres are ``x0 + (ix + 0.5)·(x1 − x0)/nx`` and likewise
for y (Flatland's 910 × 512 grid over [−1.78, 1.78] × [−1, 1] by default).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, Optional, Tuple

import numpy as np

DEFAULT_RESOLUTION = (910, 512)
DEFAULT_EXTENT = (-1.78, 1.78, -1.0, 1.0)


@dataclass
class Reconstruction:
    """A reconstructed flatland image.

    Attributes
    ----------
    image : (ny, nx) float32. For the ``phasor`` and ``none`` filters the magnitude of the
        backprojected (complex) field; for ``laplacian`` and ``log`` the *signed* image-space
        filtered backprojection, oriented so that a point reflector gives a positive peak
        (Flatland displays it normalised between its minimum and maximum).
    phase : (ny, nx) float32 phase (radians) of the complex image, or None for real images.
    complex_image : (ny, nx) complex64 field before the magnitude (phasor filter only), or None.
    x_m : (nx,) voxel centres along x (metres).
    y_m : (ny,) voxel centres along y (metres).
    camera : camera model (``confocal``, ``time-gated``, ``steady-state``) or method name for the
        wave-based solvers (``rsd``, ``fk``, ``lct``).
    filter : ``none``, ``phasor``, ``laplacian`` or ``log``.
    params : every setting that produced the image, units in the names.
    """

    image: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    camera: str
    filter: str
    phase: Optional[np.ndarray] = None
    complex_image: Optional[np.ndarray] = None
    params: Dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        self.image = np.asarray(self.image, dtype=np.float32)
        self.x_m = np.asarray(self.x_m, dtype=np.float64)
        self.y_m = np.asarray(self.y_m, dtype=np.float64)
        if self.image.shape != (len(self.y_m), len(self.x_m)):
            raise ValueError(f"Reconstruction.image: shape {self.image.shape} does not match "
                             f"(len(y_m), len(x_m)) = {(len(self.y_m), len(self.x_m))}")

    @property
    def extent(self) -> Tuple[float, float, float, float]:
        """(left, right, bottom, top) voxel *edges*, for ``imshow(..., origin="lower")``."""
        return _edges_extent(self.x_m, self.y_m)

    def peak(self) -> Tuple[float, float]:
        """(x, y) metres of the brightest voxel."""
        iy, ix = np.unravel_index(int(np.argmax(self.image)), self.image.shape)
        return float(self.x_m[ix]), float(self.y_m[iy])

    def normalized(self) -> np.ndarray:
        """The image divided by its maximum (Flatland's display normalisation)."""
        m = float(np.max(np.abs(self.image)))
        return self.image / m if m > 0 else self.image.copy()


@dataclass
class VideoReconstruction:
    """A time-gated video: one frame per gate time.

    Attributes
    ----------
    frames : (n_gates, ny, nx) float32 magnitudes.
    gate_times_m : (n_gates,) gate times t_g (OPL metres).
    x_m, y_m, camera, filter, params : as in :class:`Reconstruction`.
    """

    frames: np.ndarray
    gate_times_m: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    camera: str
    filter: str
    params: Dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        self.frames = np.asarray(self.frames, dtype=np.float32)
        self.gate_times_m = np.asarray(self.gate_times_m, dtype=np.float64).reshape(-1)
        if self.frames.shape != (len(self.gate_times_m), len(self.y_m), len(self.x_m)):
            raise ValueError(f"VideoReconstruction.frames: shape {self.frames.shape} does not "
                             "match (n_gates, ny, nx)")

    def frame(self, i: int) -> Reconstruction:
        return Reconstruction(self.frames[i], self.x_m, self.y_m, self.camera, self.filter,
                              params=dict(self.params, gate_time_m=float(self.gate_times_m[i])))

    @property
    def extent(self) -> Tuple[float, float, float, float]:
        return _edges_extent(self.x_m, self.y_m)


def _edges_extent(x_m, y_m):
    dx = (x_m[-1] - x_m[0]) / max(len(x_m) - 1, 1) if len(x_m) > 1 else 1.0
    dy = (y_m[-1] - y_m[0]) / max(len(y_m) - 1, 1) if len(y_m) > 1 else 1.0
    return (float(x_m[0] - dx / 2), float(x_m[-1] + dx / 2),
            float(y_m[0] - dy / 2), float(y_m[-1] + dy / 2))


def voxel_grid(resolution=DEFAULT_RESOLUTION, extent=DEFAULT_EXTENT):
    """Voxel centres ``(x_m, y_m)`` of a ``resolution = (nx, ny)`` grid over
    ``extent = (x0, x1, y0, y1)`` metres; validated."""
    try:
        nx, ny = (int(v) for v in resolution)
    except (TypeError, ValueError):
        raise ValueError(f"resolution: {resolution!r} must be a pair (nx, ny) of integers")
    if nx < 1 or ny < 1 or (nx, ny) != tuple(resolution):
        raise ValueError(f"resolution: {tuple(resolution)!r} must be two integers >= 1 "
                         "(e.g. (910, 512))")
    try:
        x0, x1, y0, y1 = (float(v) for v in extent)
    except (TypeError, ValueError):
        raise ValueError(f"extent: {extent!r} must be (x0, x1, y0, y1) in metres")
    if not all(np.isfinite([x0, x1, y0, y1])) or not (x1 > x0 and y1 > y0):
        raise ValueError(f"extent: {tuple(extent)!r} must be finite with x1 > x0 and y1 > y0")
    x_m = x0 + (np.arange(nx) + 0.5) * (x1 - x0) / nx
    y_m = y0 + (np.arange(ny) + 0.5) * (y1 - y0) / ny
    return x_m, y_m
