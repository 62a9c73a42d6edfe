"""Connect-estimator shadow rays through per-(segment, SPAD) occluder lists give exactly the
visibility of the full BVH / brute-force any-hit test (same paths, same H)."""
import numpy as np
import pytest

from refnlos.scene.model import CaptureSettings, Diffuse, Polygon, Scene, Segment, SpadArray
from refnlos.transport import render
from refnlos.transport.render import _Run

from _bunny import bunny_polygon_points

PTS = bunny_polygon_points()


def _same(sc, samples, **kw):
    a = render(sc, samples=samples, seed=4, estimator="connect", **kw)
    b = render(sc, samples=samples, seed=4, estimator="connect", occluder_lists=False, **kw)
    assert a.H.sum() > 0
    np.testing.assert_allclose(a.H, b.H, rtol=1e-5, atol=1e-6 * b.H.max())


def test_shadowing_segments_same_as_bvh():
    # Two facing segments, one shadowing the other (brute-force intersection).
    sc = Scene(name="two", objects=(Segment((0.5355, 0.2349), (0.3645, -0.2349)),
                                    Segment((0.0, 0.2), (0.0, -0.2)),
                                    Segment((0.7, 0.05), (0.7, -0.05))),
               spads=SpadArray(count=16), capture=CaptureSettings(bounce_min=3, bounce_max=5))
    _same(sc, 60_000)
    _same(sc, 4_000, mode="confocal")


@pytest.mark.skipif(PTS is None, reason="Bunny CSV not available")
def test_bunny_same_as_bvh():
    sc = Scene(name="bunny", objects=(Polygon(tuple(map(tuple, PTS)), Diffuse(0.5)),),
               spads=SpadArray(count=16), capture=CaptureSettings(bounce_min=3, bounce_max=6))
    _same(sc, 20_000)
    run = _Run(sc, 1, 0, "connect", None, None, None, None)
    count = run.kernel.g.occ[0].numpy()
    # Most pairs need at most the list (the point of it), some still use the BVH.
    assert np.mean(count <= 8) > 0.8


def test_convex_shape_lists_nothing_for_the_spads_it_faces():
    """A convex polygon cannot shadow a ray from its own boundary toward a point its segment
    faces: for every such (segment, SPAD) pair the candidate list is empty (its neighbours lie
    behind the segment's line and are left out), and the render's visibility is still that
    of the BVH."""
    from refnlos.scene.model import Circle

    sc = Scene(name="disc", objects=(Circle((0.3, 0.05), 0.2, Diffuse(0.7)),),
               spads=SpadArray(count=16), capture=CaptureSettings(bounce_min=3, bounce_max=5))
    run = _Run(sc, 1, 0, "connect", None, None, None, None)
    count = run.kernel.g.occ[0].numpy().reshape(-1, 16)
    sd = run.sd
    order = sd.bvh.order if sd.bvh is not None else np.arange(len(sd.p0))
    faced = 0
    for i, k in enumerate(order):
        if k == sd.wall_id:
            continue
        mid = sd.p0[k] + 0.5 * sd.e[k]
        out = mid - np.array([0.3, 0.05])                 # outward normal of a disc segment
        front = (sd.spads - mid) @ out > 1e-9
        assert np.all(count[i][front] == 0), (i, count[i][front])
        faced += int(front.sum())
    assert faced > 0.3 * count.size
    _same(sc, 20_000)
