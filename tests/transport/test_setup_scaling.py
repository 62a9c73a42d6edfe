"""Scene set-up that does not grow as N² (issue #32): the culled shadow-candidate build gives
exactly the brute-force candidates (same triples, same float32 interval ends), hence the same
merged shadow intervals; and the set-up time of a ring grows far below quadratically."""
import time

import numpy as np
import pytest

from refnlos.scene.model import (Box, CaptureSettings, Diffuse, Polygon, Scene, Segment,
                                 SpadArray)
from refnlos.transport import tracer
from refnlos.transport.render import _Run

from _bunny import bunny_polygon_points

PTS = bunny_polygon_points()


def _ring(n, r=0.2, c=(0.5, 0.0), phase=0.0, wave=0.0):
    """A closed ring of n diffuse segments; ``wave``: radius modulation (0: convex)."""
    a = phase + 2 * np.pi * np.arange(n) / n
    rr = r * (1.0 + wave * np.sin(7 * a))
    return Polygon(tuple((c[0] + q * np.cos(t), c[1] + q * np.sin(t)) for q, t in zip(rr, a)),
                   Diffuse(0.6))


def _scene(objects, n_spads=64):
    return Scene(name="s", objects=tuple(objects), spads=SpadArray(count=n_spads),
                 capture=CaptureSettings(bounce_min=3, bounce_max=4))


def _kernel_g(sc):
    run = _Run(sc, 1, 0, "connect", None, None, None, None, occluder_lists=False)
    return run.T, run.kernel.g


def _bruteforce(T, g, n_seg, n_spads):
    cap = 4 * n_seg * n_spads + 1024
    n, pair, t = tracer._shadow_candidates_bruteforce(T, g, n_seg, n_spads, cap)
    if n > cap:
        n, pair, t = tracer._shadow_candidates_bruteforce(T, g, n_seg, n_spads, n)
    return pair.numpy()[:n].astype(np.int64), t.numpy()[:2 * n].reshape(-1, 2)


def _check_exact(sc):
    T, g = _kernel_g(sc)
    n_seg = len(g.seg_pe.numpy()) // 4
    n_spads = len(g.spads.numpy()) // 2
    pa, ta = _bruteforce(T, g, n_seg, n_spads)
    pb, tb = tracer._shadow_candidates(T, g, n_seg, n_spads)
    assert len(pa) > 0
    # the brute force's order is that of its atomic counter: compare as sorted multisets
    oa = np.lexsort((ta[:, 1], ta[:, 0], pa))
    ob = np.lexsort((tb[:, 1], tb[:, 0], pb))
    assert np.array_equal(pa[oa], pb[ob])
    assert np.array_equal(ta[oa].view(np.uint32), tb[ob].view(np.uint32))
    ha, iva = tracer.merge_intervals(n_seg * n_spads, pa, ta)
    hb, ivb = tracer.merge_intervals(n_seg * n_spads, pb, tb)
    assert np.array_equal(ha, hb) and np.array_equal(iva.view(np.uint32), ivb.view(np.uint32))
    # the build itself (what the renders upload)
    hc, ivc = tracer.build_occluder_intervals(T, g, n_seg, n_spads)
    assert np.array_equal(ha, hc) and np.array_equal(iva.view(np.uint32), ivc.view(np.uint32))
    return len(pa)


@pytest.mark.skipif(PTS is None, reason="Bunny CSV not available")
def test_bunny_candidates_equal_bruteforce():
    assert _check_exact(_scene([Polygon(tuple(map(tuple, PTS)), Diffuse(0.5))])) > 1000


@pytest.mark.parametrize("chunk", [None, 5000])
def test_ring_candidates_equal_bruteforce(chunk, monkeypatch):
    # a convex ring shadows nothing of itself; a wavy one does. chunk: the broad phase in
    # small chunks (triples repeated across chunks are counted once)
    if chunk:
        monkeypatch.setattr(tracer, "_CULL_CHUNK", chunk)
    _check_exact(_scene([_ring(400, wave=0.2), _ring(100, r=0.03, c=(0.45, 0.05))]))


@pytest.mark.parametrize("fraction", [None, 0.0])
def test_random_segments_candidates_equal_bruteforce(fraction, monkeypatch):
    # fraction 0: the path of dense scenes (the brute force inside _shadow_candidates)
    if fraction is not None:
        monkeypatch.setattr(tracer, "_CULL_FRACTION", fraction)
    rng = np.random.default_rng(7)
    c = rng.uniform([0.2, -0.4], [0.9, 0.4], (300, 2))
    d = rng.normal(size=(300, 2)) * 0.03
    segs = [Segment(tuple(a - b), tuple(a + b), Diffuse(0.5)) for a, b in zip(c, d)]
    # and some sharing end points (chains), touching the line of SPADs' neighbours
    segs += [Segment((0.3, 0.1 * k), (0.3, 0.1 * k + 0.1), Diffuse(0.5)) for k in range(-3, 3)]
    _check_exact(_scene(segs))


