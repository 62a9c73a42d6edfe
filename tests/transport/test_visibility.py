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


def test_merge_intervals_unions_per_pair():
    from refnlos.transport.tracer import merge_intervals

    pair = np.array([2, 0, 2, 2, 0, 3])
    t = np.array([[0.5, 0.7], [0.1, 0.2], [0.6, 0.9], [0.0, 0.1], [0.2, 0.3], [0.4, 0.4]])
    head, iv = merge_intervals(4, pair, t)
    assert head.tolist() == [[0, 1], [1, 0], [1, 2], [3, 1]]
    np.testing.assert_allclose(iv, [[0.1, 0.3], [0.0, 0.1], [0.5, 0.9], [0.4, 0.4]])


def _connect_arrays(sc):
    """The connect kernel's uploaded arrays of ``sc``: (g, segments (p0, e) float64, cull signs,
    SPADs, interval heads, intervals, wall index, SPAD count)."""
    g = _Run(sc, 1, 0, "connect", None, None, None, None).kernel.g
    spads = g.spads.numpy().reshape(-1, 2).astype(np.float64)
    return (g, g.seg_pe.numpy().reshape(-1, 4).astype(np.float64),
            g.seg_aux.numpy().reshape(-1, 2)[:, 1].astype(np.float64), spads,
            g.occ[0].numpy().reshape(-1, 2), g.occ[1].numpy().reshape(-1, 2),
            g.wall_index(), len(spads))


def _brute_blocked(pe, cull, wall, i, y, nrm, xs):
    """The kernel's any-hit shadow test in float64 NumPy (intersect._segment_hit with the
    spawn offset and shadow length of :mod:`refnlos.transport.rays`), every segment but i
    and the wall."""
    o = y + 1e-6 * nrm
    r = np.linalg.norm(xs - y)
    d = (xs - o) / np.linalg.norm(xs - o)
    P, E = pe[:, :2], pe[:, 2:]
    den = d[0] * E[:, 1] - d[1] * E[:, 0]
    w = P - o
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[:, 0] * E[:, 1] - w[:, 1] * E[:, 0]) / den
        u = (w[:, 0] * d[1] - w[:, 1] * d[0]) / den
    tol = 1e-6 / np.linalg.norm(E, axis=1)
    hit = (den != 0) & (t > 0) & (t < r - 3e-6) & (u >= -tol) & (u <= 1 + tol) & (cull * den <= 0)
    hit[[i, wall]] = False
    return bool(hit.any())


@pytest.mark.parametrize("shape", ["glass circle", "box"])
def test_intervals_decide_as_the_ray_test(shape):
    """Random (segment, SPAD, point) triples: the shadow intervals against an independent
    float64 ray test of every segment. They may differ only for points within ~1 µm of a
    shadow edge (the tolerances): expected share ~1e-5, bound 2e-3 of 4 000 samples
    (measured: 0 for both scenes; the intervals of the glass circle, 256 segments, were
    a BVH traversal before)."""
    from refnlos.scene.model import Box, Circle, Dielectric

    obj = (Circle((0.55, 0.0), 0.15, Dielectric(1.5)) if shape == "glass circle"
           else Box(0.45, 0.6, -0.1, 0.15, Diffuse(0.6)))
    sc = Scene(name="shadow", objects=(Segment((0.0, 0.2), (0.0, -0.2)), obj),
               spads=SpadArray(count=32), capture=CaptureSettings(bounce_min=3, bounce_max=4))
    g, pe, cull, spads, head, iv, wall, S = _connect_arrays(sc)
    rng = np.random.default_rng(5)
    n = bad = blocked = 0
    while n < 4000:
        i, s, u = int(rng.integers(len(pe))), int(rng.integers(S)), float(rng.random())
        A, e, xs = pe[i, :2], pe[i, 2:], spads[s]
        side = e[0] * (xs - A)[1] - e[1] * (xs - A)[0]
        if i == wall or side == 0 or (cull[i] != 0 and cull[i] * side >= 0):
            continue              # the wall, or x_s behind a closed opaque segment
        nrm = np.array([e[1], -e[0]]) / np.linalg.norm(e)
        nrm *= np.sign(np.dot(xs - A, nrm))
        st, c = head[i * S + s]
        assert c <= 16
        x = iv[st:st + c]
        mine = bool(np.any((x[:, 0] <= u) & (u <= x[:, 1])))
        ref = _brute_blocked(pe, cull, wall, i, A + u * e, nrm, xs)
        bad += mine != ref
        blocked += ref
        n += 1
    assert 0.05 < blocked / n < 0.95          # the test sees both outcomes
    assert bad <= 2e-3 * n, bad


