"""Image metrics used to compare reconstructions with resolution laws (plain NumPy)."""
from __future__ import annotations

import numpy as np


def fwhm(profile, step: float) -> float:
    """Full width at half maximum of a 1-D profile around its maximum, in the units of ``step``
    (the sample spacing, e.g. metres per voxel), with linear interpolation of both half-maximum
    crossings. NaN when the profile does not fall to half its maximum inside the window."""
    p = np.asarray(profile, float)
    p = p / p.max()
    i = int(np.argmax(p))
    lo = i
    while lo > 0 and p[lo] > 0.5:
        lo -= 1
    hi = i
    while hi < len(p) - 1 and p[hi] > 0.5:
        hi += 1
    if p[lo] > 0.5 or p[hi] > 0.5:
        return float("nan")
    xl = lo + (0.5 - p[lo]) / (p[lo + 1] - p[lo])
    xr = hi - 1 + (p[hi - 1] - 0.5) / (p[hi - 1] - p[hi])
    return float((xr - xl) * step)
