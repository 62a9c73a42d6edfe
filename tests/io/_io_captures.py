"""Hand-built captures for the io tests (no engine: the transport is written concurrently)."""
from __future__ import annotations

import numpy as np

from refnlos.capture import Capture

WALL_X = 1.2
LASER_ORIGIN = (0.0, -0.6)
SENSOR_ORIGIN = (0.1, -0.55)


def spad_points(n: int) -> np.ndarray:
    y = -0.5 + (np.arange(n) + 0.5) / n
    return np.stack([np.full(n, WALL_X), y], axis=1)


def build_capture(mode: str, n_spads: int = 6, n_bins: int = 50, n_lasers: int = 3,
                  seed: int = 0, H=None, t_start_m: float = 0.25, delta_t_m: float = 0.003,
                  first_and_last: bool = True, metadata=None) -> Capture:
    """A capture with random float32 H whose bits exercise the full range (subnormals,
    negative zero, huge values) so that a bitwise round trip means something."""
    rng = np.random.default_rng(seed)
    sp = spad_points(n_spads)
    normals = np.tile([-1.0, 0.0], (n_spads, 1))
    if mode == "single":
        lp = np.array([[WALL_X, 0.013]])
    elif mode == "confocal":
        lp = sp.copy()
    else:
        lp = np.stack([np.full(n_lasers, WALL_X), np.linspace(-0.4, 0.4, n_lasers)], axis=1)
    ln = np.tile([-1.0, 0.0], (len(lp), 1))
    if H is None:
        shape = (n_lasers, n_spads, n_bins) if mode == "exhaustive" else (n_spads, n_bins)
        H = rng.random(shape, dtype=np.float32) * rng.choice(
            np.array([1e-38, 1e-3, 1.0, 3e37], dtype=np.float32), size=shape)
        H.reshape(-1)[:3] = np.array([1e-45, -0.0, np.finfo(np.float32).max], np.float32)
    if metadata is None:
        metadata = {
            "seed": seed, "estimator": "connect", "bounce_min": 3, "bounce_max": 11,
            "tiny": 1e-5, "third": 1.0 / 3.0, "big": 2 ** 62, "flag": True, "none": None,
            "nested": {"list": [1, 2.5, "x"], "empty": {}, "text": "a\nb\t\"c\" é ∑"},
        }
    return Capture(H=H, mode=mode, spad_points=sp, spad_normals=normals, laser_points=lp,
                   laser_normals=ln, laser_origin=LASER_ORIGIN, sensor_origin=SENSOR_ORIGIN,
                   delta_t_m=delta_t_m, t_start_m=t_start_m, first_and_last=first_and_last,
                   samples=123_456, metadata=metadata)
