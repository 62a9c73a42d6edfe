"""Flatland's faceting: replace a straight segment by a zig-zag of ``n`` facets.

This reproduces ``SceneGenerator.generateVertices`` of Looking Around Flatland (REFERENCE §10),
which the paper's Figs. 8, 9 and 11 use to study surface detail:

- ``n = int(length_cm / feature_size_cm)``; ``n = 1`` keeps the segment;
- otherwise ``n + 1`` points:

  * horizontal segment (|Δy| < 1e-5 m): x evenly spaced, step s = Δx / n; y alternates
    y0 − |s|/2 (even points), y0 + |s|/2 (odd points);
  * vertical segment (|Δx| < 1e-5 m): y evenly spaced, step s = Δy / n; x alternates
    x0 + |s|/2, x0 − |s|/2;
  * oblique segment: even points on the line at i/n of its length; odd points displaced by
    (−sin a, cos a)·|Δy|/n with a = atan(|Δy| / |Δx|).

Flatland quirks kept for parity (documented, not bugs of this module): the zig-zag of a
horizontal or vertical segment does not pass through the original end points; the oblique
displacement is perpendicular only to segments of positive slope; horizontal points are clamped
to y <= 0.999 (the scene box) when ``y_max`` is given.

Flatland writes the feature size as a label rounded to 4 decimals of a centimetre (``"1.5385
cm"`` for 40 cm / 26) and re-reads it with ``parseInt(40 / 1.5385) = 25``; :func:`facet_count`
with ``label_decimals`` recovers the intended count (26) instead.
"""
from __future__ import annotations

import dataclasses
import math
from typing import List, Optional, Sequence, Tuple

from .errors import SceneError
from .model import (Box, Material, Point, Polygon, Polyline, Prism, Scene, Segment, Shape)

__all__ = ["facet_count", "facet_segment", "facet_chain", "facet_scene", "MAX_FACETS",
           "FLATLAND_MODIFIABLE_SEGMENTS", "FLATLAND_GEOMETRY_LENGTH_M",
           "flatland_modified_objects", "flatland_custom_objects", "flatland_close_box"]

#: Upper limit on facets per segment (guards against a feature size of 1e-9 m).
MAX_FACETS = 100_000
#: Flatland's tests for "horizontal" / "vertical" segments (metres).
AXIS_TOLERANCE_M = 1e-5


def facet_count(length_m: float, feature_size_m: float, *,
                label_decimals: Optional[int] = None, field: str = "feature_size") -> int:
    """Number of facets n for a segment of ``length_m`` and a feature size ``feature_size_m``.

    ``n = floor(length / feature_size)`` computed with a relative epsilon of 1e-9 (so a 40 cm
    feature on a 40 cm line gives 1), at least 1. With ``label_decimals`` the feature size is
    taken to be a label rounded to that many decimals of a centimetre (Flatland writes 4): if an
    integer n makes ``length_cm / n`` round to the label, that n is returned.

    Raises
    ------
    SceneError : non-positive or non-finite inputs, or more than :data:`MAX_FACETS` facets.
    """
    if not (isinstance(feature_size_m, (int, float)) and math.isfinite(feature_size_m)
            and feature_size_m > 0):
        raise SceneError("must be a positive length", field=field, value=feature_size_m)
    if not (math.isfinite(length_m) and length_m > 0):
        raise SceneError("the segment to facet must have a positive, finite length",
                         field=field, value=length_m)
    x = length_m / feature_size_m
    n = None
    if label_decimals is not None and math.isfinite(x):
        cand = max(1, int(round(x)))
        tol = 0.5 * 10.0 ** (-label_decimals) + 1e-9
        if abs(length_m * 100.0 / cand - feature_size_m * 100.0) <= tol:
            n = cand
    if n is None:
        if not math.isfinite(x) or x > 10 * MAX_FACETS:
            n = MAX_FACETS + 1
        else:
            n = max(1, int(math.floor(x * (1.0 + 1e-9))))
    if n > MAX_FACETS:
        raise SceneError(f"gives more than {MAX_FACETS} facets on a {length_m:.6g} m segment",
                         field=field, value=feature_size_m, fix="use a larger feature size")
    return n


