"""Deterministic quadrature of the flatland NLOS measurement H (NumPy/SciPy float64, no drjit).

This is the analytic reference that the Dr.Jit engine is validated against. It shares no code with
the engine: visibility, binning and the radiometry are computed here from REFERENCE.md §2 only.

Normalisation (REFERENCE §2): ``H[s, n] = ∫_{bin n} L_o(x_s → x_s0, t) dt`` for a unit-power laser
hitting the laser spot x_l on the relay wall. H is the *bin integral* (not a density), in the 2D
radiance unit W/(m·rad) times OPL metres.

Third bounce (x0 → x_l → y → x_s → x_s0), one hidden Lambertian segment Y of albedo ρ_o::

    H(x_s, t) = (ρ_w/2) ∫_Y (ρ_o/2) [(ρ_w/2) cos θ_l cos θ_y,l / r_ly] [cos θ_y,s cos θ_s / r_ys]
                · V · δ(t − t0 − r_ly − r_ys) dl_y,
    t0 = |x0 − x_l| + |x_s − x_s0|   (if ``first_and_last``, else 0).

Conventions
-----------
- Wall cosines are taken w.r.t. the wall normal (the one facing the hidden scene); a hidden point
  behind the wall's line (cos ≤ 0) receives and returns nothing.
- Hidden segments are two-sided Lambertian reflectors (|cos|); light arriving on one side of a
  segment is reflected to the same side only (no transmission), so a segment whose line separates
  x_l and x_s contributes nothing.
- Visibility: every other hidden segment occludes. For a straight segment y(u) = a + u (b − a)
  seen from a point p, the points shadowed by a straight occluder q0–q1 form a convex region (the
  wedge from p through q0, q1, beyond the line q0q1), so the shadow on the segment is one interval
  in u, computed exactly from three linear inequalities. The visible set is [0, 1] minus the union
  of the shadows.
- Binning: along a straight segment t(u) = t0 + |y(u) − x_l| + |y(u) − x_s| is convex, so it is
  monotone on both sides of its minimiser u*. On each monotone piece the parameters where t(u)
  crosses a bin edge are found by (vectorised) bisection to machine precision; between consecutive
  break points (piece ends, u*, edge crossings, and a geometric grid with cell length ≤ κ · r so the
  nearest complex singularity of the 1/r³ factors is far away) the smooth integrand is integrated
  with Gauss–Legendre of order ``order``. The default (κ = 0.3, order 8) reaches ~1e-12 relative;
  the tests verify < 1e-7 by doubling the order and halving κ.

Fourth bounce (x_l → y1 ∈ A → y2 ∈ B → x_s) is the double integral over ordered pairs of segments,
with visibility x_l↔y1, y1↔y2, y2↔x_s. The inner integral over y2 is the exact binned quadrature
above (viewpoints y1 and x_s); the outer one over y1 is composite Gauss–Legendre. Per-bin values
are non-smooth functions of y1 (the bin edges sweep over the inner segment), so the outer rule
converges algebraically (visibility kinks, bin edges sweeping over the inner segment). Measured on
a V of two segments with an occluder between them: steady state 1e-5 (32 outer cells per unit u)
→ 3e-6 (64 cells) relative; without occluder 1e-15. Histogram bins (Δt = 1 cm): max difference
1.5e-3 of the peak bin between 32 and 64 cells, 6e-4 between 64 and 128 (≈ h^1.3); raise
``outer_cells`` for more. See ``tests/validation/test_analytic.py``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import numpy as np

from refnlos.scene.geometry import flatten_scene
from refnlos.scene.model import Box, Diffuse, Polygon, Polyline, Scene, Segment

__all__ = [
    "laser_spot",
    "third_bounce",
    "third_bounce_steady",
    "third_bounce_confocal",
    "third_bounce_exhaustive",
    "fourth_bounce",
    "fourth_bounce_steady",
    "HiddenSegments",
    "hidden_segments",
    "visible_intervals",
]

_EPS = 1e-13


# --------------------------------------------------------------------------------------------
# Scene access
# --------------------------------------------------------------------------------------------


@dataclass
class HiddenSegments:
    """Straight hidden-scene segments (arrays of shape (N, 2) / (N,)).

    ``normal`` is any unit normal of each segment (they are two-sided); ``albedo`` the Lambertian
    albedo ρ_o.
    """

    p0: np.ndarray
    p1: np.ndarray
    normal: np.ndarray
    albedo: np.ndarray

    def __len__(self) -> int:
        return len(self.p0)

    @property
    def lengths_m(self) -> np.ndarray:
        return np.linalg.norm(self.p1 - self.p0, axis=1)


def hidden_segments(scene: Scene) -> HiddenSegments:
    """The hidden geometry of ``scene`` as straight Lambertian segments.

    Raises ``ValueError`` for shapes other than Segment/Polyline/Polygon/Box or materials other
    than Diffuse (this reference only covers straight diffuse geometry).
    """
    for k, obj in enumerate(scene.objects):
        if not isinstance(obj, (Segment, Polyline, Polygon, Box)):
            raise ValueError(
                f"scene.objects[{k}]: {type(obj).__name__} is not supported by the analytic "
                "reference (only Segment, Polyline, Polygon, Box); tessellate it into a Polygon")
        if not isinstance(obj.material, Diffuse):
            raise ValueError(
                f"scene.objects[{k}].material: {type(obj.material).__name__} is not supported by "
                "the analytic reference (only Diffuse)")
    soup = flatten_scene(scene)
    albedo = np.array([soup.materials[m].albedo for m in soup.material_index], dtype=np.float64)
    d = soup.p1 - soup.p0
    L = np.linalg.norm(d, axis=1)
    normal = np.stack([-d[:, 1], d[:, 0]], axis=1) / np.where(L > 0, L, 1.0)[:, None]
    return HiddenSegments(soup.p0.astype(np.float64), soup.p1.astype(np.float64), normal, albedo)


def _wall_albedo(scene: Scene) -> float:
    if scene.wall is None:
        raise ValueError("scene.wall: the analytic NLOS reference needs a relay wall (got None)")
    if not isinstance(scene.wall.material, Diffuse):
        raise ValueError(
            f"scene.wall.material: {type(scene.wall.material).__name__} is not supported by the "
            "analytic reference (only a Diffuse wall)")
    return float(scene.wall.material.albedo)


def laser_spot(scene: Scene) -> np.ndarray:
    """The laser spot x_l: intersection of the ray laser.origin → laser.target with the wall.

    Raises ``ValueError`` when the ray misses the wall segment.
    """
    if scene.wall is None:
        raise ValueError("scene.wall: a laser spot needs a relay wall (got None)")
    o = np.asarray(scene.laser.origin, dtype=np.float64)
    d = np.asarray(scene.laser.target, dtype=np.float64) - o
    w0 = np.asarray(scene.wall.p0, dtype=np.float64)
    e = np.asarray(scene.wall.p1, dtype=np.float64) - w0
    den = d[0] * (-e[1]) - d[1] * (-e[0])  # solve o + s d = w0 + v e
    if abs(den) < 1e-15 * np.linalg.norm(d) * np.linalg.norm(e):
        raise ValueError(f"scene.laser: the ray {tuple(o)} -> {scene.laser.target} is parallel "
                         "to the relay wall; aim it at the wall")
    rhs = w0 - o
    s = (rhs[0] * (-e[1]) - rhs[1] * (-e[0])) / den
    v = (d[0] * rhs[1] - d[1] * rhs[0]) / den
    if s <= 0 or v < -1e-12 or v > 1 + 1e-12:
        raise ValueError(
            f"scene.laser: the ray {tuple(o)} -> {scene.laser.target} misses the relay wall "
            f"{scene.wall.p0}-{scene.wall.p1}; aim laser.target at a point of the wall")
    return w0 + v * e


@dataclass
class _Setup:
    seg: HiddenSegments
    n_w: np.ndarray
    rho_w: float
    spads: np.ndarray
    x0: np.ndarray
    xs0: np.ndarray
    delta_t_m: float
    n_bins: int
    t_start_m: float
    first_and_last: bool


def _check_on_wall(scene: Scene, pts: np.ndarray, what: str) -> None:
    w0 = np.asarray(scene.wall.p0, dtype=np.float64)
    n = np.asarray(scene.wall.normal, dtype=np.float64)
    off = np.abs((pts - w0) @ n)
    if np.any(off > 1e-6):
        k = int(np.argmax(off))
        raise ValueError(f"{what}: point {tuple(pts[k])} is {off[k]:.3g} m off the relay wall "
                         "line; SPADs and laser spots must lie on the wall")


def _setup(scene: Scene, spads, delta_t_m, n_bins, t_start_m, first_and_last) -> _Setup:
    rho_w = _wall_albedo(scene)
    cap = scene.capture
    spads = np.asarray(scene.spads.positions() if spads is None else spads,
                       dtype=np.float64).reshape(-1, 2)
    _check_on_wall(scene, spads, "spads")
    delta_t_m = float(cap.delta_t_m if delta_t_m is None else delta_t_m)
    n_bins = int(cap.n_bins if n_bins is None else n_bins)
    t_start_m = float(cap.t_start_m if t_start_m is None else t_start_m)
    first_and_last = bool(cap.first_and_last if first_and_last is None else first_and_last)
    if not (delta_t_m > 0 and math.isfinite(delta_t_m)):
        raise ValueError(f"delta_t_m: {delta_t_m!r} must be a positive number of OPL metres")
    if n_bins < 1:
        raise ValueError(f"n_bins: {n_bins!r} must be >= 1")
    return _Setup(hidden_segments(scene), np.asarray(scene.wall.normal, dtype=np.float64), rho_w,
                  spads, np.asarray(scene.laser.origin, dtype=np.float64),
                  np.asarray(scene.sensor.origin, dtype=np.float64), delta_t_m, n_bins, t_start_m,
                  first_and_last)


# --------------------------------------------------------------------------------------------
# Interval arithmetic on [0, 1]
# --------------------------------------------------------------------------------------------

Intervals = List[Tuple[float, float]]


def _linear_ge0(alpha: float, beta: float, scale: float, strict: bool = False
                ) -> Tuple[float, float]:
    """{u in [0,1] : alpha + beta u > 0 (>= 0)} as (lo, hi); empty when lo >= hi.

    ``scale`` is the magnitude of the function's terms, for the degenerate (constant) test.
    """
    tol = _EPS * scale
    if abs(beta) <= tol:
        ok = alpha > tol if strict else alpha >= -tol
        return (0.0, 1.0) if ok else (1.0, 0.0)
    root = -alpha / beta
    if beta > 0:
        return (max(0.0, root), 1.0)
    return (0.0, min(1.0, root))


def _intersect(a: Intervals, b: Intervals) -> Intervals:
    out = []
    i = j = 0
    while i < len(a) and j < len(b):
        lo = max(a[i][0], b[j][0])
        hi = min(a[i][1], b[j][1])
        if hi > lo:
            out.append((lo, hi))
        if a[i][1] < b[j][1]:
            i += 1
        else:
            j += 1
    return out


def _subtract(base: Intervals, holes: Intervals) -> Intervals:
    """base minus the union of ``holes`` (both lists of (lo, hi))."""
    if not holes:
        return list(base)
    holes = sorted(holes)
    merged = [list(holes[0])]
    for lo, hi in holes[1:]:
        if lo <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], hi)
        else:
            merged.append([lo, hi])
    out = []
    for lo, hi in base:
        cur = lo
        for hlo, hhi in merged:
            if hhi <= cur or hlo >= hi:
                continue
            if hlo > cur:
                out.append((cur, hlo))
            cur = max(cur, hhi)
            if cur >= hi:
                break
        if cur < hi:
            out.append((cur, hi))
    return [(lo, hi) for lo, hi in out if hi - lo > 1e-15]


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _shadows(p: np.ndarray, a: np.ndarray, b: np.ndarray, q0: np.ndarray, q1: np.ndarray
             ) -> Intervals:
    """u-intervals of the segment a + u (b − a) hidden from ``p`` by each occluder q0[k]–q1[k].

    Vectorised over occluders. The shadow region of one straight occluder is the intersection of
    the wedge from p through q0, q1 with the open half-plane beyond the line q0q1 (seen from p):
    three linear constraints in u, hence one interval.
    """
    if len(q0) == 0:
        return []
    d = b - a
    v0, v1 = q0 - p, q1 - p
    c = _cross(v0, v1)  # = cross(q1 − q0, p − q0)
    scale = np.linalg.norm(v0, axis=1) * np.linalg.norm(v1, axis=1) + 1e-300
    keep = np.abs(c) > 1e-12 * scale  # occluder seen edge-on blocks a set of measure zero
    s = np.sign(c)
    ya, yb = a - p, b - p
    lo = np.zeros(len(q0))
    hi = np.ones(len(q0))
    seg_scale = (np.linalg.norm(ya) + np.linalg.norm(yb) + np.linalg.norm(d))

    def apply(alpha, beta, sc, strict):
        nonlocal lo, hi
        tol = _EPS * sc
        const = np.abs(beta) <= tol
        ok_const = (alpha > tol) if strict else (alpha >= -tol)
        with np.errstate(divide="ignore", invalid="ignore"):
            root = -alpha / beta
        new_lo = np.where(const, np.where(ok_const, 0.0, 1.0), np.where(beta > 0, root, 0.0))
        new_hi = np.where(const, np.where(ok_const, 1.0, 0.0), np.where(beta > 0, 1.0, root))
        lo = np.maximum(lo, new_lo)
        hi = np.minimum(hi, new_hi)

    # wedge: s * cross(v0, y − p) >= 0 and s * cross(y − p, v1) >= 0
    sc0 = np.linalg.norm(v0, axis=1) * seg_scale
    sc1 = np.linalg.norm(v1, axis=1) * seg_scale
    f0a, f0b = s * _cross(v0, ya[None]), s * _cross(v0, yb[None])
    apply(f0a, f0b - f0a, sc0, False)
    f1a, f1b = s * _cross(ya[None], v1), s * _cross(yb[None], v1)
    apply(f1a, f1b - f1a, sc1, False)
    # beyond the occluder's line: s * cross(q1 − q0, y − q0) < 0  (it equals c > 0 at y = p)
    e = q1 - q0
    sce = np.linalg.norm(e, axis=1) * seg_scale
    ha, hb = -s * _cross(e, a[None] - q0), -s * _cross(e, b[None] - q0)
    apply(ha, hb - ha, sce, True)
    ok = keep & (hi > lo)
    return [(float(l), float(h)) for l, h in zip(lo[ok], hi[ok])]


def visible_intervals(p: Sequence[float], segs: HiddenSegments, i: int,
                      exclude: Sequence[int] = ()) -> Intervals:
    """Sub-intervals of u ∈ [0, 1] of segment ``i`` visible from point ``p`` (exact), with every
    other segment except ``exclude`` as an occluder."""
    p = np.asarray(p, dtype=np.float64)
    mask = np.ones(len(segs), dtype=bool)
    mask[i] = False
    for k in exclude:
        mask[k] = False
    holes = _shadows(p, segs.p0[i], segs.p1[i], segs.p0[mask], segs.p1[mask])
    return _subtract([(0.0, 1.0)], holes)


# --------------------------------------------------------------------------------------------
# Binned quadrature of one line integral
# --------------------------------------------------------------------------------------------


def _dist(a, d, u, p):
    y = a[None, :] + u[:, None] * d[None, :]
    return np.sqrt(np.sum((y - p[None, :]) ** 2, axis=1))


def _t_of_u(a, d, u, P, Q, t0):
    return t0 + _dist(a, d, u, P) + _dist(a, d, u, Q)


def _argmin_t(a, d, P, Q, lo, hi):
    """Minimiser of the convex t(u) = |y(u) − P| + |y(u) − Q| on [lo, hi]."""

    def dt(u):
        y = a + u * d
        rp = np.linalg.norm(y - P)
        rq = np.linalg.norm(y - Q)
        return (d @ (y - P)) / max(rp, 1e-300) + (d @ (y - Q)) / max(rq, 1e-300)

    if dt(lo) >= 0:
        return lo
    if dt(hi) <= 0:
        return hi
    x0, x1 = lo, hi
    for _ in range(200):  # bisection on the monotone derivative
        m = 0.5 * (x0 + x1)
        if dt(m) > 0:
            x1 = m
        else:
            x0 = m
        if x1 - x0 <= 4e-16 * max(1.0, abs(m)):
            break
    return 0.5 * (x0 + x1)


def _solve_monotone(a, d, P, Q, t0, lo, hi, targets, increasing):
    """u in [lo, hi] with t(u) = target for each target (t monotone on [lo, hi]); vectorised
    bisection to machine precision."""
    x0 = np.full(len(targets), lo)
    x1 = np.full(len(targets), hi)
    for _ in range(64):
        m = 0.5 * (x0 + x1)
        tm = _t_of_u(a, d, m, P, Q, t0)
        up = (tm > targets) if increasing else (tm < targets)
        x1 = np.where(up, m, x1)
        x0 = np.where(up, x0, m)
    return 0.5 * (x0 + x1)


def _grid_nodes(a, d, L, P, Q, lo, hi, kappa, max_cells=20000):
    """Break points in [lo, hi] so that each cell is at most ``kappa`` × the distance from the
    cell start to the nearer of P, Q (metres)."""
    nodes = [lo]
    u = lo
    while u < hi and len(nodes) < max_cells:
        y = a + u * d
        r = min(np.linalg.norm(y - P), np.linalg.norm(y - Q))
        step = max(kappa * r / L, 1e-9)
        u = u + step
        if u < hi:
            nodes.append(u)
    nodes.append(hi)
    return np.array(nodes)


_GL_CACHE = {}


def _gauss_legendre(order: int):
    if order not in _GL_CACHE:
        _GL_CACHE[order] = np.polynomial.legendre.leggauss(order)
    return _GL_CACHE[order]


def _break_points(a, d, L, P, Q, t0, pieces, edges, kappa):
    """Sorted break points covering ``pieces`` such that each cell between consecutive points lies
    in one time bin, on one monotone branch of t, and is short relative to its distance to P, Q.

    Returns (cells_lo, cells_hi) arrays; cells between pieces are omitted.
    """
    los, his = [], []
    for lo, hi in pieces:
        um = _argmin_t(a, d, P, Q, lo, hi)
        branches = [(lo, um, False), (um, hi, True)]
        pts = [np.array([lo, hi]), _grid_nodes(a, d, L, P, Q, lo, hi, kappa)]
        if lo < um < hi:
            pts.append(np.array([um]))
        if edges is not None:
            for blo, bhi, inc in branches:
                if bhi - blo <= 0:
                    continue
                tb = _t_of_u(a, d, np.array([blo, bhi]), P, Q, t0)
                tmin, tmax = min(tb), max(tb)
                k0 = np.searchsorted(edges, tmin, side="right")
                k1 = np.searchsorted(edges, tmax, side="left")
                if k1 > k0:
                    pts.append(_solve_monotone(a, d, P, Q, t0, blo, bhi, edges[k0:k1], inc))
        u = np.unique(np.concatenate(pts))
        u = u[(u >= lo) & (u <= hi)]
        los.append(u[:-1])
        his.append(u[1:])
    if not los:
        return np.zeros(0), np.zeros(0)
    lo = np.concatenate(los)
    hi = np.concatenate(his)
    keep = hi > lo
    return lo[keep], hi[keep]


def _line_integral(a, d, L, P, Q, t0, pieces, f1, f2, K, setup: Optional[_Setup],
                   kappa, order, out=None, weight=None):
    """∫ K · f1(u) f2(u) / (|y − P|³ |y − Q|³) L du over ``pieces``, binned by
    t(u) = t0 + |y − P| + |y − Q| into ``out`` (n_bins,), or summed when ``setup`` is None.

    f1, f2 are linear functions of u given as (value at 0, value at 1), positive on the pieces.
    Returns the total (unbinned) value.
    """
    if not pieces or K == 0.0:
        return 0.0
    edges = None
    if setup is not None:
        edges = setup.t_start_m + setup.delta_t_m * np.arange(setup.n_bins + 1)
    clo, chi = _break_points(a, d, L, P, Q, t0, pieces, edges, kappa)
    if len(clo) == 0:
        return 0.0
    x, w = _gauss_legendre(order)
    half = 0.5 * (chi - clo)
    u = (0.5 * (chi + clo))[:, None] + half[:, None] * x[None, :]
    uf = u.ravel()
    rp = _dist(a, d, uf, P)
    rq = _dist(a, d, uf, Q)
    g1 = f1[0] + (f1[1] - f1[0]) * uf
    g2 = f2[0] + (f2[1] - f2[0]) * uf
    val = (K * L) * g1 * g2 / (rp ** 3 * rq ** 3)
    if weight is not None:  # optional extra factor w(r_P, r_Q) (e.g. a finite-height 3D kernel)
        val = val * weight(rp, rq)
    cell = (val.reshape(u.shape) * w[None, :]).sum(axis=1) * half
    if setup is not None:
        tm = _t_of_u(a, d, 0.5 * (clo + chi), P, Q, t0)
        idx = np.floor((tm - setup.t_start_m) / setup.delta_t_m).astype(np.int64)
        ok = (idx >= 0) & (idx < setup.n_bins)
        np.add.at(out, idx[ok], cell[ok])
    return float(cell.sum())


# --------------------------------------------------------------------------------------------
# Third bounce
# --------------------------------------------------------------------------------------------


def _front_piece(n_w, x_w, a, b):
    """u-interval of the segment a–b strictly in front of the wall point x_w (n_w · (y − x_w) > 0)
    and the linear function n_w · (y − x_w) as (value at 0, value at 1)."""
    fa, fb = float(n_w @ (a - x_w)), float(n_w @ (b - x_w))
    scale = np.linalg.norm(a - x_w) + np.linalg.norm(b - x_w)
    lo, hi = _linear_ge0(fa, fb - fa, scale, strict=True)
    return ([(lo, hi)] if hi > lo else []), (fa, fb)


def _third_bounce_one_laser(st: _Setup, x_l: np.ndarray, binned: bool, kappa: float,
                            order: int, vis_s_cache=None, weight=None) -> np.ndarray:
    seg = st.seg
    S = len(st.spads)
    H = np.zeros((S, st.n_bins if binned else 1))
    if len(seg) == 0:
        return H[:, :] if binned else H[:, 0]
    c_w = 0.5 * st.rho_w
    t_l = float(np.linalg.norm(st.x0 - x_l)) if st.first_and_last else 0.0
    vis_l = [visible_intervals(x_l, seg, i) for i in range(len(seg))]
    for s in range(S):
        x_s = st.spads[s]
        t0 = t_l + (float(np.linalg.norm(x_s - st.xs0)) if st.first_and_last else 0.0)
        for i in range(len(seg)):
            a, b, n = seg.p0[i], seg.p1[i], seg.normal[i]
            # same side of the segment's line (reflection, not transmission)
            hl, hs = float(n @ (x_l - a)), float(n @ (x_s - a))
            if hl * hs <= 0.0:
                continue
            K = c_w * c_w * 0.5 * seg.albedo[i] * abs(hl) * abs(hs)
            fl_piece, f1 = _front_piece(st.n_w, x_l, a, b)
            fs_piece, f2 = _front_piece(st.n_w, x_s, a, b)
            pieces = _intersect(fl_piece, fs_piece)
            if not pieces:
                continue
            pieces = _intersect(pieces, vis_l[i])
            if vis_s_cache is not None:
                key = (s, i)
                if key not in vis_s_cache:
                    vis_s_cache[key] = visible_intervals(x_s, seg, i)
                vs = vis_s_cache[key]
            else:
                vs = visible_intervals(x_s, seg, i)
            pieces = _intersect(pieces, vs)
            L = float(np.linalg.norm(b - a))
            if binned:
                _line_integral(a, b - a, L, x_l, x_s, t0, pieces, f1, f2, K, st, kappa, order,
                               H[s])
            else:
                H[s, 0] += _line_integral(a, b - a, L, x_l, x_s, t0, pieces, f1, f2, K, None,
                                          kappa, order, weight=weight)
    return H if binned else H[:, 0]


def _resolve_laser(scene, laser_spot_):
    if laser_spot_ is None:
        return laser_spot(scene)
    x = np.asarray(laser_spot_, dtype=np.float64).reshape(2)
    _check_on_wall(scene, x[None], "laser_spot")
    return x


def third_bounce(scene: Scene, laser_spot=None, spads=None, delta_t_m=None, n_bins=None,
                 t_start_m=None, first_and_last=None, *, kappa: float = 0.3,
                 order: int = 8) -> np.ndarray:
    """Third-bounce transient measurement H[s, n] of a scene of straight diffuse segments.

    Parameters
    ----------
    scene : refnlos Scene whose objects are Diffuse Segment/Polyline/Polygon/Box (else
        ``ValueError``) with a Diffuse relay wall.
    laser_spot : (2,) laser spot x_l on the wall (metres). Default: the laser ray / wall
        intersection (:func:`laser_spot`).
    spads : (n_spads, 2) SPAD points x_s on the wall. Default ``scene.spads.positions()``.
    delta_t_m, n_bins, t_start_m : time bins (OPL metres); defaults from ``scene.capture``.
    first_and_last : include |x0 − x_l| + |x_s − x_s0| in the time. Default from the capture.
    kappa : quadrature cell length as a fraction of the distance to x_l / x_s.
    order : Gauss–Legendre order per cell.

    Returns
    -------
    H : (n_spads, n_bins) float64, the bin integral of the outgoing radiance for a unit-power
        laser (REFERENCE §2). Arrivals outside the time window are dropped.
    """
    st = _setup(scene, spads, delta_t_m, n_bins, t_start_m, first_and_last)
    return _third_bounce_one_laser(st, _resolve_laser(scene, laser_spot), True, kappa, order)


def third_bounce_steady(scene: Scene, laser_spot=None, spads=None, *, kappa: float = 0.3,
                        order: int = 8) -> np.ndarray:
    """Time-integrated third bounce Σ_n H[s, n] over all times (no window), shape (n_spads,).

    Computed without any binning (an independent check of :func:`third_bounce`).
    """
    st = _setup(scene, spads, None, None, None, None)
    return _third_bounce_one_laser(st, _resolve_laser(scene, laser_spot), False, kappa, order)


def third_bounce_confocal(scene: Scene, spads=None, delta_t_m=None, n_bins=None, t_start_m=None,
                          first_and_last=None, *, kappa: float = 0.3, order: int = 8
                          ) -> np.ndarray:
    """Confocal third bounce: laser spot = each SPAD in turn; H[s, n] of shape (n_spads, n_bins).

    The time includes |x0 − x_s| + |x_s − x_s0| when ``first_and_last`` (x0 = laser.origin).
    """
    st = _setup(scene, spads, delta_t_m, n_bins, t_start_m, first_and_last)
    H = np.zeros((len(st.spads), st.n_bins))
    for s in range(len(st.spads)):
        one = _Setup(**{**st.__dict__, "spads": st.spads[s:s + 1]})
        H[s] = _third_bounce_one_laser(one, st.spads[s], True, kappa, order)[0]
    return H


def third_bounce_exhaustive(scene: Scene, laser_points=None, spads=None, delta_t_m=None,
                            n_bins=None, t_start_m=None, first_and_last=None, *,
                            kappa: float = 0.3, order: int = 8) -> np.ndarray:
    """Exhaustive third bounce H[l, s, n], shape (n_lasers, n_spads, n_bins).

    ``laser_points`` default: ``scene.capture.laser_points`` or else the SPAD points.
    """
    st = _setup(scene, spads, delta_t_m, n_bins, t_start_m, first_and_last)
    if laser_points is None:
        laser_points = scene.capture.laser_points
    lp = st.spads if laser_points is None else np.asarray(laser_points, np.float64).reshape(-1, 2)
    _check_on_wall(scene, lp, "laser_points")
    cache = {}
    return np.stack([_third_bounce_one_laser(st, x, True, kappa, order, cache) for x in lp])


# --------------------------------------------------------------------------------------------
# Fourth bounce
# --------------------------------------------------------------------------------------------


def _side_interval(n, base, a, b, ref_sign):
    """u-interval of a + u (b − a) with sign(n · (y − base)) == ref_sign, and n·(y − base)·sign
    as (value at 0, value at 1) (positive there)."""
    fa, fb = ref_sign * float(n @ (a - base)), ref_sign * float(n @ (b - base))
    scale = np.linalg.norm(a - base) + np.linalg.norm(b - base)
    lo, hi = _linear_ge0(fa, fb - fa, scale, strict=True)
    return ([(lo, hi)] if hi > lo else []), (fa, fb)


def _fourth_bounce_one_laser(st: _Setup, x_l, binned, kappa, order, outer_cells, outer_order):
    seg = st.seg
    N = len(seg)
    S = len(st.spads)
    H = np.zeros((S, st.n_bins if binned else 1))
    c_w = 0.5 * st.rho_w
    t_l = float(np.linalg.norm(st.x0 - x_l)) if st.first_and_last else 0.0
    xg, wg = _gauss_legendre(outer_order)
    vis_l = [visible_intervals(x_l, seg, i) for i in range(N)]
    for s in range(S):
        x_s = st.spads[s]
        t_s = float(np.linalg.norm(x_s - st.xs0)) if st.first_and_last else 0.0
        for A in range(N):
            a0, a1, nA = seg.p0[A], seg.p1[A], seg.normal[A]
            hl = float(nA @ (x_l - a0))
            if hl == 0.0:
                continue
            sA = math.copysign(1.0, hl)
            LA = float(np.linalg.norm(a1 - a0))
            u_front, fl = _front_piece(st.n_w, x_l, a0, a1)
            u_pieces = _intersect(u_front, vis_l[A])
            if not u_pieces:
                continue
            for B in range(N):
                if B == A:
                    continue
                b0, b1, nB = seg.p0[B], seg.p1[B], seg.normal[B]
                hs = float(nB @ (x_s - b0))
                if hs == 0.0:
                    continue
                sB = math.copysign(1.0, hs)
                LB = float(np.linalg.norm(b1 - b0))
                # y1 on the x_s side of B's line, y2 on the x_l side of A's line
                u_side, gB = _side_interval(nB, b0, a0, a1, sB)
                v_side, gA = _side_interval(nA, a0, b0, b1, sA)
                v_front, fs = _front_piece(st.n_w, x_s, b0, b1)
                upc = _intersect(u_pieces, u_side)
                vpc = _intersect(_intersect(v_front, v_side), visible_intervals(x_s, seg, B))
                if not upc or not vpc:
                    continue
                K0 = c_w * c_w * 0.25 * seg.albedo[A] * seg.albedo[B] * abs(hl) * abs(hs)
                # outer composite Gauss–Legendre over u
                for lo, hi in upc:
                    edges = np.linspace(lo, hi, max(1, int(math.ceil(outer_cells * (hi - lo))))
                                        + 1)
                    for clo, chi in zip(edges[:-1], edges[1:]):
                        half = 0.5 * (chi - clo)
                        for xk, wk in zip(xg, wg):
                            u = 0.5 * (chi + clo) + half * xk
                            y1 = a0 + u * (a1 - a0)
                            r1 = float(np.linalg.norm(y1 - x_l))
                            f_l = fl[0] + (fl[1] - fl[0]) * u
                            g_b = gB[0] + (gB[1] - gB[0]) * u
                            # K(u): everything that depends on y1 only
                            Ku = K0 * f_l * g_b / r1 ** 3 * (wk * half * LA)
                            vis12 = visible_intervals(y1, seg, B, exclude=(A,))
                            pieces = _intersect(vpc, vis12)
                            t0 = t_l + t_s + r1
                            if binned:
                                _line_integral(b0, b1 - b0, LB, y1, x_s, t0, pieces, gA, fs, Ku,
                                               st, kappa, order, H[s])
                            else:
                                H[s, 0] += _line_integral(b0, b1 - b0, LB, y1, x_s, t0, pieces,
                                                          gA, fs, Ku, None, kappa, order)
    return H if binned else H[:, 0]


def fourth_bounce(scene: Scene, laser_spot=None, spads=None, delta_t_m=None, n_bins=None,
                  t_start_m=None, first_and_last=None, *, outer_cells: int = 64,
                  outer_order: int = 8, kappa: float = 0.3, order: int = 8) -> np.ndarray:
    """Fourth-bounce transient H[s, n] (x_l → y1 → y2 → x_s) of straight diffuse segments.

    Sums over ordered pairs (A, B), A ≠ B, of hidden segments the double integral

        (ρ_w/2)² (ρ_A/2)(ρ_B/2) ∫_A ∫_B cos_l cos_1l / r_l1 · |cos_12 cos_21| / r_12
                                        · cos_2s cos_s / r_2s · V δ(t − t0 − r_l1 − r_12 − r_2s),

    with visibility x_l↔y1, y1↔y2 (other segments occlude), y2↔x_s, and reflection on the same
    side at y1 and y2. Parameters as :func:`third_bounce`; ``outer_cells`` cells per unit u and
    ``outer_order`` Gauss–Legendre nodes per cell for the outer (y1) integral. The inner (y2)
    integral is exact binned quadrature.

    Accuracy: steady state ~1e-9 relative; individual bins ~1e-4 of the peak bin at the defaults
    (the per-bin integrand is only piecewise smooth in y1); cost ∝ outer_cells · outer_order.
    """
    st = _setup(scene, spads, delta_t_m, n_bins, t_start_m, first_and_last)
    return _fourth_bounce_one_laser(st, _resolve_laser(scene, laser_spot), True, kappa, order,
                                    outer_cells, outer_order)


def fourth_bounce_steady(scene: Scene, laser_spot=None, spads=None, *, outer_cells: int = 64,
                         outer_order: int = 8, kappa: float = 0.3, order: int = 8
                         ) -> np.ndarray:
    """Time-integrated fourth bounce over all times, shape (n_spads,)."""
    st = _setup(scene, spads, None, None, None, None)
    return _fourth_bounce_one_laser(st, _resolve_laser(scene, laser_spot), False, kappa, order,
                                    outer_cells, outer_order)
