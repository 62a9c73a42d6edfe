"""Fluence pictures: the 2D point-source law φ = P / (2π r), power in flight per time gate,
and a lossless mirror enclosure."""
import numpy as np

from refnlos.scene.model import Mirror, Polygon, PointEmitter, BeamEmitter, Scene, SceneBounds
from refnlos.transport import render_fluence

BOUNDS = SceneBounds(half_size=(1.0, 1.0))


def _radius_grid(n):
    ys, xs = np.mgrid[0:n, 0:n]
    h = 2.0 / n
    return np.hypot(-1 + (xs + 0.5) * h, 1 - (ys + 0.5) * h)


def test_point_source_inverse_r():
    sc = Scene(name="pt", wall=None, emitters=(PointEmitter((0.0, 0.0), 2.0),), bounds=BOUNDS)
    img = render_fluence(sc, resolution=(100, 100), samples=1_000_000, seed=1)
    r = _radius_grid(100)
    for r0 in (0.2, 0.5, 0.8):
        ring = np.abs(r - r0) < 0.03
        np.testing.assert_allclose(img[ring].mean(), 2.0 / (2 * np.pi * r0), rtol=0.02)


def test_time_gates_hold_the_power_in_flight():
    sc = Scene(name="pt", wall=None, emitters=(PointEmitter((0.0, 0.0), 1.0),), bounds=BOUNDS)
    g = render_fluence(sc, resolution=(80, 80), samples=400_000, seed=2,
                       time_gates=[0.3, 0.9, 1.6])
    area = (2.0 / 80) ** 2
    power = g.sum(axis=(1, 2)) * area
    # Before the light reaches the absorbing box (0.3, 0.9): all of it; at 1.6 only the
    # fraction of directions whose exit distance exceeds 1.6: 1 - 4 acos(1/1.6) / (2π)... see
    # geometry: exit distance 1/max(|cos|, |sin|) > 1.6 for no direction beyond sqrt(2).
    np.testing.assert_allclose(power[:2], 1.0, rtol=1e-3)
    assert power[2] == 0.0
    # The snapshot at 0.3 is a ring of radius 0.3.
    r = _radius_grid(80)
    assert g[0][np.abs(r - 0.3) > 0.05].sum() == 0.0


def test_mirror_enclosure_keeps_the_light():
    """A beam in a closed mirror square: every path bounces max_bounces times, so the total
    track length per path is exact: ∫ φ dA = P · (total path length)."""
    sq = Polygon(((-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (-0.5, 0.5)), Mirror(1.0))
    sc = Scene(name="mir", wall=None, objects=(sq,), bounds=BOUNDS,
               emitters=(BeamEmitter((0.0, 0.0), direction_deg=0.0, width_m=0.2),))
    img = render_fluence(sc, resolution=(100, 100), samples=200_000, seed=3, max_bounces=5)
    total = img.sum() * (2.0 / 100) ** 2
    # From x = 0 to the right wall (0.5), then 5 bounces of 1.0 each (horizontal beam)... the
    # 6th segment (after the 5th bounce) is not traced: 0.5 + 4 * 1.0 + 1.0.
    np.testing.assert_allclose(total, 0.5 + 5 * 1.0, rtol=2e-3)