def facet_segment(p0: Point, p1: Point, feature_size_m: Optional[float] = None, *,
                  n_facets: Optional[int] = None, y_max: Optional[float] = None,
                  label_decimals: Optional[int] = None) -> Tuple[Point, ...]:
    """The zig-zag points replacing the segment ``p0``–``p1`` (Flatland's rule, module doc).

    Parameters
    ----------
    p0, p1 : end points (metres).
    feature_size_m : feature size; gives ``n = facet_count(length, feature_size_m)``.
    n_facets : the facet count n directly (overrides ``feature_size_m``; Flatland uses one n
        for all segments of a modified built-in scene).
    y_max : clamp the y of horizontal zig-zags (Flatland: 0.999).
    label_decimals : see :func:`facet_count`.

    Returns
    -------
    ``(p0, p1)`` when n = 1, otherwise n + 1 points.
    """
    x0, y0 = float(p0[0]), float(p0[1])
    x1, y1 = float(p1[0]), float(p1[1])
    if n_facets is None:
        if feature_size_m is None:
            raise SceneError("give feature_size_m or n_facets", field="feature_size")
        n = facet_count(math.hypot(x1 - x0, y1 - y0), feature_size_m,
                        label_decimals=label_decimals)
    else:
        if isinstance(n_facets, bool) or not isinstance(n_facets, int) or not (
                1 <= n_facets <= MAX_FACETS):
            raise SceneError(f"must be an integer in [1, {MAX_FACETS}]", field="n_facets",
                             value=n_facets)
        n = n_facets
    if n == 1:
        return ((x0, y0), (x1, y1))
    dx, dy = x1 - x0, y1 - y0
    ts = [i / n for i in range(n + 1)]
    if abs(dy) < AXIS_TOLERANCE_M:
        s = abs(dx) / n
        lo, hi = y0 - s / 2, y0 + s / 2
        if y_max is not None:
            lo, hi = min(y_max, lo), min(y_max, hi)
        return tuple((x0 + t * dx, lo if i % 2 == 0 else hi) for i, t in enumerate(ts))
    s = abs(dy) / n
    if abs(dx) < AXIS_TOLERANCE_M:
        return tuple((x0 + s / 2 if i % 2 == 0 else x0 - s / 2, y0 + t * dy)
                     for i, t in enumerate(ts))
    a = math.atan(abs(dy) / abs(dx))
    ox, oy = -abs(math.sin(a) * s), math.cos(a) * s
    return tuple((x0 + t * dx + (ox if i % 2 else 0.0), y0 + t * dy + (oy if i % 2 else 0.0))
                 for i, t in enumerate(ts))


def _dedupe(points: Sequence[Point], closed: bool) -> List[Point]:
    out: List[Point] = []
    for p in points:
        if out and math.dist(out[-1], p) <= 1e-12:
            continue
        out.append(p)
    if closed and len(out) > 1 and math.dist(out[0], out[-1]) <= 1e-12:
        out.pop()
    return out


def facet_chain(points: Sequence[Point], feature_size_m: float, *, closed: bool,
                y_max: Optional[float] = None) -> Tuple[Point, ...]:
    """Facet every edge of a chain (each with its own n) and join the zig-zags in order; the
    end of one zig-zag connects straight to the start of the next (as Flatland closes a faceted
    box)."""
    pts = list(points)
    edges = list(zip(pts, pts[1:] + pts[:1])) if closed else list(zip(pts[:-1], pts[1:]))
    out: List[Point] = []
    for a, b in edges:
        out.extend(facet_segment(a, b, feature_size_m, y_max=y_max))
    return tuple(_dedupe(out, closed))


def _box_corners(b: Box) -> Tuple[Point, ...]:
    cx, cy = (b.x_min + b.x_max) / 2, (b.y_min + b.y_max) / 2
    hx, hy = (b.x_max - b.x_min) / 2, (b.y_max - b.y_min) / 2
    c, s = math.cos(math.radians(b.rotation_deg)), math.sin(math.radians(b.rotation_deg))
    return tuple((cx + c * x - s * y, cy + s * x + c * y)
                 for x, y in ((-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)))


def _prism_corners(p: Prism) -> Tuple[Point, ...]:
    R = p.side_m / math.sqrt(3.0)
    out = []
    for k in range(3):
        a = math.radians(90.0 + 120.0 * k + p.rotation_deg)
        out.append((p.center[0] + R * math.cos(a), p.center[1] + R * math.sin(a)))
    return tuple(out)


def facet_shape(shape: Shape, feature_size_m: float, material: Optional[Material] = None,
                y_max: Optional[float] = None) -> Shape:
    """One shape faceted (segments, polylines, polygons, boxes and prisms; circles and lenses
    are returned unchanged), with ``material`` applied if given."""
    mat = shape.material if material is None else material
    if isinstance(shape, Segment):
        pts = facet_segment(shape.p0, shape.p1, feature_size_m, y_max=y_max)
        if len(pts) == 2:
            return dataclasses.replace(shape, material=mat)
        return Polyline(points=pts, material=mat)
    if isinstance(shape, Polyline):
        return Polyline(points=facet_chain(shape.points, feature_size_m, closed=False,
                                           y_max=y_max), material=mat)
    if isinstance(shape, (Polygon, Box, Prism)):
        corners = (shape.points if isinstance(shape, Polygon) else
                   _box_corners(shape) if isinstance(shape, Box) else _prism_corners(shape))
        pts = facet_chain(corners, feature_size_m, closed=True, y_max=y_max)
        if len(pts) == len(corners) and not isinstance(shape, Polygon):
            return dataclasses.replace(shape, material=mat)  # nothing faceted
        return Polygon(points=pts, material=mat)
    return dataclasses.replace(shape, material=mat)


def facet_scene(scene: Scene, feature_size_m: float, material: Optional[Material] = None,
                *, y_max: Optional[float] = None) -> Scene:
    """A copy of ``scene`` whose hidden geometry is faceted with ``feature_size_m`` (each edge
    gets its own n = int(length / feature_size)), with ``material`` applied to every hidden
    object if given. Circles and lenses are kept (faceting is defined for straight edges)."""
    objs = tuple(facet_shape(s, feature_size_m, material, y_max) for s in scene.objects)
    return scene.replace(objects=objs)


