"""Image metrics used to compare reconstructions with resolution laws (plain NumPy)."""
from __future__ import annotations

from typing import Optional

import numpy as np


def fwhm(profile, step: Optional[float] = None, *, x=None) -> float:
    """Full width at half maximum of the peak of a 1-D profile, with linear interpolation of
    both half-maximum crossings around the maximum.

    Parameters
    ----------
    profile : (n,) array_like
        Samples of the profile.
    step : float, optional
        Uniform sample spacing (e.g. metres per voxel); the width is in its units.
    x : (n,) array_like, optional
        Sample positions instead of ``step`` (any monotonic spacing); the width is in their units.

    Returns
    -------
    float
        The width; ``inf`` when the profile does not fall to half its maximum on both sides
        inside the window (an unresolved peak, wider than the window: compares as wider than
        any resolved one); NaN when the profile has no positive maximum.
    """
    if (step is None) == (x is None):
        raise ValueError("fwhm: give exactly one of step (uniform spacing) or x (positions)")
    p = np.asarray(profile, float)
    if not p.max() > 0:
        return float("nan")
    i = int(np.argmax(p))
    if x is not None:
        u = np.asarray(x, float)
        if u.shape != p.shape:
            raise ValueError(f"fwhm: x has shape {u.shape}, profile {p.shape}")
        h = p[i] / 2
    else:
        p = p / p.max()
        h = 0.5
    lo = i
    while lo > 0 and p[lo] > h:
        lo -= 1
    hi = i
    while hi < len(p) - 1 and p[hi] > h:
        hi += 1
    if p[lo] > h or p[hi] > h:
        return float("inf")
    if x is not None:
        def cross(a, b):
            return u[a] + (h - p[a]) * (u[b] - u[a]) / (p[b] - p[a])

        return float(cross(hi - 1, hi) - cross(lo, lo + 1))
    xl = lo + (0.5 - p[lo]) / (p[lo + 1] - p[lo])
    xr = hi - 1 + (p[hi - 1] - 0.5) / (p[hi - 1] - p[hi])
    return float((xr - xl) * step)
