"""Direction cells (refnlos.transport.direction_cells): every ray of a cell finds its first hit in
the cell's list (float64 brute force, independent of the kernel), and the kernel's
``intersect_cells`` returns the brute-force closest hit — same segment, same t — for rays
spawned the way the tracer spawns them (spot on the wall, previous hit on a segment; grazing
directions, piece boundaries and the spawn margins included), on the Bunny and on soups with
crossings, shared vertices, spikes and micrometre segments."""

import numpy as np
import pytest

import refnlos
from refnlos.scene.model import CaptureSettings, Diffuse, Mirror, Polygon, Scene, Segment, SpadArray
from refnlos.transport import direction_cells as dc
from refnlos.transport import tracer as _tr
from refnlos.transport.intersect import NO_HIT, intersect_brute_force, intersect_cells
from refnlos.transport.render import _Run

from _bunny import bunny_polygon_points

PTS = bunny_polygon_points()
needs_bunny = pytest.mark.skipif(PTS is None, reason="Bunny CSV not available")


def pseudo_angle(x, y):
    """NumPy reference of the kernel's pseudo-angle (0 at +x, 1 at +y, 2 at −x, 3 at −y)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    a = np.abs(x) + np.abs(y)
    return np.where(y >= 0, np.where(x >= 0, y / a, 1.0 - x / a),
                    np.where(x < 0, 2.0 - y / a, 3.0 + x / a))


def _soup(seed):
    """Random segments that cross, a closed polygon with a sharp spike and a collinear chain,
    a fan of segments sharing one vertex, and micrometre segments."""
    rng = np.random.default_rng(seed)
    segs = []
    p0 = rng.uniform(-0.6, 0.6, (40, 2)) + [0.2, 0.0]
    p1 = p0 + rng.normal(0, 0.15, (40, 2))
    segs += list(zip(map(tuple, p0), map(tuple, p1)))
    spike = [(0.3, -0.5), (0.6, -0.5), (0.45, -0.1), (0.451, -0.49), (0.45, -0.5 + 1e-4)]
    chain = [(-0.4 + 0.05 * i, 0.6 + 1e-4 * i * i) for i in range(8)]
    segs += list(zip(chain[:-1], chain[1:]))
    c = np.array([-0.2, -0.3])
    for a in np.linspace(0, np.pi, 7):
        segs.append((tuple(c), tuple(c + 0.1 * np.array([np.cos(a), np.sin(a)]))))
    for i in range(5):
        q = rng.uniform(-0.5, 0.5, 2)
        segs.append((tuple(q), tuple(q + [1e-6, 0.0])))
    objs = [Segment(p0=a, p1=b, material=Diffuse(0.5)) for a, b in segs]
    objs.append(Polygon(tuple(spike), Mirror()))
    return Scene(name="soup", objects=tuple(objs), spads=SpadArray(count=8),
                 capture=CaptureSettings(bounce_min=3, bounce_max=4))


def _bunny_scene():
    return Scene(name="bunny", objects=(Polygon(tuple(map(tuple, PTS)), Diffuse(0.5)),),
                 spads=SpadArray(count=8), capture=CaptureSettings(bounce_min=3, bounce_max=4))


def _kernel_arrays(sd):
    """The kernel's segment order: (p0, e, wall index) as the tracer uploads them."""
    order = sd.bvh.order
    wall = int(np.nonzero(order == sd.wall_id)[0][0]) if sd.wall_id >= 0 else -1
    return sd.p0[order], sd.e[order], wall


def _spawned_rays(p0, e, n, seed):
    """Rays as the tracer spawns them: a segment i (length-weighted), u clipped to the spawn
    margins (a quarter of them exactly at a margin or a piece boundary), the 1 µm offset to the
    side the direction leaves by; directions uniform on the circle, a fifth of them grazing."""
    rng = np.random.default_rng(seed)
    L = np.linalg.norm(e, axis=1)
    i = rng.choice(len(p0), n, p=(L + 1e-3) / (L + 1e-3).sum())
    u = rng.uniform(0, 1, n)
    pieces = np.clip(np.ceil(L / dc.PIECE_M), 1, dc.MAX_PIECES)[i]
    edge = rng.integers(0, pieces + 1) / pieces
    special = rng.uniform(size=n) < 0.25
    u = np.where(special, edge, u)
    m = np.minimum(_tr.SPAWN_END_MARGIN_M / np.maximum(L[i], 1e-30), 0.5)
    u = np.clip(u, np.minimum(m, 0.5), np.maximum(1 - m, 0.5))
    phi = rng.uniform(-np.pi, np.pi, n)
    d = np.stack([np.cos(phi), np.sin(phi)], 1)
    t_hat = e[i] / np.maximum(L[i], 1e-30)[:, None]
    graze = rng.uniform(size=n) < 0.2
    s = np.where(rng.uniform(size=n) < 0.5, -1.0, 1.0)[:, None]
    nrm = np.stack([t_hat[:, 1], -t_hat[:, 0]], 1)
    dg = s * t_hat + rng.normal(0, 1e-3, (n, 1)) * nrm
    d = np.where(graze[:, None], dg / np.linalg.norm(dg, axis=1, keepdims=True), d)
    side = np.where((np.sum(d * nrm, 1) >= 0)[:, None], nrm, -nrm)
    o = p0[i] + u[:, None] * e[i] + _tr.SPAWN_OFFSET_M * side
    return o, d, i, u


