"""Flatland faceting: facet counts and zig-zag geometry checked against closed forms."""
import math

import numpy as np
import pytest

from refnlos.scene import (Box, Diffuse, Mirror, Polygon, Polyline, Scene, SceneError, Segment,
                           facet_count, facet_scene, facet_segment)
from refnlos.scene.facets import (MAX_FACETS, flatland_custom_objects,
                                  flatland_modified_objects)
from refnlos.scene.geometry import flatten_shapes


def _length(points):
    p = np.asarray(points)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def _dist_to_line(p, a, b):
    (x, y), (ax, ay), (bx, by) = p, a, b
    return abs((bx - ax) * (ay - y) - (ax - x) * (by - ay)) / math.hypot(bx - ax, by - ay)


@pytest.mark.parametrize("length, fs, n", [
    (0.4, 0.4, 1),          # "40.0000 cm" on the 40 cm line keeps the segment
    (0.4, 0.1, 4), (0.3, 0.1, 3),     # 0.3 / 0.1 = 2.9999999999999996 in floating point
    (0.4, 0.02, 20), (1.5, 0.05, 30), (0.4, 0.5, 1), (0.4, 0.15, 2),
])
def test_facet_count(length, fs, n):
    assert facet_count(length, fs) == n


@pytest.mark.parametrize("length_cm, label_cm, intended", [
    (40.0, 1.5385, 26), (150.0, 1.4706, 102), (40.0, 3.3333, 12), (40.0, 10.0, 4),
    (40.0, 40.0, 1), (150.0, 150.0, 1), (150.0, 5.0, 30),
])
def test_facet_count_recovers_flatland_labels(length_cm, label_cm, intended):
    # Flatland writes (length_cm / n).toFixed(4); the intended n is the one whose label matches.
    assert round(length_cm / intended, 4) == label_cm
    assert facet_count(length_cm / 100, label_cm / 100, label_decimals=4) == intended


def test_facet_count_limits():
    with pytest.raises(SceneError, match="feature_size"):
        facet_count(0.4, 0.0)
    with pytest.raises(SceneError, match="facets"):
        facet_count(0.4, 0.4 / (MAX_FACETS + 5))


def test_vertical_zigzag_is_flatlands():
    pts = facet_segment((0.0, 0.2), (0.0, -0.2), 0.1)  # n = 4, step 0.1, offset 0.05
    expected = [(0.05, 0.2), (-0.05, 0.1), (0.05, 0.0), (-0.05, -0.1), (0.05, -0.2)]
    assert np.allclose(pts, expected, atol=1e-15)


def test_horizontal_zigzag_fig9():
    n = 102
    pts = facet_segment((0.0, 0.8), (-1.5, 0.8), n_facets=n)
    assert len(pts) == n + 1
    s = 1.5 / n
    p = np.asarray(pts)
    assert np.allclose(p[:, 0], np.linspace(0.0, -1.5, n + 1), atol=1e-14)
    assert np.allclose(p[0::2, 1], 0.8 - s / 2) and np.allclose(p[1::2, 1], 0.8 + s / 2)
    # every facet is a 45-degree edge: total length sqrt(2) * 1.5 m
    assert _length(pts) == pytest.approx(math.sqrt(2) * 1.5, rel=1e-12)


def test_horizontal_clamp():
    pts = facet_segment((0.0, 0.999), (-0.4, 0.999), n_facets=4, y_max=0.999)
    assert max(p[1] for p in pts) == 0.999


@pytest.mark.parametrize("p0, p1", [((0.2, 0.54641), (0.0, 0.2)), ((0.0, -0.2), (-0.2, -0.54641)),
                                    ((0.5355, 0.2349), (0.3645, -0.2349))])
@pytest.mark.parametrize("n", [2, 7, 26])
def test_oblique_zigzag(p0, p1, n):
    pts = facet_segment(p0, p1, n_facets=n)
    assert len(pts) == n + 1
    dy = abs(p1[1] - p0[1])
    L = math.dist(p0, p1)
    for i, p in enumerate(pts):
        on_line = (p0[0] + i / n * (p1[0] - p0[0]), p0[1] + i / n * (p1[1] - p0[1]))
        if i % 2 == 0:
            assert p == pytest.approx(on_line, abs=1e-14)
        else:  # displaced perpendicular (positive slopes) by one y step |dy| / n
            assert math.dist(p, on_line) == pytest.approx(dy / n, rel=1e-12)
            assert _dist_to_line(p, p0, p1) == pytest.approx(dy / n, rel=1e-9)
    # each facet: (L/n along the line, |dy|/n across) -> total sqrt(L^2 + dy^2)
    assert _length(pts) == pytest.approx(math.hypot(L, dy), rel=1e-12)


def test_modified_objects_counts():
    m = Diffuse(0.5)
    objs = flatland_modified_objects("Three segments", 26, m)
    assert [type(o) for o in objs] == [Polyline] * 3
    assert [len(o.points) for o in objs] == [27, 27, 27]
    box = flatland_modified_objects("Box", 5, m)
    assert len(box) == 1 and isinstance(box[0], Polygon) and len(box[0].points) == 2 * 6
    two = flatland_modified_objects("Two boxes", 3, m)
    assert len(two) == 8 and all(len(o.points) == 4 for o in two)
    # every result can be flattened (no zero-length edges) and carries the material
    soup = flatten_shapes(objs + box + two)
    assert len(soup) == 3 * 26 + 12 + 8 * 3
    assert soup.materials == (m,)


def test_custom_box():
    m = Mirror()
    (poly,) = flatland_custom_objects((0.0, 0.0), (0.4, 0.0), 0.1, 4, m)
    assert isinstance(poly, Polygon) and len(poly.points) == 10
    # the opposite side lies 0.1 m along the right normal (dy, -dx) -> y = -0.1
    assert min(p[1] for p in poly.points) == pytest.approx(-0.1 - 0.05, abs=1e-12)
    (seg,) = flatland_custom_objects((0.0, 0.8), (-1.5, 0.8), 0.0, 1, m)
    assert seg == Segment((0.0, 0.8), (-1.5, 0.8), m)


def test_facet_scene_generic():
    scene = Scene(objects=(Segment((0.0, 0.2), (0.0, -0.2)), Box(-0.2, 0.0, -0.2, 0.2),
                           Segment((0.0, 0.0), (0.05, 0.0))))
    out = facet_scene(scene, 0.1, material=Mirror())
    a, b, c = out.objects
    assert isinstance(a, Polyline) and len(a.points) == 5
    # box: 4 sides of 0.2/0.4/0.2/0.4 m -> 2, 4, 2, 4 facets -> 3+5+3+5 = 16 points, none shared
    assert isinstance(b, Polygon) and len(b.points) == 16
    assert c == Segment((0.0, 0.0), (0.05, 0.0), Mirror())  # shorter than a feature: kept
    assert all(o.material == Mirror() for o in out.objects)
    flatten_shapes(out.objects)
