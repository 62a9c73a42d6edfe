"""Connect-estimator shadow rays decided by per-(segment, SPAD) shadow intervals give the
visibility of the full BVH / brute-force any-hit test (same paths, same H but for the rays that
pass within the hit tests' micrometre tolerances of an occluder's end point)."""
import dataclasses
from pathlib import Path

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
    # The two decide the same for every ray but those passing within ~1 µm (SPAWN_OFFSET_M,
    # SEGMENT_TOL_M) of an occluder's end point, where the interval ends and the ray test's
    # tolerances differ: a share of order 1e-6 m / (segment length) of the connections. Bound:
    # 1e-3 of the H cells and 1e-4 of the L1 norm (measured: Bunny polygon 8 of 53 328
    # cells and 1.6e-5 of L1, fig6 4.6e-5 of L1).
    diff = ~np.isclose(a.H, b.H, rtol=1e-5, atol=1e-6 * b.H.max())
    assert diff.mean() <= 1e-3, diff.sum()
    assert np.abs(a.H - b.H).sum() <= 1e-4 * b.H.sum()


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
    count = run.kernel.g.occ[0].numpy().reshape(-1, 2)[:, 1]
    # Most pairs need a few intervals at most (the point of them), few still use the BVH.
    assert np.mean(count <= 2) > 0.8


FIG6 = Path(__file__).resolve().parents[2] / "scenes" / "flatland" / "article_scenes" / "fig6" \
    / "Non-confocal setup.json"


@pytest.mark.skipif(not FIG6.is_file(), reason="Flatland's fig6 scene not in the checkout")
def test_wall_does_not_block_grazing_shadow_rays():
    """Flatland's fig6 Bunny: SPADs up to the relay wall's ends see the Bunny at grazing
    angles. The wall cannot block a shadow ray to its own point; the BVH's float32 test of a
    grazing ray found it a few micrometres short of the SPAD and darkened the outer SPADs by
    up to 27 % (measured before the fix). The intervals leave the wall out by construction,
    so the two visibilities agree only if the BVH skips it too."""
    import refnlos

    sc = refnlos.load_scene(FIG6)
    _same(dataclasses.replace(sc, capture=dataclasses.replace(sc.capture, bounce_max=4)),
          20_000)


def test_convex_shape_lists_nothing_for_the_spads_it_faces():
    """A convex polygon cannot shadow a ray from its own boundary toward a point its segment
    faces: for every such (segment, SPAD) pair the candidate list is empty (its neighbours lie
    behind the segment's line and are left out), and the render's visibility is still that
    of the BVH."""
    from refnlos.scene.model import Circle

    sc = Scene(name="disc", objects=(Circle((0.3, 0.05), 0.2, Diffuse(0.7)),),
               spads=SpadArray(count=16), capture=CaptureSettings(bounce_min=3, bounce_max=5))
    run = _Run(sc, 1, 0, "connect", None, None, None, None)
    count = run.kernel.g.occ[0].numpy().reshape(-1, 16, 2)[..., 1]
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
