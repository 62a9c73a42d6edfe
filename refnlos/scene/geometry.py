"""Flatten scene primitives into line segments (NumPy; no drjit).

Every shape of the scene model becomes a list of straight segments with outward unit normals at
both ends (``n0``, ``n1``). Flat faces have n0 = n1; curved faces (circles, lens arcs) carry the
true surface normal at each end, so the engine can interpolate a shading normal for refraction.
Closed shapes are oriented counter-clockwise, so the outward normal of an edge p0→p1 is its right
normal (dy, −dx)/len; for open shapes (segments, polylines) the normal is the left normal
(−dy, dx)/len, which only matters for dielectrics (which must be closed).

Curved boundaries are tessellated: a circle into ``circle_segments`` edges (default 256: the
sagitta error of a 0.4 m circle is 30 µm), each lens arc into ``arc_segments`` edges.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Sequence, Tuple

import numpy as np

from ..runtime.memo import IdentityMemo

from .model import (Box, Circle, Lens, Material, Polygon, Polyline, Prism, Scene, Segment,
                    Shape)


class GeometryError(ValueError):
    """A shape cannot be built (zero-length segment, impossible lens, ...)."""


@dataclass
class SegmentSoup:
    """Flat arrays of segments.

    Attributes
    ----------
    p0, p1 : (N, 2) float64 end points (metres).
    n0, n1 : (N, 2) float64 unit normals at p0 and p1 (outward for closed shapes).
    material_index : (N,) int32 index into ``materials``.
    shape_index : (N,) int32 index of the scene object each segment came from.
    materials : the distinct materials (order of first appearance).
    closed : (N,) bool, segment belongs to a closed shape (polygon, box, circle, lens, prism).
    """

    p0: np.ndarray
    p1: np.ndarray
    n0: np.ndarray
    n1: np.ndarray
    material_index: np.ndarray
    shape_index: np.ndarray
    materials: Tuple[Material, ...]
    closed: np.ndarray

    def __len__(self) -> int:
        return len(self.p0)

    @property
    def lengths_m(self) -> np.ndarray:
        return np.linalg.norm(self.p1 - self.p0, axis=1)

    def bbox(self) -> Tuple[float, float, float, float]:
        pts = np.concatenate([self.p0, self.p1])
        return (float(pts[:, 0].min()), float(pts[:, 0].max()),
                float(pts[:, 1].min()), float(pts[:, 1].max()))


def _rot(points: np.ndarray, center: Sequence[float], angle_deg: float) -> np.ndarray:
    if angle_deg == 0.0:
        return points + np.asarray(center, dtype=np.float64)
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    R = np.array([[c, -s], [s, c]])
    return points @ R.T + np.asarray(center, dtype=np.float64)


def _rot_vec(vecs: np.ndarray, angle_deg: float) -> np.ndarray:
    if angle_deg == 0.0:
        return vecs
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    return vecs @ np.array([[c, -s], [s, c]]).T


def _signed_area(pts: np.ndarray) -> float:
    x, y = pts[:, 0], pts[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _edges_open(pts: np.ndarray) -> Tuple[np.ndarray, ...]:
    p0, p1 = pts[:-1], pts[1:]
    d = p1 - p0
    L = np.linalg.norm(d, axis=1)
    n = np.stack([-d[:, 1], d[:, 0]], axis=1) / L[:, None]
    return p0, p1, n, n.copy()


def _edges_closed(pts: np.ndarray, vertex_normals: np.ndarray | None = None):
    """Edges of a closed polygon, made counter-clockwise; outward normals."""
    if _signed_area(pts) < 0:
        pts = pts[::-1].copy()
        if vertex_normals is not None:
            vertex_normals = vertex_normals[::-1].copy()
    p0 = pts
    p1 = np.roll(pts, -1, axis=0)
    d = p1 - p0
    L = np.linalg.norm(d, axis=1)
    n = np.stack([d[:, 1], -d[:, 0]], axis=1) / L[:, None]
    if vertex_normals is None:
        return p0, p1, n, n.copy()
    vn = vertex_normals / np.linalg.norm(vertex_normals, axis=1)[:, None]
    n0 = vn.copy()
    n1 = np.roll(vn, -1, axis=0)
    # A vertex normal of NaN marks a corner: use the flat face normal there.
    corner0 = ~np.isfinite(n0).all(axis=1)
    corner1 = ~np.isfinite(n1).all(axis=1)
    n0[corner0] = n[corner0]
    n1[corner1] = n[corner1]
    return p0, p1, n0, n1


def _check_lengths(p0, p1, what: str):
    L = np.linalg.norm(p1 - p0, axis=1)
    if np.any(~np.isfinite(L)):
        raise GeometryError(f"{what}: a coordinate is not finite")
    if np.any(L <= 0):
        raise GeometryError(f"{what}: has a zero-length segment (two equal consecutive points)")


def lens_outline(lens: Lens, arc_segments: int = 64) -> Tuple[np.ndarray, np.ndarray]:
    """Boundary points (CCW not guaranteed) and vertex normals (NaN at corners) of a lens in its
    local frame (optical axis +x, centre at the origin), before rotation/translation."""
    h, d = lens.aperture_m / 2.0, lens.thickness_m / 2.0
    R1, R2 = lens.radius_left_m, lens.radius_right_m
    shape = lens.shape
    if h <= 0 or d <= 0:
        raise GeometryError("lens: aperture_m and thickness_m must be positive")
    y = np.linspace(-h, h, arc_segments + 1)

    def arc(R, x_vertex, sign):
        """x(y) of a face through (x_vertex, 0) with radius R bulging toward ``sign`` (−1 left,
        +1 right); outward normal too."""
        if R < h:
            raise GeometryError(
                f"lens: radius {R} m is smaller than half the aperture ({h} m); a spherical face "
                "cannot span the lens")
        sag = R - np.sqrt(R * R - y * y)
        x = x_vertex - sign * sag
        centre_x = x_vertex - sign * R
        nx, ny = (x - centre_x) / R, y / R
        return x, np.stack([nx, ny], axis=1)

    flat = lambda xv: (np.full_like(y, xv), None)  # noqa: E731
    if shape == "biconvex":
        xl, nl = arc(R1, -d, -1)
        xr, nr = arc(R2, +d, +1)
    elif shape == "biconcave":
        xl, nl = arc(R1, -d, +1)
        nl = -nl
        xr, nr = arc(R2, +d, -1)
        nr = -nr
    elif shape == "meniscus":
        xl, nl = arc(R1, -d, -1)
        xr, nr = arc(R2, +d, -1)
        nr = -nr
    elif shape == "plano_convex":
        xl, nl = flat(-d)
        xr, nr = arc(R2, +d, +1)
    elif shape == "plano_concave":
        xl, nl = flat(-d)
        xr, nr = arc(R2, +d, -1)
        nr = -nr
    else:
        raise GeometryError(f"lens.shape: {shape!r} is not one of biconvex, biconcave, meniscus, "
                            "plano_convex, plano_concave")
    if np.any(xr - xl <= 0):
        raise GeometryError(f"lens: the {shape} faces cross (increase thickness_m or the radii)")
    # Left face from top to bottom, right face bottom to top: a closed CCW loop.
    left = np.stack([xl[::-1], y[::-1]], axis=1)
    right = np.stack([xr, y], axis=1)
    pts = np.concatenate([left, right])
    nan2 = np.full((arc_segments + 1, 2), np.nan)
    nleft = nan2.copy() if nl is None else nl[::-1].copy()
    nright = nan2.copy() if nr is None else nr.copy()
    # Rim corners (where a face meets the flat top/bottom) are corners.
    nleft[[0, -1]] = np.nan
    nright[[0, -1]] = np.nan
    return pts, np.concatenate([nleft, nright])


def shape_edges(shape: Shape, circle_segments: int = 256, arc_segments: int = 64):
    """(p0, p1, n0, n1, closed) arrays for one shape."""
    if isinstance(shape, Segment):
        pts = np.array([shape.p0, shape.p1], dtype=np.float64)
        _check_lengths(pts[:1], pts[1:], "segment")
        return (*_edges_open(pts), False)
    if isinstance(shape, Polyline):
        pts = np.asarray(shape.points, dtype=np.float64)
        if len(pts) < 2:
            raise GeometryError("polyline.points: needs at least 2 points")
        _check_lengths(pts[:-1], pts[1:], "polyline")
        return (*_edges_open(pts), False)
    if isinstance(shape, Polygon):
        pts = np.asarray(shape.points, dtype=np.float64)
        if len(pts) < 3:
            raise GeometryError("polygon.points: needs at least 3 points")
        _check_lengths(pts, np.roll(pts, -1, axis=0), "polygon")
        if abs(_signed_area(pts)) == 0:
            raise GeometryError("polygon.points: the polygon has zero area")
        return (*_edges_closed(pts), True)
    if isinstance(shape, Box):
        if not (shape.x_max > shape.x_min and shape.y_max > shape.y_min):
            raise GeometryError("box: needs x_max > x_min and y_max > y_min")
        cx, cy = (shape.x_min + shape.x_max) / 2, (shape.y_min + shape.y_max) / 2
        hx, hy = (shape.x_max - shape.x_min) / 2, (shape.y_max - shape.y_min) / 2
        local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        pts = _rot(local, (cx, cy), shape.rotation_deg)
        return (*_edges_closed(pts), True)
    if isinstance(shape, Circle):
        if not shape.radius_m > 0:
            raise GeometryError("circle.radius_m: must be positive")
        a = np.linspace(0, 2 * np.pi, circle_segments, endpoint=False)
        vn = np.stack([np.cos(a), np.sin(a)], axis=1)
        pts = np.asarray(shape.center, dtype=np.float64) + shape.radius_m * vn
        return (*_edges_closed(pts, vn), True)
    if isinstance(shape, Lens):
        pts, vn = lens_outline(shape, arc_segments)
        pts = _rot(pts, shape.center, shape.rotation_deg)
        vn = _rot_vec(vn, shape.rotation_deg)
        # Drop duplicate points where the flat rim has zero length (a face reaching the rim).
        keep = np.linalg.norm(pts - np.roll(pts, -1, axis=0), axis=1) > 1e-12
        return (*_edges_closed(pts[keep], vn[keep]), True)
    if isinstance(shape, Prism):
        if not shape.side_m > 0:
            raise GeometryError("prism.side_m: must be positive")
        R = shape.side_m / math.sqrt(3.0)
        a = np.radians(90.0 + np.array([0.0, 120.0, 240.0]))
        local = R * np.stack([np.cos(a), np.sin(a)], axis=1)
        pts = _rot(local, shape.center, shape.rotation_deg)
        return (*_edges_closed(pts), True)
    raise GeometryError(f"unknown shape type {type(shape).__name__}")


#: Shortest run of consecutive Segment shapes that :func:`flatten_shapes` converts at once.
SEGMENT_RUN_MIN = 8


def _segment_run(shapes, i):
    """(p0, p1, n0, n1, count) of the run of Segment shapes starting at ``shapes[i]``, as
    :func:`shape_edges` gives them one by one, or None (fewer than ``SEGMENT_RUN_MIN``, or
    points that are not plain pairs of numbers: then each shape goes through
    :func:`shape_edges`, which reports the bad one)."""
    k = i
    while k < len(shapes) and type(shapes[k]) is Segment:
        k += 1
    if k - i < SEGMENT_RUN_MIN:
        return None
    try:
        p0 = np.array([sh.p0 for sh in shapes[i:k]], dtype=np.float64)
        p1 = np.array([sh.p1 for sh in shapes[i:k]], dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if p0.shape != (k - i, 2) or p1.shape != (k - i, 2):
        return None
    _check_lengths(p0, p1, "segment")
    d = p1 - p0
    L = np.linalg.norm(d, axis=1)
    n = np.stack([-d[:, 1], d[:, 0]], axis=1) / L[:, None]
    return p0, p1, n, n.copy(), k - i


def flatten_shapes(shapes: Sequence[Shape], circle_segments: int = 256,
                   arc_segments: int = 64) -> SegmentSoup:
    """Flatten a sequence of shapes into one :class:`SegmentSoup`."""
    P0: List[np.ndarray] = []
    P1, N0, N1, MI, SI, CL = [], [], [], [], [], []
    materials: List[Material] = []
    shapes = list(shapes)
    last_mat, last_m = None, -1

    def material_of(mat):
        nonlocal last_mat, last_m
        if mat is last_mat:
            return last_m
        try:
            m = materials.index(mat)
        except ValueError:
            materials.append(mat)
            m = len(materials) - 1
        last_mat, last_m = mat, m
        return m

    i = 0
    while i < len(shapes):
        run = _segment_run(shapes, i)
        if run is not None:
            # A run of plain segments (a Flatland scene is hundreds of them) in one step:
            # the same arrays, element by element, as shape_edges of each.
            p0, p1, n0, n1, k = run
            P0.append(p0)
            P1.append(p1)
            N0.append(n0)
            N1.append(n1)
            MI.append(np.array([material_of(sh.material) for sh in shapes[i:i + k]], np.int32))
            SI.append(np.arange(i, i + k, dtype=np.int32))
            CL.append(np.zeros(k, dtype=bool))
            i += k
            continue
        shape = shapes[i]
        p0, p1, n0, n1, closed = shape_edges(shape, circle_segments, arc_segments)
        m = material_of(shape.material)
        P0.append(p0)
        P1.append(p1)
        N0.append(n0)
        N1.append(n1)
        MI.append(np.full(len(p0), m, dtype=np.int32))
        SI.append(np.full(len(p0), i, dtype=np.int32))
        CL.append(np.full(len(p0), closed, dtype=bool))
        i += 1
    if not P0:
        z = np.zeros((0, 2))
        return SegmentSoup(z, z.copy(), z.copy(), z.copy(), np.zeros(0, np.int32),
                           np.zeros(0, np.int32), (), np.zeros(0, bool))
    return SegmentSoup(np.concatenate(P0), np.concatenate(P1), np.concatenate(N0),
                       np.concatenate(N1), np.concatenate(MI), np.concatenate(SI),
                       tuple(materials), np.concatenate(CL))


#: flatten_scene's memo: the objects tuple (and keywords) -> soup; a few entries.
FLAT_MEMO_SIZE = 4
_FLAT_MEMO = IdentityMemo(FLAT_MEMO_SIZE)


def flatten_scene(scene: Scene, **kw) -> SegmentSoup:
    """The hidden-scene geometry of ``scene`` as segments (the relay wall is not included).

    Memoised on the identity of ``scene.objects`` (an immutable tuple of frozen shapes; the
    memo holds a reference to it, so the id cannot be reused while it is kept): renders of one
    scene object flatten it once. The returned arrays are read-only, shared by those calls.
    """
    objects = scene.objects
    if type(objects) is not tuple:
        return flatten_shapes(objects, **kw)
    hit = _FLAT_MEMO.get(objects, extra=kw)
    if hit is not None:
        return hit
    soup = flatten_shapes(objects, **kw)
    for a in (soup.p0, soup.p1, soup.n0, soup.n1, soup.material_index, soup.shape_index,
              soup.closed):
        a.setflags(write=False)
    return _FLAT_MEMO.put((objects,), soup, extra=dict(kw))
