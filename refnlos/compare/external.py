"""Captures from elsewhere, and Flatland's deposit weighting.

**Flatland deposit weighting.** Flatland deposits a path's contribution at a SPAD weighted by the
relay wall's sampling pdf cos θ/2, so its H carries an extra factor cos θ_s toward the sensor
device compared with refnlos's H (REFERENCE §2: radiance leaving x_s toward x_s0). θ_s is the
angle between the wall normal n_s at the SPAD point x_s and the direction to the sensor device,
cos θ_s = n_s · (x_s0 − x_s) / |x_s0 − x_s|. Running Flatland's app side by side with refnlos on
the paper's fig4/fig6 scenes, the per-SPAD profile correlation rises from 0.87 to 0.998 once
refnlos's H is multiplied by cos θ_s (issue #15). :func:`flatland_weighting` applies that factor
(``weighting = "flatland"`` in a study's ``[capture]``), so a refnlos capture can be compared
with a Flatland export on equal terms.
"""
from __future__ import annotations

import numpy as np


def flatland_cos_theta(capture) -> np.ndarray:
    """(n_spads,) cos θ_s between each SPAD's wall normal and the direction to the sensor."""
    d = np.asarray(capture.sensor_origin, float)[None, :] - capture.spad_points
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
    n = capture.spad_normals / np.maximum(
        np.linalg.norm(capture.spad_normals, axis=1, keepdims=True), 1e-300)
    return np.abs((n * d).sum(1))


def flatland_weighting(capture):
    """A copy of ``capture`` with H[..., s, :] multiplied by cos θ_s (Flatland's deposit
    weighting; module docstring). ``metadata["deposit_weighting"] = "flatland"``."""
    c = flatland_cos_theta(capture).astype(np.float64)
    H = capture.H.astype(np.float64) * c[:, None]
    new = capture.replace(H=H.astype(np.float32))
    new.metadata["deposit_weighting"] = "flatland"
    return new