@pytest.mark.parametrize("shape", ["box", "bunny"])
def test_visible_spad_table_keeps_every_connection_that_can_deposit(shape):
    """The connection loop's table (tracer.visible_spads) lists, per (segment, side), the
    SPADs a vertex there can connect to.

    - Exactly: a SPAD is left out of a side's list only if it lies behind the segment's line
      seen from that side (by more than SIDE_MARGIN_M) or the pair's one shadow interval is
      [0, 1]; a listed entry carries the pair's first interval and count.
    - Against an independent float64 ray test, random (segment, SPAD, point) triples with
      x_s in front of the point: a free shadow ray has x_s listed, but for rays within ~1 µm
      of a shadow edge, where the intervals and the ray test's tolerances differ: the Bunny
      CSV's sliver segments (~100 µm) make that share ~1e-3 of its free rays (measured: 4 of
      2 138; the box: 0 of 3 000); bound 5e-3.
    - It leaves out what it is for: on the closed box, the SPADs behind each face; on the
      Bunny, its self-shadowed pairs too."""
    from refnlos.scene.model import Box
    from refnlos.transport.tracer import SIDE_MARGIN_M, _VIS_COUNT_BITS

    if shape == "bunny" and PTS is None:
        pytest.skip("Bunny CSV not available")
    obj = (Box(0.45, 0.6, -0.1, 0.15, Diffuse(0.6)) if shape == "box"
           else Polygon(tuple(map(tuple, PTS)), Diffuse(0.5)))
    sc = Scene(name="table", objects=(obj,), spads=SpadArray(count=32),
               capture=CaptureSettings(bounce_min=3, bounce_max=4))
    g, pe, cull, spads, head, iv, wall, S = _connect_arrays(sc)
    ranges = g.occ[2].numpy().reshape(-1, 2)
    entries = g.occ[3].numpy().reshape(-1, 4)
    assert ranges.shape == (2 * len(pe), 2)
    mask = (1 << _VIS_COUNT_BITS) - 1
    for i in range(len(pe)):
        A, e = pe[i, :2], pe[i, 2:]
        h = (e[0] * (spads[:, 1] - A[1]) - e[1] * (spads[:, 0] - A[0])) / np.linalg.norm(e)
        st, c = head[i * S:(i + 1) * S].T
        full = (c == 1) & (iv[np.minimum(st, len(iv) - 1), 0] <= 0) & \
            (iv[np.minimum(st, len(iv) - 1), 1] >= 1)
        for side, sign in ((0, 1.0), (1, -1.0)):
            want = np.ones(S, bool) if i == wall else ~full & (sign * h > -SIDE_MARGIN_M)
            first, count = ranges[2 * i + side]
            row = entries[first:first + count]
            assert row[:, 0].tolist() == np.nonzero(want)[0].tolist(), (i, side)
            for s, ta, tb, w in zip(row[:, 0], *row[:, 1:3].view(np.float32).T, row[:, 3]):
                st_s, c_s = head[i * S + s]
                assert w & mask == min(c_s, mask)
                if 1 <= c_s <= 16:
                    assert (ta, tb) == tuple(iv[st_s]) and w >> _VIS_COUNT_BITS == st_s + 1
    rng = np.random.default_rng(9)
    n = free = missed = 0
    while n < 3000:
        i, s, u = int(rng.integers(len(pe))), int(rng.integers(S)), float(rng.random())
        if i == wall:
            continue
        A, e, xs = pe[i, :2], pe[i, 2:], spads[s]
        y = A + u * e
        nf = np.array([e[1], -e[0]]) / np.linalg.norm(e)
        nf *= np.sign(np.dot(xs - y, nf))          # the side that sees x_s
        if cull[i] != 0 and cull[i] * (e[0] * (xs - A)[1] - e[1] * (xs - A)[0]) >= 0:
            continue                               # the inside of a closed opaque shape
        n += 1
        if _brute_blocked(pe, cull, wall, i, y, nf, xs):
            continue
        free += 1
        first, count = ranges[2 * i + (0 if e[0] * nf[1] - e[1] * nf[0] > 0 else 1)]
        missed += s not in entries[first:first + count, 0]
    assert free > 0.1 * n
    assert missed <= 5e-3 * free, (missed, free)
    listed = ranges[:, 1].sum()
    # box: each face sees the SPADs on one side only; Bunny: also its self-shadowed pairs
    # (measured: 0.60 and 0.45 of the 2 · segments · SPADs of a full loop)
    assert listed <= (0.65 if shape == "box" else 0.5) * 2 * len(pe) * S, listed


@pytest.mark.skipif(not FIG6.is_file(), reason="Flatland's fig6 scene not in the checkout")
def test_visible_spad_table_gives_the_deposits_of_the_full_spad_loop(monkeypatch):
    """fig6 Bunny, connect, same paths, float64 sums on one thread: the connection loop over
    the table's entries deposits exactly what the loop over all 128 SPADs does (the entries
    it skips are fully shadowed or behind the segment: their deposits are masked off)."""
    import refnlos
    from refnlos.transport import setup_cache, tracer

    sc = refnlos.load_scene(FIG6)
    sc = dataclasses.replace(sc, capture=dataclasses.replace(sc.capture, bounce_max=6))
    kw = dict(samples=20_000, seed=5, estimator="connect", threads=1, reproducible=True)
    setup_cache.clear()
    a = render(sc, **kw)
    setup_cache.clear()
    monkeypatch.setattr(tracer, "visible_spads", lambda *args: ())   # no table: every SPAD
    b = render(sc, **kw)
    setup_cache.clear()
    assert b.H.sum() > 0
    np.testing.assert_array_equal(a.H, b.H)
