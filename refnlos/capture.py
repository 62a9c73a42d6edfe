"""The capture result: the measurement H with everything needed to interpret it.

A :class:`Capture` is what the engine returns, what imaging consumes and what
:mod:`refnlos.io.hdf5` writes in tal's format. It holds NumPy arrays only (no drjit), so captures
from any source (tal files, other simulators, real data) can be imaged.

Normalisation (REFERENCE §2): H[..., n] = ∫_{bin n} L_o(x_s → x_s0, t) dt for a unit-power laser,
independent of the number of paths traced.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Dict

import numpy as np


@dataclass
class Capture:
    """A transient NLOS measurement.

    Attributes
    ----------
    H : float32 array. ``single`` and ``confocal``: shape (n_spads, n_bins) = H[s, t];
        ``exhaustive``: shape (n_lasers, n_spads, n_bins) = H[l, s, t]. (The tal file stores the
        time axis first; this object keeps it last.)
    mode : ``"single"``, ``"confocal"`` or ``"exhaustive"``.
    spad_points : (n_spads, 2) SPAD points x_s on the relay wall (metres).
    spad_normals : (n_spads, 2) relay-wall normals at x_s.
    laser_points : (n_lasers, 2) laser spots x_l. Single: one row; confocal: equal to
        ``spad_points``; exhaustive: the illuminated points.
    laser_normals : (n_lasers, 2) wall normals at the laser spots.
    laser_origin : (2,) laser device x0 (x_l0).
    sensor_origin : (2,) sensor device x_s0.
    delta_t_m : bin width (OPL metres).
    t_start_m : OPL of the start of bin 0 (metres).
    first_and_last : whether the device-to-wall distances are included in the recorded time.
    samples : light paths traced per laser spot (0 for analytic or imported data).
    metadata : free-form provenance (scene text, seed, estimator, version, bounce window, ...).
    """

    H: np.ndarray
    mode: str
    spad_points: np.ndarray
    spad_normals: np.ndarray
    laser_points: np.ndarray
    laser_normals: np.ndarray
    laser_origin: np.ndarray
    sensor_origin: np.ndarray
    delta_t_m: float
    t_start_m: float = 0.0
    first_and_last: bool = True
    samples: int = 0
    metadata: Dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        self.H = np.asarray(self.H, dtype=np.float32)
        for name in ("spad_points", "spad_normals", "laser_points", "laser_normals"):
            setattr(self, name, np.asarray(getattr(self, name), dtype=np.float64).reshape(-1, 2))
        self.laser_origin = np.asarray(self.laser_origin, dtype=np.float64).reshape(2)
        self.sensor_origin = np.asarray(self.sensor_origin, dtype=np.float64).reshape(2)
        if self.mode not in ("single", "confocal", "exhaustive"):
            raise ValueError(
                f"Capture.mode: {self.mode!r} is not one of 'single', 'confocal', 'exhaustive'")
        if not (self.delta_t_m > 0 and np.isfinite(self.delta_t_m)):
            raise ValueError(f"Capture.delta_t_m: {self.delta_t_m!r} must be a positive number")
        want_ndim = 3 if self.mode == "exhaustive" else 2
        if self.H.ndim != want_ndim:
            raise ValueError(
                f"Capture.H: a {self.mode} capture needs a {want_ndim}-D array, got shape "
                f"{self.H.shape}")
        if self.H.shape[-2] != len(self.spad_points):
            raise ValueError(
                f"Capture.H: {self.H.shape[-2]} SPAD rows but {len(self.spad_points)} spad_points")
        if self.mode == "exhaustive" and self.H.shape[0] != len(self.laser_points):
            raise ValueError(
                f"Capture.H: {self.H.shape[0]} laser rows but {len(self.laser_points)} laser_points")
        if self.mode == "confocal" and len(self.laser_points) != len(self.spad_points):
            raise ValueError("Capture.laser_points: a confocal capture has one laser spot per SPAD")

    # -- derived quantities ------------------------------------------------------------------
    @property
    def n_bins(self) -> int:
        return int(self.H.shape[-1])

    @property
    def n_spads(self) -> int:
        return int(self.H.shape[-2])

    @property
    def n_lasers(self) -> int:
        return len(self.laser_points)

    @property
    def times_m(self) -> np.ndarray:
        """OPL at the centre of each bin (metres)."""
        return self.t_start_m + (np.arange(self.n_bins) + 0.5) * self.delta_t_m

    @property
    def bin_edges_m(self) -> np.ndarray:
        return self.t_start_m + np.arange(self.n_bins + 1) * self.delta_t_m

    def steady_state(self) -> np.ndarray:
        """Time-integrated H: ∫ L_o dt summed over bins (the H array with its time axis summed)."""
        return self.H.astype(np.float64).sum(axis=-1)

    @property
    def light_spread(self) -> str:
        """How the light device emitted (:class:`~refnlos.options.LightSpread`;
        ``metadata["light_spread"]``, ``"laser"`` when absent)."""
        return str(self.metadata.get("light_spread", "laser"))

    @property
    def laser_delta(self) -> float:
        """δ of the imaging delays: 1 when the device → laser-spot distance is part of the
        recorded time of every path (a laser), 0 for another spread (its paths start anywhere)."""
        return 1.0 if self.light_spread == "laser" else 0.0

    def replace(self, **changes) -> "Capture":
        """A copy with the given fields replaced (metadata is copied, not shared)."""
        changes.setdefault("metadata", dict(self.metadata))
        return dataclasses.replace(self, **changes)

    def single_laser(self, index: int) -> "Capture":
        """The single capture of laser spot ``index`` from an exhaustive capture."""
        if self.mode != "exhaustive":
            raise ValueError("single_laser: only exhaustive captures have several laser spots")
        return self.replace(
            H=self.H[index], mode="single", laser_points=self.laser_points[index:index + 1],
            laser_normals=self.laser_normals[index:index + 1])

    def __repr__(self) -> str:  # short: H may be large
        return (f"Capture(mode={self.mode!r}, H.shape={self.H.shape}, delta_t_m={self.delta_t_m}, "
                f"t_start_m={self.t_start_m}, samples={self.samples})")


def nbytes_for(mode: str, n_lasers: int, n_spads: int, n_bins: int) -> int:
    """Bytes of the float32 H array of a capture (for memory checks before allocating)."""
    n = n_spads * n_bins * (n_lasers if mode == "exhaustive" else 1)
    return 4 * n