def _first_hits64(p0, e, o, d, exclude, wall):
    """Float64 brute force: index of the closest segment hit (NO_HIT if none), wall excluded."""
    q = p0[None] - o[:, None]
    den = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (q[..., 0] * e[None, :, 1] - q[..., 1] * e[None, :, 0]) / den
        u = (q[..., 0] * d[:, None, 1] - q[..., 1] * d[:, None, 0]) / den
    L = np.linalg.norm(e, axis=1)
    tol = 1e-6 / np.maximum(L, 1e-30)
    ok = (den != 0) & (t > 0) & (u >= -tol) & (u <= 1 + tol)
    ok[np.arange(len(o)), exclude] = False
    if wall >= 0:
        ok[:, wall] = False
    t = np.where(ok, t, np.inf)
    j = np.argmin(t, 1)
    tb = t[np.arange(len(o)), j]
    return np.where(np.isfinite(tb), j, NO_HIT), tb


@pytest.mark.parametrize("which", ["bunny", "soup"])
def test_first_hit_is_in_its_cell_list(which):
    """Independent of the kernel: for every ray, the float64 closest hit is listed in the ray's
    cell, and its bound does not exceed the hit distance; lists are in increasing bound."""
    if which == "bunny" and PTS is None:
        pytest.skip("Bunny CSV not available")
    sc = _bunny_scene() if which == "bunny" else _soup(1)
    run = _Run(sc, 1, 0, "vicinity", None, None, None, None, cells=True)
    p0, e, wall = _kernel_arrays(run.sd)
    cells = run.kernel.g.cells
    assert cells is not None
    o, d, i, u = _spawned_rays(p0, e, 6000, 2)
    j, t = _first_hits64(p0, e, o, d, i, wall)
    piece = np.minimum((u * cells.origin[i, 1]).astype(int), cells.origin[i, 1] - 1)
    b = np.minimum((pseudo_angle(d[:, 0], d[:, 1]) * cells.n_bins / 4).astype(int),
                   cells.n_bins - 1)
    cell = (cells.origin[i, 0] + piece) * cells.n_bins + b
    hit = j != NO_HIT
    assert 0.05 < hit.mean() < 0.95
    for r in np.nonzero(hit)[0]:
        ent = cells.entry[cells.start[cell[r]]:cells.start[cell[r] + 1]]
        segs = ent & 0xFFFF
        lb = (ent >> 16) * cells.lb_scale_m
        assert j[r] in segs, f"ray {r}: first hit {j[r]} missing from its cell"
        assert lb[segs == j[r]][0] <= t[r] + 1e-9
    lbq = cells.entry >> 16
    same_cell = np.repeat(np.arange(len(cells.start) - 1), np.diff(cells.start.astype(np.int64)))
    step = np.diff(lbq.astype(np.int64))
    assert np.all(step[same_cell[1:] == same_cell[:-1]] >= 0)


