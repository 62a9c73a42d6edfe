"""The threaded BVH: structural invariants of both builds, and closest hits identical to brute
force (same segment, same t and u to float32 rounding) for rays leaving the Bunny's surface and
rays from the relay wall — the two ray populations of an NLOS render."""
import numpy as np
import pytest

from refnlos.scene.model import CaptureSettings, Diffuse, Polygon, Scene, SpadArray
from refnlos.transport import bvh as _bvh
from refnlos.transport.intersect import NO_HIT, intersect, intersect_brute_force
from refnlos.transport.render import _Run

from _bunny import bunny_polygon_points

PTS = bunny_polygon_points()
needs_bunny = pytest.mark.skipif(PTS is None, reason="Bunny CSV not available")


def _random_segments(n, seed):
    rng = np.random.default_rng(seed)
    p0 = rng.uniform(-1, 1, (n, 2))
    p1 = p0 + rng.normal(0, 0.05, (n, 2))
    return p0, p1


@pytest.mark.parametrize("method", ["sah", "median"])
@pytest.mark.parametrize("n", [1, 2, 7, 300])
def test_build_invariants(method, n):
    p0, p1 = _random_segments(n, n)
    t = _bvh.build(p0, p1, method=method)
    nn = t.n_nodes
    assert sorted(t.order.tolist()) == list(range(n))   # every segment in exactly one leaf
    for q in range(4):
        sl = slice(q * nn, (q + 1) * nn)
        box, cnt, st, esc = t.box[sl], t.count[sl], t.start[sl], t.escape[sl].astype(int)
        assert cnt.sum() == n and cnt.max() <= _bvh.LEAF_SIZE
        assert esc[0] == (q + 1) * nn                      # the root escapes to the layout end
        for i in range(nn):
            e = esc[i] - q * nn
            assert i < e <= nn
            # pre-order: the subtree of i is [i, escape); every box in it lies inside box i
            sub = box[i:e]
            assert np.all(sub[:, :2] >= box[i, :2] - 1e-12)
            assert np.all(sub[:, 2:] <= box[i, 2:] + 1e-12)
            if cnt[i]:
                assert e == i + 1                          # leaves have no children
                segs = t.order[st[i]:st[i] + cnt[i]]
                lo = np.minimum(p0[segs], p1[segs]).min(0)
                hi = np.maximum(p0[segs], p1[segs]).max(0)
                assert np.all(lo >= box[i, :2]) and np.all(hi <= box[i, 2:])


def test_build_rejects_bad_leaf_size():
    p0, p1 = _random_segments(4, 0)
    with pytest.raises(ValueError, match="leaf_size"):
        _bvh.build(p0, p1, leaf_size=0)
    with pytest.raises(ValueError, match="method"):
        _bvh.build(p0, p1, method="grid")


def test_sah_visits_fewer_boxes_than_median_on_bunny():
    if PTS is None:
        pytest.skip("Bunny CSV not available")
    p0, p1 = PTS, np.roll(PTS, -1, axis=0)
    # Expected traversal work for random lines ∝ Σ perimeter of inner boxes (+ leaf tests).
    cost = {}
    for m in ("sah", "median"):
        t = _bvh.build(p0, p1, method=m)
        b = t.box[:t.n_nodes]
        per = 2 * ((b[:, 2] - b[:, 0]) + (b[:, 3] - b[:, 1]))
        c = t.count[:t.n_nodes]
        cost[m] = float(np.sum(per * np.where(c > 0, c, 1.0)))
    assert cost["sah"] < cost["median"]


def _rays(sd, n, seed):
    """Cosine-distributed rays from random points of the hidden segments (outward side) and
    from random wall points (front side); returns origins, directions, excluded segment."""
    rng = np.random.default_rng(seed)
    hid = np.arange(sd.n_segments) != sd.wall_id
    inv = np.empty_like(sd.bvh.order)
    inv[sd.bvh.order] = np.arange(len(sd.bvh.order))
    p0, e, n0 = sd.p0[hid], sd.e[hid], sd.n0[hid]
    L = np.linalg.norm(e, axis=1)
    i = rng.choice(len(p0), n, p=L / L.sum())
    ng = np.stack([e[:, 1], -e[:, 0]], 1) / L[:, None]
    ng *= np.where(np.sum(ng * n0, 1) < 0, -1.0, 1.0)[:, None]
    s = rng.uniform(-1, 1, n)
    dB = np.sqrt(1 - s * s)[:, None] * ng[i] + s[:, None] * (e / L[:, None])[i]
    oB = p0[i] + rng.uniform(0.01, 0.99, n)[:, None] * e[i] + 1e-6 * ng[i]
    exB = inv[np.nonzero(hid)[0][i]]
    s = rng.uniform(-1, 1, n)
    dA = np.sqrt(1 - s * s)[:, None] * sd.wall_n + s[:, None] * sd.wall_t
    oA = sd.wall_p0 + rng.uniform(0, 1, n)[:, None] * (sd.p0[sd.wall_id] + sd.e[sd.wall_id]
                                                       - sd.wall_p0) + 1e-6 * sd.wall_n
    exA = np.full(n, inv[sd.wall_id])
    return (np.concatenate([oB, oA]), np.concatenate([dB, dA]), np.concatenate([exB, exA]))


@needs_bunny
@pytest.mark.parametrize("any_hit", [False, True])
def test_bunny_bvh_equals_brute_force(any_hit):
    sc = Scene(name="bunny", objects=(Polygon(tuple(map(tuple, PTS)), Diffuse(0.5)),),
               spads=SpadArray(count=8), capture=CaptureSettings(bounce_min=3, bounce_max=4))
    run = _Run(sc, 1, 0, "vicinity", None, None, None, None)
    T, g, sd = run.T, run.kernel.g, run.kernel.sd
    assert g.bvh is not None
    o, d, ex = _rays(sd, 20_000, 3)
    F = lambda a: T.Float(np.ascontiguousarray(a, np.float32))
    O, D = T.Array2f(F(o[:, 0]), F(o[:, 1])), T.Array2f(F(d[:, 0]), F(d[:, 1]))
    tmax, act = F(np.full(len(o), 10.0)), T.Bool(np.ones(len(o), bool))
    exc = T.UInt32(ex.astype(np.uint32))
    t1, i1, u1 = (a.numpy() for a in intersect(g, O, D, tmax, exc, act, any_hit))
    t0, i0, u0 = (a.numpy() for a in intersect_brute_force(g, O, D, tmax, exc, act))
    hit0 = i0 != NO_HIT
    assert 0.3 < hit0.mean() < 0.95                        # both populations hit and miss
    if any_hit:
        # Any hit: hit iff brute force hits, at a real intersection (t >= the closest t).
        assert np.array_equal(i1 != NO_HIT, hit0)
        assert np.all(t1[hit0] >= t0[hit0] * (1 - 1e-6) - 1e-7)
        return
    same = i1 == i0
    # Rays meeting a shared vertex (two segments within the 1 µm tolerance at the same t)
    # may report either neighbour; everything else is the identical hit.
    tie = ~same & (np.abs(t1 - t0) < 1e-5)
    assert np.mean(same) > 0.999 and np.all(same | tie)
    np.testing.assert_allclose(t1[same & hit0], t0[same & hit0], rtol=2e-6, atol=2e-7)
    np.testing.assert_allclose(u1[same & hit0], u0[same & hit0], atol=1e-5)
