"""No ray leaks through the closed Bunny polygon (779 segments; the BVH, and the direction cells
of rays that start on the relay wall) or a tessellated circle."""
import numpy as np
import pytest
from matplotlib.path import Path

from refnlos.scene.model import (CaptureSettings, Circle, Diffuse, Polygon, RelayWall, Scene,
                                 SpadArray)
from refnlos.transport import render
from refnlos.transport.intersect import NO_HIT, intersect, intersect_cells
from refnlos.transport.render import _Run

from _bunny import bunny_polygon_points

PTS = bunny_polygon_points()
needs_bunny = pytest.mark.skipif(PTS is None, reason="Bunny CSV not available")


def _scene(obj):
    return Scene(name="leak", objects=(obj,), spads=SpadArray(count=8),
                 capture=CaptureSettings(bounce_min=3, bounce_max=11, n_bins=4000))


def _interior_points(poly_pts, n, rng):
    """n uniform points inside the polygon (rejection sampling in its bounding box)."""
    lo, hi = poly_pts.min(0), poly_pts.max(0)
    path = Path(poly_pts)
    pts = np.zeros((0, 2))
    while len(pts) < n:
        c = rng.uniform(lo, hi, size=(2 * n, 2))
        pts = np.concatenate([pts, c[path.contains_points(c)]])
    return pts[:n]


def _rays_to(T, orig, targets):
    """Dr.Jit origins and unit directions of the rays orig → targets, and their lengths."""
    dvec = targets - orig
    dist = np.linalg.norm(dvec, axis=1)
    dvec /= dist[:, None]
    F = lambda a: T.Float(a.astype(np.float32))
    return (T.Array2f(F(orig[:, 0]), F(orig[:, 1])), T.Array2f(F(dvec[:, 0]), F(dvec[:, 1])),
            dist)


def _leaks_from_outside(obj, poly_pts, n_rays, seed):
    """Rays from a circle around the shape aimed at interior points: every ray must hit the
    boundary before reaching its target. Returns (leaks, rays)."""
    run = _Run(_scene(obj), 1, 0, "vicinity", None, None, None, None)
    T, g = run.T, run.kernel.g
    assert (g.bvh is not None) == (len(poly_pts) + 1 > 24)
    rng = np.random.default_rng(seed)
    targets = _interior_points(poly_pts, n_rays, rng)
    centre = 0.5 * (poly_pts.min(0) + poly_pts.max(0))
    phi = rng.uniform(0, 2 * np.pi, n_rays)
    o, d, dist = _rays_to(T, centre + 1.0 * np.stack([np.cos(phi), np.sin(phi)], 1), targets)
    t, idx, _ = intersect(g, o, d, T.Float(np.full(n_rays, 10.0, np.float32)), T.UInt32(NO_HIT),
                          T.Bool(np.ones(n_rays, bool)))
    t, idx = t.numpy(), idx.numpy()
    leak = (idx == NO_HIT) | (t > dist + 1e-4)
    return int(leak.sum()), n_rays


def _leaks_from_wall(poly_pts, n_rays, seed):
    """Rays spawned on the relay wall as the tracer spawns them (a wall point, 1 µm off it),
    aimed at interior points of the Bunny, through the direction cells. Returns leaks."""
    run = _Run(_scene(Polygon(tuple(map(tuple, poly_pts)), Diffuse(0.5))), 1, 0, "vicinity",
               None, None, None, None, cells=True)
    T, g, sd = run.T, run.kernel.g, run.kernel.sd
    assert g.cells is not None
    wall = int(np.nonzero(sd.bvh.order == sd.wall_id)[0][0])
    rng = np.random.default_rng(seed)
    targets = _interior_points(poly_pts, n_rays, rng)
    u = rng.uniform(1e-4, 1 - 1e-4, n_rays)
    o, d, dist = _rays_to(T, sd.p0[sd.wall_id] + u[:, None] * sd.e[sd.wall_id] + 1e-6 * sd.wall_n,
                          targets)
    F = lambda a: T.Float(a.astype(np.float32))
    seg = T.UInt32(np.full(n_rays, wall, np.uint32))
    t, idx, _ = intersect_cells(g, o, d, F(np.full(n_rays, 10.0)), seg, F(u),
                                T.Bool(np.ones(n_rays, bool)))
    t, idx = t.numpy(), idx.numpy()
    return int(((idx == NO_HIT) | (t > dist + 1e-4)).sum())


@needs_bunny
def test_no_leak_into_bunny_from_the_wall_1e6():
    assert _leaks_from_wall(PTS, 1_000_000, 7) == 0


@needs_bunny
@pytest.mark.slow
def test_no_leak_into_bunny_from_the_wall_1e7():
    assert sum(_leaks_from_wall(PTS, 1_000_000, 200 + s) for s in range(10)) == 0


@needs_bunny
def test_no_leak_into_bunny_1e6():
    leaks, n = _leaks_from_outside(Polygon(tuple(map(tuple, PTS)), Diffuse(0.5)), PTS,
                                   1_000_000, 1)
    assert leaks == 0, f"{leaks} of {n} rays leaked"


@needs_bunny
@pytest.mark.slow
def test_no_leak_into_bunny_1e7():
    total = 0
    for s in range(10):
        leaks, _ = _leaks_from_outside(Polygon(tuple(map(tuple, PTS)), Diffuse(0.5)), PTS,
                                       1_000_000, 100 + s)
        total += leaks
    assert total == 0


@needs_bunny
def test_bunny_in_closed_white_enclosure_loses_no_path():
    """Multi-bounce diffuse paths around the Bunny (spawn offsets at its 779 vertices) inside a
    closed albedo-1 enclosure: the flux arriving at every vertex stays exactly 1 (no path
    escapes through a gap or is absorbed by a self-hit), and no vertex is on the inside of the
    Bunny."""
    box = Polygon(((1.25, 1.0), (-0.8, 1.0), (-0.8, -1.0), (1.25, -1.0)), Diffuse(1.0))
    bunny = Polygon(tuple(map(tuple, PTS)), Diffuse(1.0))
    sc = Scene(name="leak", objects=(box, bunny), spads=SpadArray(count=8),
               wall=RelayWall(material=Diffuse(1.0)),
               capture=CaptureSettings(bounce_min=1, bounce_max=11, n_bins=100000))
    cap = render(sc, samples=300_000, seed=2, estimator="vicinity", tally=True)
    flux = np.array(cap.metadata["flux_per_bounce"])[1:12]
    np.testing.assert_allclose(flux, 1.0, rtol=2e-4)
    assert cap.metadata["inside_hits"] == 0


def test_no_leak_into_circle():
    c = Circle((0.3, 0.1), 0.25, Diffuse(0.5))
    a = np.linspace(0, 2 * np.pi, 256, endpoint=False)
    pts = np.array([0.3, 0.1]) + 0.25 * np.stack([np.cos(a), np.sin(a)], 1)
    leaks, n = _leaks_from_outside(c, pts, 200_000, 3)
    assert leaks == 0