# --------------------------------------------------------------------------------------------
# Flatland's modified built-in scenes ("<name> modified") and custom scenes
# --------------------------------------------------------------------------------------------

#: The segments Flatland facets for "<name> modified" (config.vertices, in Flatland's order).
FLATLAND_MODIFIABLE_SEGMENTS = {
    "Line": (((0.0, 0.2), (0.0, -0.2)),),
    "Box": (((0.0, 0.2), (0.0, -0.2)), ((0.0, -0.2), (-0.2, -0.2)),
            ((-0.2, -0.2), (-0.2, 0.2)), ((-0.2, 0.2), (0.0, 0.2))),
    "Three segments": (((0.0, 0.2), (0.0, -0.2)), ((0.2, 0.54641), (0.0, 0.2)),
                       ((0.0, -0.2), (-0.2, -0.54641))),
    "Infinity mirror": (((0.4, 0.2), (0.4, -0.2)),),
    "Rotated segment": (((0.5355, 0.2349), (0.3645, -0.2349)),),
    "Two boxes": (((0.125, 0.1), (0.125, 0.4)), ((0.125, 0.4), (0.25, 0.4)),
                  ((0.25, 0.4), (0.25, 0.1)), ((0.25, 0.1), (0.125, 0.1)),
                  ((-0.325, -0.25), (-0.25, -0.5)), ((-0.25, -0.5), (-0.325, -0.75)),
                  ((-0.325, -0.75), (-0.575, -0.325)), ((-0.575, -0.325), (-0.325, -0.25))),
}

#: The length Flatland uses to turn a feature size into n for each modifiable scene
#: (``getSceneGeometryLength``); one n is then used for every segment of the scene.
FLATLAND_GEOMETRY_LENGTH_M = {"Line": 0.4, "Box": 0.4, "Three segments": 0.4,
                              "Infinity mirror": 0.4, "Rotated segment": 0.5, "Two boxes": 0.5}

FLATLAND_Y_MAX = 0.999


def flatland_modified_objects(base_name: str, n_facets: int,
                              material: Material) -> Tuple[Shape, ...]:
    """The hidden geometry of Flatland's ``"<base_name> modified"`` with ``n_facets`` facets.

    Box: its two vertical sides are faceted and joined by straight top/bottom edges (one closed
    polygon); every other scene: each segment becomes its own zig-zag polyline (a segment when
    n = 1).
    """
    segs = FLATLAND_MODIFIABLE_SEGMENTS[base_name]
    if base_name == "Box":
        a = facet_segment(*segs[0], n_facets=n_facets, y_max=FLATLAND_Y_MAX)
        b = facet_segment(*segs[2], n_facets=n_facets, y_max=FLATLAND_Y_MAX)
        return (Polygon(points=tuple(_dedupe(a + b, True)), material=material),)
    out: List[Shape] = []
    for p0, p1 in segs:
        pts = facet_segment(p0, p1, n_facets=n_facets, y_max=FLATLAND_Y_MAX)
        out.append(Segment(p0=pts[0], p1=pts[1], material=material) if len(pts) == 2
                   else Polyline(points=pts, material=material))
    return tuple(out)


def flatland_close_box(v1: Point, v2: Point, width_m: float) -> Tuple[Point, Point, Point, Point]:
    """Flatland's ``closeBox``: the rectangle with side v1–v2 and the other two sides of length
    ``width_m`` along the right normal (Δy, −Δx) of v1→v2: (v1, v2, v3, v4)."""
    dx, dy = v2[0] - v1[0], v2[1] - v1[1]
    L = math.hypot(dx, dy)
    ox, oy = dy / L * width_m, -dx / L * width_m
    return (tuple(v1), tuple(v2), (v2[0] + ox, v2[1] + oy), (v1[0] + ox, v1[1] + oy))


def flatland_custom_objects(v1: Point, v2: Point, box_width_m: float, n_facets: int,
                            material: Material) -> Tuple[Shape, ...]:
    """Flatland's ``"Custom"`` scene: the segment v1–v2 faceted, or (``box_width_m`` > 1e-5) a
    box closed from it whose side v1–v2 and opposite side v3–v4 are faceted."""
    if box_width_m <= AXIS_TOLERANCE_M:
        pts = facet_segment(v1, v2, n_facets=n_facets, y_max=FLATLAND_Y_MAX)
        if len(pts) == 2:
            return (Segment(p0=pts[0], p1=pts[1], material=material),)
        return (Polyline(points=pts, material=material),)
    c1, c2, c3, c4 = flatland_close_box(v1, v2, box_width_m)
    a = facet_segment(c1, c2, n_facets=n_facets, y_max=FLATLAND_Y_MAX)
    b = facet_segment(c3, c4, n_facets=n_facets, y_max=FLATLAND_Y_MAX)
    return (Polygon(points=tuple(_dedupe(a + b, True)), material=material),)
