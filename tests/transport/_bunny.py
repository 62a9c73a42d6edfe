"""The Flatland Bunny as one closed polygon (the CSV's 779 segments chained end to end)."""
import os
from pathlib import Path

import numpy as np

CSV = str(Path(__file__).resolve().parents[2] / "scenes" / "data" / "bunny_segments.csv")


def bunny_polygon_points():
    """(N, 2) vertices of the closed Bunny outline, or None when the data file is missing."""
    if not os.path.exists(CSV):
        return None
    a = np.loadtxt(CSV, delimiter=",", skiprows=1)
    p0, p1 = a[:, :2], a[:, 2:]
    n = len(a)
    used = np.zeros(n, bool)
    pts = [p0[0], p1[0]]
    used[0] = True
    cur = p1[0]
    for _ in range(n - 1):
        d0 = np.linalg.norm(p0 - cur, axis=1) + used * 1e9
        d1 = np.linalg.norm(p1 - cur, axis=1) + used * 1e9
        i0, i1 = int(np.argmin(d0)), int(np.argmin(d1))
        if d0[i0] <= d1[i1]:
            i, nxt, gap = i0, p1[i0], d0[i0]
        else:
            i, nxt, gap = i1, p0[i1], d1[i1]
        assert gap < 1e-5, f"Bunny CSV is not a closed chain (gap {gap})"
        used[i] = True
        pts.append(nxt)
        cur = nxt
    assert np.linalg.norm(pts[-1] - pts[0]) < 1e-5
    return np.array(pts[:-1])