def test_closed_boxes_candidates_equal_bruteforce():
    # closed opaque shapes: back-face culling of the shadow candidates
    boxes = [Box(0.3 + 0.12 * (k % 4), 0.34 + 0.12 * (k % 4), -0.3 + 0.15 * (k // 4),
                 -0.25 + 0.15 * (k // 4), Diffuse(0.5), rotation_deg=17.0 * k)
             for k in range(16)]
    _check_exact(_scene(boxes + [_ring(64, r=0.05, c=(0.8, 0.3))]))


def _candidate_time(n, reps=3):
    """Best of ``reps`` times (seconds) of the shadow-interval build of a new ring of n
    segments with 64 SPADs (each time moved, so nothing is reused)."""
    best = np.inf
    for r in range(reps):
        sc = _scene([_ring(n, phase=1e-3 * r + 1e-6 * n)])
        run = _Run(sc, 1, 0, "connect", None, None, None, None, occluder_lists=False,
                   cells=False)
        g = run.kernel.g
        n_seg = len(g.seg_pe.numpy()) // 4
        t0 = time.perf_counter()
        tracer._shadow_candidates(run.T, g, n_seg, 64)   # (past OCCLUDER_BUILD_MAX too)
        best = min(best, time.perf_counter() - t0)
    return best


def _broad_phase_triples(n):
    """(triples the broad phase yields, n_seg² × n_spads) for a new ring of n segments with
    64 SPADs: the work of the culled build, counted (no clock: the default test run must
    not depend on the machine's load; the times are benchmarks/setup_before_after.py's)."""
    sc = _scene([_ring(n, phase=1e-6 * n)])
    run = _Run(sc, 1, 0, "connect", None, None, None, None, occluder_lists=False, cells=False)
    g = run.kernel.g
    n_seg = len(g.seg_pe.numpy()) // 4
    pe = np.asarray(g.seg_pe.numpy(), np.float64).reshape(-1, 4)[:n_seg]
    xs = np.asarray(g.spads.numpy(), np.float64).reshape(-1, 2)[:64]
    chunks = tracer._candidate_triples(pe, xs, g.wall_index(), tracer._CULL_MARGIN_M)
    next(chunks)
    kept = sum(len(c[0]) if isinstance(c, tuple) else len(c) for c in chunks)
    return kept, n_seg * n_seg * 64


def test_ring_shadow_candidates_scale_below_quadratic():
    """The brute force tests n_seg² × n_spads triples: 16× the work for 4× the segments. The
    culled build's exact test runs only on the broad phase's triples, which a ring has O(N)
    of: counted from N = 800 to 3200, their number grows far less than 16× (measured ~4–5×;
    asserted < 8×), and is a small share of the brute force's."""
    k800, all800 = _broad_phase_triples(800)
    k3200, all3200 = _broad_phase_triples(3200)
    assert k3200 / k800 < 8.0, (k800, k3200)
    assert k3200 < 0.01 * all3200, (k3200, all3200)


def _old_candidates(T, g, n_seg, n_spads, limit=None):
    pair, t = _bruteforce(T, g, n_seg, n_spads)
    return None if limit is not None and len(pair) > limit else (pair, t)


@pytest.mark.skipif(PTS is None, reason="Bunny CSV not available")
def test_render_bit_identical_to_bruteforce_build(monkeypatch):
    """A connect render whose shadow intervals come from the brute force is bit for bit the
    render of the culled build (``reproducible``: without it the float atomics of H differ
    from run to run in the last bits, whatever the set-up)."""
    from refnlos.transport import render, setup_cache

    monkeypatch.setenv("REFNLOS_SETUP_CACHE_DIR", "off")
    sc = _scene([Polygon(tuple(map(tuple, PTS + 3e-4)), Diffuse(0.5))], n_spads=32)
    setup_cache.clear()
    a = render(sc, samples=4000, seed=3, estimator="connect", reproducible=True)
    setup_cache.clear()
    monkeypatch.setattr(tracer, "_shadow_candidates", _old_candidates)
    b = render(sc, samples=4000, seed=3, estimator="connect", reproducible=True)
    setup_cache.clear()
    assert a.H.sum() > 0 and np.array_equal(a.H, b.H)


def _cells_exact(sc):
    """direction_cells.build with its lists by one sort of 64-bit keys equals the build with
    the stable radix sorts it replaced (_lists_reference)."""
    from refnlos.transport import direction_cells as dc

    T, g = _kernel_g(sc)
    pe = np.asarray(g.seg_pe.numpy(), np.float64).reshape(-1, 4)
    w = g.wall_index()
    a = dc.build(pe[:, :2], pe[:, 2:], w, T=T)
    new = dc._lists
    try:
        dc._lists = dc._lists_reference
        b = dc.build(pe[:, :2], pe[:, 2:], w, T=T)
    finally:
        dc._lists = new
    assert a is not None and a.n_entries > 0
    assert np.array_equal(a.origin, b.origin) and np.array_equal(a.start, b.start)
    assert np.array_equal(a.entry, b.entry) and a.lb_scale_m == b.lb_scale_m
    assert a.entry.dtype == b.entry.dtype and a.start.dtype == b.start.dtype


@pytest.mark.skipif(PTS is None, reason="Bunny CSV not available")
def test_bunny_direction_cells_equal_reference():
    _cells_exact(_scene([Polygon(tuple(map(tuple, PTS)), Diffuse(0.5))]))


def test_ring_random_boxes_direction_cells_equal_reference():
    rng = np.random.default_rng(11)
    c = rng.uniform([0.2, -0.4], [0.9, 0.4], (150, 2))
    d = rng.normal(size=(150, 2)) * 0.01
    segs = [Segment(tuple(a - b), tuple(a + b), Diffuse(0.5)) for a, b in zip(c, d)]
    boxes = [Box(0.3 + 0.12 * k, 0.34 + 0.12 * k, -0.1, -0.05, Diffuse(0.5),
                 rotation_deg=23.0 * k) for k in range(4)]
    _cells_exact(_scene([_ring(400, wave=0.2)]))
    _cells_exact(_scene(segs + boxes))