@pytest.mark.parametrize("which", ["bunny", "soup"])
def test_intersect_cells_equals_brute_force(which):
    if which == "bunny" and PTS is None:
        pytest.skip("Bunny CSV not available")
    sc = _bunny_scene() if which == "bunny" else _soup(4)
    run = _Run(sc, 1, 0, "vicinity", None, None, None, None, cells=True)
    T, g = run.T, run.kernel.g
    p0, e, wall = _kernel_arrays(run.sd)
    o, d, i, u = _spawned_rays(p0, e, 30_000, 5)
    F = lambda a: T.Float(np.ascontiguousarray(a, np.float32))
    O, D = T.Array2f(F(o[:, 0]), F(o[:, 1])), T.Array2f(F(d[:, 0]), F(d[:, 1]))
    tmax, act = F(np.full(len(o), 10.0)), T.Bool(np.ones(len(o), bool))
    seg = T.UInt32(i.astype(np.uint32))
    t1, i1, u1 = (a.numpy() for a in intersect_cells(g, O, D, tmax, seg, F(u), act))
    t0, i0, u0 = (a.numpy() for a in intersect_brute_force(g, O, D, tmax, seg, act))
    hit0 = i0 != NO_HIT
    assert 0.05 < hit0.mean() < 0.98
    same = i1 == i0
    # A ray through a shared vertex may report either neighbour (same t); nothing else differs.
    tie = ~same & (np.abs(t1 - t0) < 1e-6)
    assert np.mean(same) > 0.999 and np.all(same | tie)
    np.testing.assert_allclose(t1[same & hit0], t0[same & hit0], rtol=2e-6, atol=2e-7)
    np.testing.assert_allclose(u1[same & hit0], u0[same & hit0], atol=1e-5)


def _aimed_rays(p0, e, rng, n_origins=4, jitter=(0.0, 1e-7, -1e-7, 1e-5, -1e-5, 1e-3, -1e-3),
                near_m=None):
    """The rays most likely to slip past a list: float32 spawn points (as the tracer computes
    them) at the spawn margins, at piece boundaries (±3e-8 in u) and inside, on both sides,
    aimed at every target end point, at 1 µm past it and at its middle, with small angular
    jitter. ``near_m``: only targets whose end points lie within this distance of the origin
    segment (neighbours)."""
    f32 = np.float32
    L = np.linalg.norm(e, axis=1)
    nrm = np.stack([e[:, 1], -e[:, 0]], 1) / np.maximum(L, 1e-30)[:, None]
    t_hat = e / np.maximum(L, 1e-30)[:, None]
    tgt = np.concatenate([p0, p0 + e, p0 - 1e-6 * t_hat, p0 + e + 1e-6 * t_hat, p0 + 0.5 * e])
    p0f, ef = p0.astype(f32), e.astype(f32)
    O, D, I, U = [], [], [], []
    for i in range(len(p0)):
        pieces = int(np.clip(np.ceil(L[i] / dc.PIECE_M), 1, dc.MAX_PIECES))
        us = np.concatenate([[0.0, 1.0], rng.integers(0, pieces + 1, n_origins) / pieces,
                             rng.uniform(0, 1, 2)])
        us = np.concatenate([us, us + 3e-8, us - 3e-8])
        m = f32(_tr.SPAWN_END_MARGIN_M) / f32(max(L[i], 1e-30))
        uc = np.clip(us.astype(f32), min(m, f32(0.5)), max(f32(1) - m, f32(0.5))).astype(f32)
        tg = tgt
        if near_m is not None:
            mid = p0[i] + 0.5 * e[i]
            tg = tgt[np.linalg.norm(tgt - mid, axis=1) < near_m + 0.5 * L[i]]
        for side in (1.0, -1.0):
            o = p0f[i] + uc[:, None] * ef[i] + f32(_tr.SPAWN_OFFSET_M) * (side * nrm[i]).astype(f32)
            v = tg[None] - o[:, None].astype(np.float64)
            ang = np.arctan2(v[..., 1], v[..., 0])
            for jt in jitter:
                d = np.stack([np.cos(ang + jt), np.sin(ang + jt)], -1).astype(f32)
                ok = side * (d.astype(np.float64) @ nrm[i]) >= 0       # leaves by that side
                O.append(np.broadcast_to(o[:, None], d.shape)[ok])
                D.append(d[ok])
                I.append(np.full(int(ok.sum()), i))
                U.append(np.broadcast_to(uc[:, None], ok.shape)[ok])
    return np.concatenate(O), np.concatenate(D), np.concatenate(I), np.concatenate(U)


def _mismatches(run, o, d, i, u):
    """Rays whose cell hit differs from brute force beyond a tie (same t within 1e-6 m)."""
    T, g = run.T, run.kernel.g
    F = lambda a: T.Float(np.ascontiguousarray(a, np.float32))
    bad = 0
    for s in range(0, len(o), 1 << 21):
        sl = slice(s, s + (1 << 21))
        n = len(o[sl])
        O, D = T.Array2f(F(o[sl, 0]), F(o[sl, 1])), T.Array2f(F(d[sl, 0]), F(d[sl, 1]))
        tm, act = F(np.full(n, 10.0)), T.Bool(np.ones(n, bool))
        seg = T.UInt32(i[sl].astype(np.uint32))
        t1, i1, _ = (a.numpy() for a in intersect_cells(g, O, D, tm, seg, F(u[sl]), act))
        t0, i0, _ = (a.numpy() for a in intersect_brute_force(g, O, D, tm, seg, act))
        bad += int(np.sum((i1 != i0) & ~(np.abs(t1 - t0) < 1e-6)))
    return bad


