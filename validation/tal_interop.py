"""An in-memory tal ``NLOSCaptureData`` of a refnlos capture (no file round trip), for the
cross-checks and benchmarks that call tal's reconstructions directly. Single and confocal
captures (``T_Si``); the file route is :func:`refnlos.io.hdf5.write_capture`."""
from __future__ import annotations

from typing import Optional

import numpy as np


def tal_capture_data(cap, first_and_last: Optional[bool] = None):
    """tal's ``NLOSCaptureData`` for a single or confocal refnlos :class:`~refnlos.capture.Capture`
    (points at z = 0, H with the time axis first). ``first_and_last`` overrides the capture's flag
    (tal's pf_dev needs it off)."""
    from tal.enums import GridFormat, HFormat
    from tal.io.capture_data import NLOSCaptureData

    if cap.mode not in ("single", "confocal"):
        raise ValueError(f"capture.mode: {cap.mode!r}; tal_capture_data builds T_Si data only")
    d = NLOSCaptureData()
    z = lambda p: np.c_[p, np.zeros(len(p))].astype(np.float32)  # noqa: E731
    d.H = np.ascontiguousarray(cap.H.T)              # (nt, ns): time axis first
    d.H_format = HFormat.T_Si
    d.sensor_xyz = np.r_[cap.sensor_origin, 0.0].astype(np.float32)
    d.laser_xyz = np.r_[cap.laser_origin, 0.0].astype(np.float32)
    d.sensor_grid_xyz = z(cap.spad_points)
    d.sensor_grid_normals = z(cap.spad_normals)
    d.laser_grid_xyz = z(cap.laser_points)
    d.laser_grid_normals = z(cap.laser_normals)
    d.sensor_grid_format = GridFormat.N_3
    d.laser_grid_format = GridFormat.N_3
    d.delta_t = np.float32(cap.delta_t_m)
    d.t_start = np.float32(cap.t_start_m)
    d.t_accounts_first_and_last_bounces = bool(
        cap.first_and_last if first_and_last is None else first_and_last)
    d.scene_info = {}
    return d
