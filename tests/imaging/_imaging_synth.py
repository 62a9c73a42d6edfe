"""Analytic synthetic captures for imaging tests: point reflectors seen through Flatland's
default relay wall (x = 1.2, 64 SPADs over y ∈ [−0.5, 0.5], devices at (0, −0.6))."""
import numpy as np

from refnlos.capture import Capture

WALL_X = 1.2
ORIGIN = np.array([0.0, -0.6])


def spad_points(n=64, y0=-0.5, y1=0.5):
    y = y0 + (np.arange(n) + 0.5) * (y1 - y0) / n
    return np.stack([np.full(n, WALL_X), y], axis=1)


def _deposit(H, t, w, t_start, dt, sigma_m=None):
    """Add weight w at OPL t to the histogram row H: the bin holding t (delta), or a Gaussian of
    std sigma_m integrated over each bin."""
    n = H.shape[-1]
    if sigma_m is None:
        k = int(np.floor((t - t_start) / dt))
        if 0 <= k < n:
            H[k] += w
        return
    from scipy.special import erf
    edges = t_start + np.arange(n + 1) * dt
    cdf = 0.5 * (1 + erf((edges - t) / (np.sqrt(2) * sigma_m)))
    H += w * np.diff(cdf)


def point_capture(points, mode="confocal", n_spads=64, n_bins=2000, dt=0.003, t_start=0.0,
                  first_and_last=True, sigma_m=None, falloff=True, laser_spot=(WALL_X, 0.0),
                  n_lasers=None, aperture=(-0.5, 0.5)):
    """H for point reflectors ``points`` (list of (x, y)) with exact OPLs
    t = F·|x0 − x_l| + |x_l − p| + |p − s| + F·|s − x_s0|; weight 1/(|x_l − p||p − s|) if falloff."""
    points = np.atleast_2d(points)
    s = spad_points(n_spads, *aperture)
    normals = np.tile([-1.0, 0.0], (n_spads, 1))
    F = 1.0 if first_and_last else 0.0
    if mode == "single":
        L = np.array([laser_spot], float)
    elif mode == "confocal":
        L = s.copy()
    else:
        L = spad_points(n_lasers or n_spads, *aperture)
    nl = len(L)
    H = np.zeros((nl, n_spads, n_bins))
    for li in range(nl):
        for si in range(n_spads):
            if mode == "confocal" and li != si:
                continue
            for p in points:
                r1 = np.linalg.norm(L[li] - p)
                r2 = np.linalg.norm(p - s[si])
                t = F * np.linalg.norm(ORIGIN - L[li]) + r1 + r2 + F * np.linalg.norm(s[si] - ORIGIN)
                w = 1.0 / (r1 * r2) if falloff else 1.0
                _deposit(H[li, si], t, w, t_start, dt, sigma_m)
    if mode == "confocal":
        H = H[np.arange(n_spads), np.arange(n_spads)]
    elif mode == "single":
        H = H[0]
    return Capture(H=H.astype(np.float32), mode=mode, spad_points=s, spad_normals=normals,
                   laser_points=L, laser_normals=np.tile([-1.0, 0.0], (nl, 1)),
                   laser_origin=ORIGIN, sensor_origin=ORIGIN, delta_t_m=dt, t_start_m=t_start,
                   first_and_last=first_and_last)