def test_rays_aimed_at_end_points_find_the_brute_force_hit():
    """Adversarial rays (spawn margins, piece boundaries, aimed at end points and just past
    them, jitter down to 1e-7 rad) on the soup: no mismatch beyond a 1 µm tie. (Without the
    angular widening of the lists ~100 of them miss.)"""
    run = _Run(_soup(4), 1, 0, "vicinity", None, None, None, None, cells=True)
    p0, e, _ = _kernel_arrays(run.sd)
    o, d, i, u = _aimed_rays(p0, e, np.random.default_rng(8))
    assert len(o) > 300_000
    assert _mismatches(run, o, d, i, u) == 0


@needs_bunny
@pytest.mark.slow
def test_bunny_rays_aimed_at_neighbours_find_the_brute_force_hit():
    run = _Run(_bunny_scene(), 1, 0, "vicinity", None, None, None, None, cells=True)
    p0, e, _ = _kernel_arrays(run.sd)
    o, d, i, u = _aimed_rays(p0, e, np.random.default_rng(9), near_m=0.02)
    assert _mismatches(run, o, d, i, u) == 0


def test_spawn_constants_match_the_tracer():
    """The lists assume the tracer's spawn margin and an offset the padding covers."""
    assert dc.END_MARGIN_M == _tr.SPAWN_END_MARGIN_M
    assert dc.PAD_M >= 2 * _tr.SPAWN_OFFSET_M


def test_render_with_cells_equals_render_with_bvh():
    """Same seed, cells vs the BVH: the same paths (a ray through a shared vertex may take the
    other neighbour, and its path then differs), so the vertex counts agree to 1e-5 and the
    per-SPAD H differs by less than a tenth of the difference between two seeds."""
    sc = refnlos.load_scene("Bunny")
    kw = dict(samples=100_000, estimator="vicinity", mode="single")
    a = refnlos.render(sc, seed=3, **kw)
    b = refnlos.render(sc, seed=3, cells=False, **kw)
    c = refnlos.render(sc, seed=4, **kw)
    va, vb = a.metadata["vertices"], b.metadata["vertices"]
    assert abs(va - vb) <= 1e-5 * vb + 2
    ha, hb, hc = (x.H.sum(axis=-1).astype(np.float64) for x in (a, b, c))
    assert np.abs(ha - hb).max() < 0.1 * np.abs(ha - hc).max()


@pytest.mark.parametrize("limit", ["MAX_PAIRS", "MAX_ENTRIES"])
def test_too_large_scene_falls_back_to_the_bvh(monkeypatch, limit):
    monkeypatch.setattr(dc, limit, 100)
    sc = _soup(2)
    run = _Run(sc, 1, 0, "vicinity", None, None, None, None, cells=True)
    assert run.kernel.g.cells is None and run.kernel.g.bvh is not None
    cap = refnlos.render(sc, samples=2000, estimator="vicinity", seed=1)
    assert np.isfinite(cap.H).all()


def test_pseudo_angle_is_monotone_and_matches_the_reference():
    """The kernel's pseudo-angle (float32 and float64) equals the NumPy reference, is monotone
    in the polar angle and spans [0, 4)."""
    from refnlos.runtime.backend import types
    from refnlos.transport.intersect import pseudo_angle as pa_kernel

    T = types("llvm")
    phi = np.linspace(-np.pi, np.pi, 10001)[:-1]
    pa = pseudo_angle(np.cos(phi), np.sin(phi))
    k = np.argmin(pa)
    assert pa.min() >= 0 and pa.max() < 4
    assert np.all(np.diff(np.roll(pa, -k)) > 0)
    np.testing.assert_allclose(pseudo_angle([1, 0, -1, 0], [0, 1, 0, -1]), [0, 1, 2, 3])
    for F, tol in ((T.Float, 3e-7), (T.Float64, 1e-15)):
        got = pa_kernel((F(np.cos(phi)), F(np.sin(phi)))).numpy()
        np.testing.assert_allclose(got, pa, atol=tol * 4)
