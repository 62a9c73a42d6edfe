"""The transient light-tracing megakernel (one symbolic Dr.Jit kernel per batch).

Each lane traces one light path. The path starts at the laser spot x1 (vertex 1) with unit flux,
β = 1, and OPL τ = |x0 − x1| (when ``first_and_last``). One loop iteration *processes* the current
vertex x_k (deposit into H, sample the continuation, multiply β by the BSDF weight) and then
*traces* the next segment (nested loop over the segments, or — scenes with a BVH — the
candidate list of the ray's direction cell, :mod:`.direction_cells`), adding n·t to τ.

Estimators (REFERENCE §2, §4), writing L_o = f E on the wall and E ≈ Φ / (2r):

- vicinity: a wall vertex x_k (k in [bounce_min, bounce_max]) within r of SPAD s deposits
  β_in · f_wall(−d → x_s0) / (2r) into the bin of τ + |x_k − x_s0|. β_in is the flux arriving at
  x_k; no cosine: light tracing's hit density already carries the incident cosine, and H has no
  sensor cosine.
- connect: every non-delta hidden vertex y = x_j connects to each SPAD x_s,
  β_in(y) · f_y(−d, y→x_s) · G2 · V · f_wall(x_s: from y → x_s0), G2 = cos θ_y cos θ_s / |y − x_s|,
  recorded as bounce j + 1 at τ + n |y − x_s| + |x_s − x_s0|. A wall vertex whose predecessor was
  delta (mirror, dielectric, rough dielectric, the laser itself) is recorded by the vicinity rule,
  so every (path, bounce) is counted exactly once. A shadow ray is decided by the shadow
  intervals of its (segment, SPAD) pair (:func:`build_occluder_intervals`: the vertex's
  parameter against the union of the occluders' shadows on its segment; exact), the BVH only
  for pairs with many intervals; neither tests the relay wall. A vertex loops only over the
  SPADs of its segment's side that are not fully shadowed (:func:`visible_spads`). The path
  loop only *records* its connecting vertices (:class:`ConnectionRecords`); a second launch
  connects them, one lane per vertex, so the loop over the SPADs runs on full SIMD packets
  (in the path loop, one lane in five connects on the Bunny, and each packet ran the SPAD
  loop for the few that did). Extruded and temporal renders, which draw random numbers per
  connection, connect inside the path loop, over every SPAD.

Confocal: lane → spot l = SPAD l, deposits only into SPAD l. Exhaustive: lane → spot l, deposits
into H[l, s, t]. Paths stop past ``bounce_max`` (or one earlier in connect mode once nothing more
can be recorded), when β = 0, when they leave the scene box (absorbing) and when
τ + dist(x, wall line) + min_s |x_s − x_s0| ≥ t_max (time-window culling).

Extruded mode (``extruded=True``, REFERENCE §7): the in-plane OPL of the segments traced since
the last non-delta vertex accumulates in ``chain``; at the next non-delta vertex (diffuse, rough
mirror, the wall) it is committed to τ multiplied by one sec φ (:mod:`.extrusion`), so a
specular chain shares one elevation. Connection segments draw their own sec φ. Culling uses
τ + chain (a lower bound of the 3D time).

Temporal terms (``temporal``, :mod:`.temporal`): an emitter delay is added to τ when a path
starts, a scattering delay at every vertex whose material has a profile (before its deposits,
so the deposit and the continuation share it), and a sensor delay (plus the wall's scattering
delay at x_s) per deposit; they draw from a second PCG32 stream per path, so the spatial paths
do not change. The culling bound is lowered by ``TemporalSpec.cull_slack_m`` for delays that
can be negative.
"""
from __future__ import annotations

import numpy as np

from . import bvh as _bvh
from . import direction_cells as _cells
from . import microfacet as _mf
from ..materials import registry as _materials
from .extrusion import sample_sec_phi
from ..runtime.backend import aligned_array, drjit as _drjit, syntax as _syntax
from .intersect import NO_HIT, SEGMENT_TOL_M, _seg_test, intersect, intersect_cells
from .scene_data import WAVELENGTH_MAX_NM, WAVELENGTH_MIN_NM, SceneData, general_features

from .kernel_types import KernelConstants, KernelContext, SceneArrays
from .rays import (BOX_EXIT_SLACK_M, SPAWN_END_MARGIN_M, SPAWN_OFFSET_M, box_exit,  # noqa: F401 (re-exported)
                   shadow_length, shadow_origin, spawn_on_segment)


def dr_opaque_float(T, v):
    return T.dr.opaque(T.Float, v)


def disc_lengths(sd: SceneData, radius_m: float) -> np.ndarray:
    """Wall length (metres) inside the capture disc of radius ``radius_m`` of each SPAD:
    min(r, u) + min(r, L − u) for a SPAD at arc length u on a wall of length L."""
    if sd.wall_id < 0 or len(sd.spads) == 0:
        return np.full(max(len(sd.spads), 1), 2.0 * radius_m)
    L = float(np.linalg.norm(sd.e[sd.wall_id]))
    u = np.clip((sd.spads - sd.wall_p0) @ sd.wall_t, 0.0, L)
    return np.maximum(np.minimum(radius_m, u) + np.minimum(radius_m, L - u), 1e-12)


def _opaque_floats(T, a):
    x = T.Float(aligned_array(a, np.float32))
    T.dr.make_opaque(x)
    return x


def _array_module(T):
    dr = T.dr
    return dr.cuda if T.name == "cuda" else dr.llvm


#: Shadow intervals stored per (segment, SPAD) pair at most; pairs with more use the BVH.
OCCLUDER_INTERVALS = 16
#: Largest (segments × SPADs × segments) work of the interval build (else BVH only).
OCCLUDER_BUILD_MAX = 1 << 28
#: Most (pair, occluder) shadow intervals the build gathers (12 bytes each on the device,
#: ~40 during the host merge); a scene with more uses the BVH only.
OCCLUDER_ENTRIES_MAX = 1 << 23
#: A candidate with both end points at most this far in front of a segment's line (metres)
#: counts as behind it (build_occluder_intervals): float32 rounding of a shared end point, an
#: order below the shadow rays' SPAWN_OFFSET_M.
OCCLUDER_BEHIND_M = 1e-7


def _shadow_terms(T, g, i, s, j):
    """The exact test of :func:`build_occluder_intervals` for (segment i, SPAD s, occluder j)
    triples (UInt32 arrays of one width): (ok, t_lo, t_hi), occluder j's shadow [t_lo, t_hi]
    on segment i seen from SPAD s where ``ok``. The brute-force and the culled candidate
    builds share it, so both compute every triple with the same float32 arithmetic."""
    dr = T.dr
    Float = T.Float
    qi = dr.gather(g.Array4f, g.seg_pe, i)
    qj = dr.gather(g.Array4f, g.seg_pe, j)
    cull = dr.gather(g.Array2f, g.seg_aux, j)[1]
    cull_i = dr.gather(g.Array2f, g.seg_aux, i)[1]
    xs = dr.gather(T.Array2f, g.spads, s)
    A = T.Array2f(qi[0], qi[1])
    e = T.Array2f(qi[2], qi[3])
    D = T.Array2f(qj[2], qj[3])

    def cross(u, v):
        return u[0] * v[1] - u[1] * v[0]

    L = dr.maximum(dr.norm(e), 1e-30)
    sg = dr.sign(cross(e, xs - A))
    # h: distance in front of segment i's line, on the SPAD's side (metres)
    h_s = sg * cross(e, xs - A) / L
    h0 = sg * cross(e, T.Array2f(qj[0], qj[1]) - A) / L
    h1 = h0 + sg * cross(e, D) / L
    # Behind segment i: both end points on the far side of i's line; shadow rays start
    # SPAWN_OFFSET_M in front of it and move away (drops the neighbours at convex corners).
    behind = (h0 <= OCCLUDER_BEHIND_M) & (h1 <= OCCLUDER_BEHIND_M)
    # Occluder j grown by the hit test's end tolerance (intersect.SEGMENT_TOL_M), clipped to
    # the strip 0 < h < h_s that the shadow rays cross.
    Dn = D / dr.maximum(dr.norm(D), 1e-30)
    P0 = T.Array2f(qj[0], qj[1]) - SEGMENT_TOL_M * Dn
    P1 = T.Array2f(qj[0], qj[1]) + D + SEGMENT_TOL_M * Dn
    g0 = sg * cross(e, P0 - A) / L
    g1 = sg * cross(e, P1 - A) / L
    dg = g1 - g0
    h_top = h_s * (1.0 - 1e-6)
    inv = dr.select(dr.abs(dg) > 0, 1.0 / dg, 0.0)
    lo = dr.zeros(Float, dr.width(i))
    hi = dr.full(Float, 1.0, dr.width(i))
    for bound, rising in ((0.0, True), (h_top, False)):
        lc = (bound - g0) * inv                     # where g crosses the bound
        # keep the part above 0 (rising) / below h_top (not rising)
        up = dg > 0 if rising else dg < 0
        lo = dr.select(up, dr.maximum(lo, lc), lo)
        hi = dr.select(~up & (dg != 0), dr.minimum(hi, lc), hi)
        outside = (g0 <= bound) if rising else (g0 >= bound)
        hi = dr.select((dg == 0) & outside, -1.0, hi)
    # A closed opaque segment connects only from its outside: x_s behind it needs nothing.
    front = (cull_i == 0) | (cull_i * cross(e, xs - A) < 0)
    ok = front & (hi > lo) & (h_s > 0) & (j != i) & (j != g.wall_id) & (i != g.wall_id) & ~behind

    def project(lam):
        # the point of segment i's line that the ray from x_s through P(lam) reaches, as
        # segment i's parameter t
        P = P0 + (P1 - P0) * lam
        hp = g0 + dg * lam
        Y = xs + (P - xs) * (h_s / dr.maximum(h_s - hp, 1e-30))
        return dr.dot(Y - A, e) / (L * L), P

    ta, Pa = project(lo)
    tb, Pb = project(hi)
    t_lo = dr.maximum(dr.minimum(ta, tb), 0.0)
    t_hi = dr.minimum(dr.maximum(ta, tb), 1.0)
    # Back-face culling of closed opaque shapes (intersect._segment_hit): the rays through j
    # all cross it the same way; a crossing from inside is not a hit.
    Pm = 0.5 * (Pa + Pb)
    ok &= (t_hi >= t_lo) & (cull * cross(xs - Pm, D) <= 0)
    return ok, t_lo, t_hi


def _shadow_candidates_bruteforce(T, g, n_seg, n_spads, cap):
    """Every (pair, occluder) shadow interval of :func:`build_occluder_intervals`, compacted:
    (number found, pair index, t_a, t_b), the arrays holding the first ``cap``, in no fixed
    order. The reference of :func:`_shadow_candidates` (tests): one lane per (segment, SPAD,
    segment) triple."""
    dr = T.dr
    Float, UInt32 = T.Float, T.UInt32
    n_pairs = n_seg * n_spads
    lane = dr.arange(UInt32, n_pairs * n_seg)
    pair = lane // n_seg
    j = lane - pair * n_seg
    i = pair // n_spads
    s = pair - i * n_spads
    ok, t_lo, t_hi = _shadow_terms(T, g, i, s, j)
    count = dr.zeros(UInt32, 1)
    out_pair = dr.zeros(UInt32, cap)
    out_t = dr.zeros(Float, 2 * cap)
    dr.make_opaque(count, out_pair, out_t)         # (scatter targets: evaluated before)
    slot = dr.scatter_inc(count, UInt32(0), ok)
    keep = ok & (slot < cap)
    dr.scatter(out_pair, pair, slot, keep)
    dr.scatter(out_t, T.Array2f(t_lo, t_hi), slot, keep)   # (one scatter per target)
    dr.eval(count, out_pair, out_t)
    return int(count[0]), out_pair, out_t


#: Margin (metres, plus ``_CULL_ULPS`` float32 units of the scene's largest coordinate) of
#: the broad phase of :func:`_shadow_candidates`: far above the float32 rounding of the exact
#: test's positions (a few units), so no triple the exact test keeps is culled.
_CULL_MARGIN_M = 1e-6
_CULL_ULPS = 512


def _angular_intervals(pe, xs, grow_m, margin_m):
    """Per (SPAD s, segment k): the interval of polar angles (radians, lo <= hi, lo in
    [-pi, pi), hi < lo + 2 pi) of segment k grown by ``grow_m`` at both ends seen from x_s,
    widened by ``margin_m`` seen from k's nearest point; the full circle where that point is
    within 100 margins of x_s. Also the nearest and farthest distances and the distance of
    x_s to k's line (float64, (n_spads, n_seg) arrays)."""
    p0, e = pe[:, :2], pe[:, 2:]
    L = np.linalg.norm(e, axis=1)
    dn = e / np.maximum(L, 1e-300)[:, None]
    a = (p0 - grow_m * dn)[None]                     # (1, n, 2)
    b = (p0 + e + grow_m * dn)[None]
    va = a - xs[:, None]                             # (S, n, 2)
    vb = b - xs[:, None]
    a0 = np.arctan2(va[..., 1], va[..., 0])
    d = np.arctan2(vb[..., 1], vb[..., 0]) - a0
    d = d - 2 * np.pi * np.floor((d + np.pi) / (2 * np.pi))        # in [-pi, pi)
    lo = a0 + np.minimum(d, 0.0)
    hi = a0 + np.maximum(d, 0.0)
    # nearest point of the grown segment to x_s
    ab = b - a
    l2 = np.maximum((ab * ab).sum(-1), 1e-300)
    u = np.clip(((xs[:, None] - a) * ab).sum(-1) / l2, 0.0, 1.0)
    near = a + u[..., None] * ab - xs[:, None]
    dmin = np.hypot(near[..., 0], near[..., 1])
    dmax = np.maximum(np.hypot(va[..., 0], va[..., 1]), np.hypot(vb[..., 0], vb[..., 1]))
    w = 2.0 * margin_m / np.maximum(dmin, 1e-300) + 1e-9
    full = dmin <= 100.0 * margin_m
    lo = np.where(full, -np.pi, lo - w)
    hi = np.where(full, np.pi, hi + w)
    shift = 2 * np.pi * np.floor((lo + np.pi) / (2 * np.pi))        # lo into [-pi, pi)
    lo, hi = lo - shift, hi - shift
    hl = np.abs(np.cross(e[None], xs[:, None] - p0[None])) / np.maximum(L, 1e-300)
    return lo, hi, dmin, dmax, hl


#: Most angular overlaps the broad phase of :func:`_shadow_candidates` expands at once
#: (each gives two triples; ~100 bytes each while they are filtered and tested).
_CULL_CHUNK = 1 << 20
#: A scene whose angular overlaps give more triples than this share of the brute force's
#: n_seg² n_spads uses the brute force (measured: ~8 times its cost per triple).
_CULL_FRACTION = 1.0 / 8


def _candidate_triples(pe, xs, wall_id, margin_m, chunk=_CULL_CHUNK):
    """The broad phase of :func:`_shadow_candidates`: yields first the number of triples the
    angular overlaps give (before the distance test), then (segment i, SPAD s, occluder j)
    triples in chunks (int64 arrays, each chunk sorted by (i, s, j) without repeats; a triple
    may repeat in another chunk), together a superset of those the exact test keeps.

    Occluder j can shadow segment i seen from x_s only through a point of the triangle
    (x_s, ends of i) (its part in the strip between i's line and x_s, projected from x_s
    onto i): its angular interval seen from x_s meets i's, and its nearest point is no
    farther from x_s than i's farthest. Both are tested with margins far above the exact
    test's float32 rounding (the margin along a ray is scaled by 1 / sin of the angle
    between i's line and x_s, for rounding across a grazing line); the angular overlaps are
    enumerated per SPAD by sorting the interval starts (O(n log n + overlaps)), at most
    ``chunk`` at a time."""
    n_seg, n_spads = len(pe), len(xs)
    lo, hi, dmin, dmax, hl = _angular_intervals(pe, xs, SEGMENT_TOL_M + margin_m, margin_m)
    S = np.broadcast_to(np.arange(n_spads)[:, None], lo.shape)
    K = np.broadcast_to(np.arange(n_seg)[None], lo.shape)
    use = np.ones(lo.shape, bool)
    if 0 <= wall_id < n_seg:
        use[:, wall_id] = False                      # neither a shadowed segment nor occluder
    wrap = use & (hi > np.pi)
    # intervals across the cut at pi in two pieces
    s_ = np.concatenate([S[use], S[wrap]])
    k_ = np.concatenate([K[use], K[wrap]])
    lo_ = np.concatenate([lo[use], np.full(int(wrap.sum()), -np.pi)])
    hi_ = np.concatenate([np.minimum(hi[use], np.pi), hi[wrap] - 2 * np.pi])
    if len(s_) == 0:
        yield 0
        return
    # one sorted key per SPAD block: s * 8 + (angle + pi), angles + pi in [0, 2 pi]
    klo = s_ * 8.0 + (lo_ + np.pi)
    khi = s_ * 8.0 + (hi_ + np.pi)
    order = np.argsort(klo, kind="stable")
    klo, khi, s_, k_ = klo[order], khi[order], s_[order], k_[order]
    end = np.searchsorted(klo, khi, side="right")
    cnt = np.maximum(end - np.arange(len(klo)) - 1, 0)
    yield 2 * int(cnt.sum())          # first: how many triples the overlaps give, at most
    # chunks of the interval starts a whose overlaps sum to at most `chunk` (or one a)
    csum = np.cumsum(cnt)
    cut = np.searchsorted(csum, np.arange(chunk, int(csum[-1]) + chunk, chunk), side="right")
    cut = np.unique(np.concatenate([[0], np.minimum(cut, len(cnt)), [len(cnt)]]))
    for a0, a1 in zip(cut[:-1], cut[1:]):
        c = cnt[a0:a1]
        total = int(c.sum())
        if total == 0:
            continue
        a = np.repeat(np.arange(a0, a1), c)
        b = np.arange(total) - np.repeat(np.cumsum(c) - c, c) + a + 1
        # interval b starts inside a: a and b overlap, both ways round
        s = np.concatenate([s_[a], s_[a]])
        i = np.concatenate([k_[a], k_[b]])
        j = np.concatenate([k_[b], k_[a]])
        del a, b
        keep = i != j
        s, i, j = s[keep], i[keep], j[keep]
        m_ray = margin_m * (2.0 + 2.0 * dmax[s, i] / np.maximum(hl[s, i], 1e-300))
        keep = dmin[s, j] <= dmax[s, i] + m_ray
        lane = np.unique((i[keep] * n_spads + s[keep]) * n_seg + j[keep])
        pair = lane // n_seg
        yield pair // n_spads, pair % n_spads, lane % n_seg


def _shadow_candidates(T, g, n_seg, n_spads, limit=None):
    """Every (pair, occluder) shadow interval of :func:`build_occluder_intervals`: NumPy
    (pair index (n,) int64, [t_a, t_b] (n, 2) float32), in increasing (pair, occluder) order;
    None when more than ``limit`` are found.

    The same triples and float32 values as :func:`_shadow_candidates_bruteforce` (which runs
    the exact test on all n_seg² n_spads triples): a broad phase (:func:`_candidate_triples`,
    float64, conservative) keeps the few triples that can pass, and the exact test
    :func:`_shadow_terms` runs on those only; a dense scene, where the broad phase would keep
    more than ``_CULL_FRACTION`` of them, runs the brute force (then in (pair, t) order)."""
    dr = T.dr
    UInt32 = T.UInt32
    pe = np.asarray(g.seg_pe.numpy(), np.float64).reshape(-1, 4)[:n_seg]
    xs = np.asarray(g.spads.numpy(), np.float64).reshape(-1, 2)[:n_spads]
    wall_id = g.wall_index()
    scale = max(float(np.abs(pe[:, :2]).max(initial=0.0)),
                float(np.abs(pe[:, :2] + pe[:, 2:]).max(initial=0.0)),
                float(np.abs(xs).max(initial=0.0)), 1.0)
    margin = _CULL_MARGIN_M + _CULL_ULPS * scale * 2.0 ** -24
    chunks = _candidate_triples(pe, xs, wall_id, margin, _CULL_CHUNK)
    if next(chunks) > _CULL_FRACTION * n_seg * n_seg * n_spads:
        # (a dense scene: the broad phase would not save work) the brute force, whose
        # found triples are the same
        cap = 4 * n_seg * n_spads + 1024
        n, pair, t = _shadow_candidates_bruteforce(T, g, n_seg, n_spads, cap)
        if limit is not None and n > limit:
            return None
        if n > cap:
            n, pair, t = _shadow_candidates_bruteforce(T, g, n_seg, n_spads, n)
        pair, t = pair.numpy()[:n].astype(np.int64), t.numpy()[:2 * n].reshape(-1, 2)
        order = np.lexsort((t[:, 1], t[:, 0], pair))           # (a fixed order)
        return pair[order], t[order]
    lanes, ts, found = [], [], 0
    for i, s, j in chunks:
        ok, t_lo, t_hi = _shadow_terms(T, g, UInt32(i.astype(np.uint32)),
                                       UInt32(s.astype(np.uint32)), UInt32(j.astype(np.uint32)))
        dr.eval(ok, t_lo, t_hi)
        keep = ok.numpy().astype(bool)
        lanes.append(((i * n_spads + s) * n_seg + j)[keep])
        ts.append(np.stack([t_lo.numpy()[keep], t_hi.numpy()[keep]], 1).astype(np.float32))
        found += len(lanes[-1])
        if limit is not None and found > 4 * limit:     # (repeats across chunks: at most 4)
            return None
    if not lanes:
        return np.zeros(0, np.int64), np.zeros((0, 2), np.float32)
    lane, first = np.unique(np.concatenate(lanes), return_index=True)
    t = np.concatenate(ts)[first]
    if limit is not None and len(lane) > limit:
        return None
    return lane // n_seg, t


def merge_intervals(n_pairs, pair, t):
    """Per pair, the union of its shadow intervals (``pair``: (n,) pair index, ``t``: (n, 2)
    [t_a, t_b]). Returns (head (n_pairs, 2) uint32: first interval and count, intervals
    (m, 2) float32), the intervals of a pair sorted and disjoint."""
    pair = np.asarray(pair, np.int64)
    t = np.asarray(t, np.float64).reshape(-1, 2)
    head = np.zeros((n_pairs, 2), np.uint32)
    if len(pair) == 0:
        return head, np.zeros((0, 2), np.float32)
    # t in [0, 1]: the key pair·4 + t sorts by pair, then by t, and keeps pairs apart
    ka = pair * 4.0 + t[:, 0]
    kb = pair * 4.0 + t[:, 1]
    order = np.argsort(ka, kind="stable")
    ka, kb, pair = ka[order], kb[order], pair[order]
    reach = np.maximum.accumulate(kb)
    start = np.ones(len(ka), bool)
    start[1:] = (ka[1:] > reach[:-1]) | (pair[1:] != pair[:-1])
    first = np.nonzero(start)[0]
    last = np.append(first[1:], len(ka)) - 1
    p = pair[first]
    iv = np.stack([ka[first] - p * 4.0, reach[last] - p * 4.0], 1)
    n_iv = np.bincount(p, minlength=n_pairs)
    head[:, 1] = n_iv
    head[:, 0] = np.concatenate([[0], np.cumsum(n_iv)[:-1]])
    return head, iv.astype(np.float32)


#: A SPAD within this distance of a segment's line (metres) is listed for both of its sides
#: (visible_spads): far above the float32 rounding of a vertex's position on the segment.
SIDE_MARGIN_M = 1e-4
#: Bits of a visible-SPAD entry's interval count (visible_spads); the largest value means
#: "more than OCCLUDER_INTERVALS: the BVH decides".
_VIS_COUNT_BITS = 5


def visible_spads(head, iv, seg_pe, spads, wall_id):
    """The connection loop's table: per (segment, side) the SPADs a vertex there can connect
    to, each with its pair's shadow intervals at hand.

    A pair (i, s) is left out of segment i's lists when its one shadow interval is [0, 1]
    (every point of i is in shadow), and out of the list of a side of i when x_s lies behind
    i's line seen from that side (cos θ_y ≤ 0 for every vertex there; SPADs within
    SIDE_MARGIN_M of the line stay in both). The kernel then loops over a vertex's list instead
    of over every SPAD; what it leaves out would have deposited nothing.

    Parameters
    ----------
    head : (P, 2) uint32 array, P = n_seg · n_spads — per pair first interval and count
        (:func:`merge_intervals`).
    iv : (m, 2) float32 array — the intervals [t_a, t_b].
    seg_pe : (n_seg, 4) array — the uploaded segments (p0, e), float32 values.
    spads : (n_spads, 2) array — the uploaded SPAD positions.
    wall_id : int — the relay wall's segment index (always listed: never a hidden vertex).

    Returns
    -------
    ranges : (2 n_seg, 2) uint32 array — for list 2i + side (side 0: the side cross(e_i, n) > 0
        of the vertex's facing normal n, side 1: the other), first entry and count.
    entries : (k, 4) uint32 array — per entry the SPAD index, the bits of the first interval's
        t_a and t_b (float32; an empty interval when the pair has none or uses the BVH), and
        (index of its second interval) << 5 | min(count, 31); 31: the BVH decides.
    """
    head = np.asarray(head, np.uint32).reshape(-1, 2)
    iv = np.asarray(iv, np.float32).reshape(-1, 2)
    pe = np.asarray(seg_pe, np.float64).reshape(-1, 4)
    xs = np.asarray(spads, np.float64).reshape(-1, 2)
    n_seg, n_spads = len(pe), len(xs)
    first, count = head[:, 0].astype(np.int64), head[:, 1].astype(np.int64)
    k0 = np.minimum(first, max(len(iv) - 1, 0))
    if len(iv):
        ta, tb = iv[k0, 0], iv[k0, 1]
    else:
        ta = tb = np.zeros(len(head), np.float32)
    full = (count == 1) & (ta <= 0) & (tb >= 1)
    single = (count >= 1) & (count <= OCCLUDER_INTERVALS)
    ta = np.where(single, ta, np.float32(2.0)).astype(np.float32)
    tb = np.where(single, tb, np.float32(-1.0)).astype(np.float32)
    top = (1 << _VIS_COUNT_BITS) - 1
    word = ((first + 1) << _VIS_COUNT_BITS) | np.minimum(count, top)
    word = np.where(count > OCCLUDER_INTERVALS, top, word)
    # side of x_s: cross(e_i, x_s − p0_i) / |e_i| (metres)
    L = np.maximum(np.hypot(pe[:, 2], pe[:, 3]), 1e-30)
    h = (pe[:, None, 2] * (xs[None, :, 1] - pe[:, None, 1]) -
         pe[:, None, 3] * (xs[None, :, 0] - pe[:, None, 0])) / L[:, None]
    keep = ~full.reshape(n_seg, n_spads)
    if 0 <= wall_id < n_seg:
        keep[wall_id] = True
        h[wall_id] = 0.0
    lists = np.stack([keep & (h > -SIDE_MARGIN_M), keep & (h < SIDE_MARGIN_M)], 1)
    lists = lists.reshape(2 * n_seg, n_spads)          # list 2i + side
    row, s = np.nonzero(lists)                          # row-major: grouped by list, s sorted
    pair = (row // 2) * n_spads + s
    cnt = lists.sum(1)
    ranges = np.stack([np.concatenate([[0], np.cumsum(cnt)[:-1]]), cnt], 1).astype(np.uint32)
    entries = np.stack([s.astype(np.uint32), ta[pair].view(np.uint32), tb[pair].view(np.uint32),
                        word[pair].astype(np.uint32)], 1)
    return ranges, np.ascontiguousarray(entries, np.uint32)


def build_occluder_intervals(T, g, n_seg, n_spads):
    """Shadow intervals of the connect estimator (exact visibility, less work).

    A shadow ray from the point y(t) = p0_i + t e_i of segment i toward SPAD x_s is blocked by
    segment j exactly when y(t) lies in j's shadow on segment i, seen from x_s: the central
    projection from x_s, onto segment i, of the part of j that lies between i's line and x_s.
    For every pair (i, s) this stores the union of those shadows (grown by the hit test's end
    tolerance, with closed opaque shapes' back faces culled, the relay wall left out) as
    sorted disjoint intervals of t; the kernel then compares the vertex's parameter with
    them instead of tracing the ray, and uses the BVH for pairs with more than
    ``OCCLUDER_INTERVALS``. Returns NumPy (head (n_pairs, 2): per pair first interval and
    count, intervals (m, 2): [t_a, t_b]), or None (too large a scene: the BVH only)."""
    n_pairs = n_seg * n_spads
    if n_pairs * n_seg > OCCLUDER_BUILD_MAX or n_pairs == 0:
        return None
    found = _shadow_candidates(T, g, n_seg, n_spads, limit=OCCLUDER_ENTRIES_MAX)
    if found is None:
        return None
    return merge_intervals(n_pairs, *found)


def upload(T, sd: SceneData, cells: bool = True) -> SceneArrays:
    """Upload the scene arrays as opaque Dr.Jit arrays (a new scene with the same feature set
    reuses the compiled kernel). ``cells``: build the direction cells of the path loop's rays
    (:mod:`.direction_cells`) for a scene with a BVH."""
    dr = T.dr
    mod = _array_module(T)
    Float, UInt32 = T.Float, T.UInt32

    p0, e, n0, n1, mat, closed = sd.p0, sd.e, sd.n0, sd.n1, sd.mat, sd.closed
    wall_id = sd.wall_id
    if sd.bvh is not None:
        order = sd.bvh.order
        p0, e, n0, n1, mat = p0[order], e[order], n0[order], n1[order], mat[order]
        closed = closed[order]
        if wall_id >= 0:
            wall_id = int(np.nonzero(order == wall_id)[0][0])
    L = np.linalg.norm(e, axis=1)
    ng = np.stack([e[:, 1], -e[:, 0]], 1) / L[:, None]
    ng *= np.where(np.sum(ng * (n0 + n1), 1) < 0, -1.0, 1.0)[:, None]

    def F(a):   # aligned: Dr.Jit's packet gathers need it, and the IR does not vary with it
        x = Float(aligned_array(a, np.float32))
        dr.make_opaque(x)
        return x

    def U(a):
        x = UInt32(aligned_array(a, np.uint32))
        dr.make_opaque(x)
        return x

    g = SceneArrays(Array4f=mod.Array4f, Array4u=mod.Array4u, Array2f=T.Array2f,
                    Array2u=T.Array2u, bvh=sd.bvh, Float=T.Float, UInt32=T.UInt32, Bool=T.Bool)
    g.seg_pe = F(np.concatenate([p0, e], 1))
    g.seg_inv_len = F(1.0 / L)
    # Back-face culling for closed opaque shapes: den = d × e = d · right_normal · |e|; a hit
    # with cull * den > 0 comes from inside and is ignored (light cannot be inside them).
    right = np.stack([e[:, 1], -e[:, 0]], 1)
    orient = np.where(np.sum(right * (n0 + n1), 1) >= 0, 1.0, -1.0)
    opaque = ~np.isin(sd.kinds[mat], _transmissive_kinds())
    cull = np.where(closed & opaque, orient, 0.0)
    g.seg_aux = F(np.stack([1.0 / L, cull], 1))
    g.seg_ng = F(ng)
    g.seg_n0 = F(n0)
    g.seg_n1 = F(n1)
    g.seg_mat = U(mat)
    g.seg_closed = U(closed.astype(np.uint32))
    g.n_seg = dr.opaque(UInt32, len(p0))
    g.wall_id = dr.opaque(UInt32, wall_id if wall_id >= 0 else NO_HIT)
    g.mat_kind = U(sd.kinds)
    g.mat_albedo = F(sd.albedo)
    g.mat_ior = F(sd.ior)
    g.mat_sell = F(sd.sellmeier if len(sd.sellmeier) else np.zeros((1, 6)))
    g.mat_mf = U(sd.mf_index)
    if sd.mf is not None:
        g.mf_g1 = F(sd.mf.g1)
        g.mf_vndf = F(sd.mf.vndf)
        g.mf_norm = F(sd.mf.norm)
        g.mf_sigma = F(sd.mf.roughness)
    else:
        # No rough material: one table of the real sizes, so that the general kernel
        # (specialise=False), which evaluates every branch on every lane before selecting,
        # gathers in bounds (a 4-entry placeholder was read out of bounds: a segfault on AVX2).
        g.mf_g1 = F(np.ones(_mf.N_G1))
        g.mf_vndf = F(np.zeros(_mf.N_THETA_I * _mf.N_U))
        g.mf_norm = g.mf_sigma = F(np.ones(1))
    if sd.bvh is not None:
        # Segments and nodes in one item table (bvh.item_records): a traversal step gathers
        # one 4-float and one 2-word record, whether it visits a node or tests a segment.
        rec4, rec2 = _bvh.item_records(sd.bvh, np.concatenate([p0, e], 1),
                                       np.stack([1.0 / L, cull], 1))
        g.item4 = F(rec4)
        g.item2 = U(rec2)
        g.n_nodes = dr.opaque(UInt32, sd.bvh.n_nodes)
        g.node_base = dr.opaque(UInt32, len(p0))
    g.cells = None
    if sd.bvh is not None and cells:
        dc = _cells.cached_build(p0, e, wall_id if sd.bvh.separate_wall else -1, T=T)
        if dc is not None:
            g.cells = dc
            g.cell_origin = U(dc.origin)
            g.cell_start = U(dc.start)
            g.cell_entry = U(dc.entry)
            g.cell_lb_scale = dr.opaque(Float, dc.lb_scale_m)
            g.cell_n_bins = dr.opaque(UInt32, dc.n_bins)
            g.cell_bin_scale = dr.opaque(Float, dc.n_bins / 4.0)
    g.occ = None          # connect-estimator shadow intervals (Kernel: build_occluder_intervals)
    g.spads = F(sd.spads)
    g.spots = F(sd.laser_spots)
    g.n_spads = dr.opaque(UInt32, len(sd.spads))
    sensor_dist = np.linalg.norm(sd.spads - sd.sensor_origin, axis=1)
    g.spad_sensor_dist = F(sensor_dist)
    g.min_sensor_dist = float(sensor_dist.min()) if len(sensor_dist) else 0.0
    return g


class Kernel:
    """A compiled-on-demand tracer for one scene, capture mode and estimator.

    Parameters
    ----------
    T : the backend's type namespace (:func:`refnlos.runtime.backend.types`).
    sd : the prepared scene.
    mode : ``single``, ``confocal`` or ``exhaustive``.
    estimator : ``vicinity`` or ``connect``.
    bounce_min, bounce_max : recorded bounce window.
    delta_t_m, t_start_m, n_bins : time bins (OPL metres).
    first_and_last : include |x0 − x1| and |x_s − x_s0| in the recorded time.
    capture_radius_m : vicinity radius r.
    specialise : compile only the material code the scene uses (False: the general kernel).
    temporal : a :class:`~refnlos.transport.temporal.TemporalSpec` (emitter / sensor profiles,
        scattering delays) or None; its code is compiled only when given.
    compact : connect estimator: record the connecting vertices and connect them in a second
        launch (:class:`ConnectionRecords`; the same deposits, summed in another order);
        False: connect inside the path loop (the reference for the tests).
    """

    def __init__(self, T, sd: SceneData, *, mode, estimator, bounce_min, bounce_max, delta_t_m,
                 t_start_m, n_bins, first_and_last, capture_radius_m, specialise=True,
                 tally=False, lanes=None, skip_bounce=0, extruded=False, occluder_lists=True,
                 wavelength_nm=None, accumulate64=False, temporal=None, cells=True,
                 compact=True, spread=None):
        self.T, self.sd = T, sd
        # The light device's spread (refnlos.options.LightSpread) other than "laser":
        # (name, full cone angle rad, width m); None: the laser, paths start at its spot.
        self.spread = None if spread is None or spread[0] == "laser" else \
            (str(spread[0]), dr_opaque_float(T, float(spread[1])),
             dr_opaque_float(T, float(spread[2])))
        self.temporal = None if temporal is None else temporal.upload(T)
        self.extruded = bool(extruded)
        self.accumulate64 = bool(accumulate64)
        self.wavelength_um = (None if wavelength_nm is None else
                              dr_opaque_float(T, float(wavelength_nm) * 1e-3))
        self.tally = bool(tally)
        self.lanes = int(lanes) if lanes else default_lanes(T.name)
        self.bounce_max = int(bounce_max)
        self.mode, self.estimator = mode, estimator
        self.g = upload(T, sd, cells)
        dr = T.dr
        Float, UInt32 = T.Float, T.UInt32
        f = dict(sd.features) if specialise else general_features(sd.features)
        self.features = f
        # The material types whose code this kernel compiles (registry order), and the wall's.
        self.materials = [t for t in _materials.types() if f[t.flag]]
        self.wall_type = (None if f["wall_kind"] is None else _materials.by_kind(f["wall_kind"]))
        self.n_spads = len(sd.spads)
        self.n_spots = len(sd.laser_spots)
        self.n_rows = self.n_spots if mode == "exhaustive" else 1
        self.n_bins = int(n_bins)
        # Run-time constants as opaque scalars (no recompilation when they change).
        fal = 1.0 if first_and_last else 0.0
        t_max = t_start_m + n_bins * delta_t_m
        self.c = KernelConstants(
            bmin=dr.opaque(UInt32, bounce_min), bmax=dr.opaque(UInt32, bounce_max),
            inv_dt=dr.opaque(Float, 1.0 / delta_t_m), t_start=dr.opaque(Float, t_start_m),
            n_bins=dr.opaque(UInt32, n_bins), fal=dr.opaque(Float, fal),
            t_cull=dr.opaque(Float, t_max - fal * self.g.min_sensor_dist + (
                0.0 if temporal is None else temporal.cull_slack_m)),
            radius=dr.opaque(Float, capture_radius_m),
            skip_bounce=dr.opaque(UInt32, int(skip_bounce)),
            laser_origin=T.Array2f(*[dr.opaque(Float, v) for v in sd.laser_origin]),
            sensor_origin=T.Array2f(*[dr.opaque(Float, v) for v in sd.sensor_origin]),
            wall_p0=T.Array2f(*[dr.opaque(Float, v) for v in sd.wall_p0]),
            wall_t=T.Array2f(*[dr.opaque(Float, v) for v in sd.wall_t]),
            wall_n=T.Array2f(*[dr.opaque(Float, v) for v in sd.wall_n]),
            spad_u0=dr.opaque(Float, sd.spad_u0), spad_inv_du=dr.opaque(Float, 1.0 / sd.spad_du),
            spad_span=dr.opaque(Float, capture_radius_m / abs(sd.spad_du)),
            box_min=T.Array2f(*[dr.opaque(Float, v) for v in sd.bounds_min]),
            box_max=T.Array2f(*[dr.opaque(Float, v) for v in sd.bounds_max]),
            wall_mat=dr.opaque(UInt32, sd.wall_material),
        )
        # Vicinity: the wall length inside each SPAD's capture disc, 2r except within r of a
        # wall end (REFERENCE §4: divide by the wall length inside the disc).
        self.g.spad_inv_disc = _opaque_floats(T, 1.0 / disc_lengths(sd, capture_radius_m))
        # connect: the path loop records its connecting vertices and a second launch
        # connects them (ConnectionRecords; not with extruded or temporal terms, which draw
        # random numbers per connection); False after a batch overflowed the buffer
        self.compact = bool(compact) and estimator == "connect"
        # Connection thinning (refnlos.transport.thinning): None, or opaque (p, 1 / p)
        self.connect_p = None
        self.split = False     # keep the path loop's part of H (self.last_H_path)
        self.last_H_path = None
        self.last_records = None
        self.g.occ = None
        if estimator == "connect" and occluder_lists:
            from .setup_cache import cached_shadow_tables
            g = self.g

            def derive(head, iv):
                return visible_spads(head, iv, g.seg_pe.numpy(), g.spads.numpy(),
                                     g.wall_index())

            # (head, intervals, per (segment, side) visible-SPAD ranges, their entries)
            self.g.occ = cached_shadow_tables(
                T, self.g, sd.n_segments, self.n_spads, build_occluder_intervals,
                ("intervals", OCCLUDER_INTERVALS, OCCLUDER_BEHIND_M, SEGMENT_TOL_M,
                 OCCLUDER_BUILD_MAX, OCCLUDER_ENTRIES_MAX), derive=derive)

    # ------------------------------------------------------------------------------------
    def run(self, paths_per_spot: int, initstate: int, initseq: int):
        """Trace ``paths_per_spot`` paths from every laser spot; return (H float32 NumPy array
        of shape (n_rows, n_spads, n_bins), un-normalised sum of deposits, vertices traced)."""
        T = self.T
        dr = T.dr
        H, nv, flux = self._trace(int(paths_per_spot), initstate, initseq)
        dr.eval(H, nv, flux)
        Hn = H.numpy().reshape(self.n_rows, self.n_spads, self.n_bins)
        self.last_flux = flux[0].numpy().astype(np.float64) if self.tally else None
        self.last_backhits = int(flux[1][0]) if self.tally else 0
        return Hn, int(nv[0])

    # ------------------------------------------------------------------------------------
    def context(self, **overrides) -> KernelContext:
        """The :class:`~refnlos.transport.kernel_types.KernelContext` of a launch of this
        kernel (its scene arrays, constants and specialisation); ``overrides`` replace fields
        (the deterministic quadrature: connect only, no temporal terms)."""
        T = self.T
        K = KernelContext(
            T=T, dr=dr, g=self.g, c=self.c, f=self.features, Float=T.Float, UInt32=T.UInt32,
            Bool=T.Bool, Array2f=T.Array2f, connect=self.estimator == "connect",
            mode=self.mode, spad_uniform=self.sd.spad_uniform, materials=self.materials,
            non_delta=[t for t in self.materials if not t.is_delta],
            transmissive=[t for t in self.materials if t.transmissive],
            wall_type=self.wall_type, tally=self.tally, extruded=self.extruded,
            wavelength_um=self.wavelength_um, tp=self.temporal, spread=self.spread)
        for k, v in overrides.items():
            setattr(K, k, v)
        return K

    def set_connection_probability(self, p: float) -> None:
        """Connect each connecting vertex with probability ``p`` (weight 1 / p) from the next
        launch on (:mod:`refnlos.transport.thinning`); ``p >= 1``: every vertex connects (the
        kernel without thinning, bit for bit)."""
        T = self.T
        p = float(p)
        self.connect_p = None if p >= 1.0 else (T.dr.opaque(T.Float, p),
                                                 T.dr.opaque(T.Float, 1.0 / p))

    def _trace(self, per_spot, initstate, initseq):
        T = self.T
        Float, UInt32 = T.Float, T.UInt32
        n_paths = per_spot * self.n_spots
        n_lanes = min(n_paths, self.lanes)
        K = self.context()
        K.connect_p = self.connect_p
        self.last_H_path = None
        K.flux = dr.zeros(Float, self.bounce_max + 2)
        K.back = dr.zeros(UInt32, 1)
        K.H = dr.zeros(T.Float64 if self.accumulate64 else Float,
                       self.n_rows * self.n_spads * self.n_bins)
        K.acc64 = self.accumulate64
        # Path regeneration: lane i traces paths [first_i, first_i + count_i) one after the
        # other, so SIMD lanes stay busy whatever the path lengths.
        lane = dr.arange(UInt32, n_lanes)
        q, r = divmod(n_paths, n_lanes)
        q_o, r_o = dr.opaque(UInt32, q), dr.opaque(UInt32, r)
        K.first = lane * q_o + dr.minimum(lane, r_o)
        K.count = q_o + dr.select(lane < r_o, 1, 0)
        K.per_spot = dr.opaque(UInt32, per_spot)
        # One random stream per path (path_rng): a lane starts with its first path's and is
        # reseeded at every regeneration. Temporal delays draw from their own streams: the
        # spatial paths stay those of the render without profiles (same seed).
        U64 = T.UInt64
        K.seeds = (dr.opaque(U64, initstate), dr.opaque(U64, initseq))
        rng = path_rng(T, K.first, *K.seeds)
        trng = None
        if self.temporal is not None:
            K.tseeds = (dr.opaque(U64, initstate ^ TEMPORAL_STATE_XOR),
                        dr.opaque(U64, initseq ^ TEMPORAL_SEQ_XOR))
            trng = path_rng(T, K.first, *K.tseeds)
        K.records = None
        if self.compact and trng is None and not self.extruded:
            dispersion = bool(self.features.get("has_dispersion", False))
            K.records = ConnectionRecords(
                T, record_capacity(n_paths, self.bounce_max, dispersion), dispersion)
        nverts = _trace_paths(K, rng, trng)
        if K.records is not None:
            # The connecting vertices are known: connect them in a second launch, one lane
            # per vertex (inside the path loop, a SIMD packet ran the 128-SPAD loop for its
            # one connecting lane in five: the Bunny's lanes connect at 20 % of vertices).
            nv = dr.sum(nverts)
            dr.eval(K.H, nv, K.records.count, K.flux, K.back)
            n_rec = int(K.records.count[0])
            self.last_records = n_rec
            if n_rec > K.records.capacity:
                # More than the buffer holds (its vertices are lost): trace this batch again
                # with the connections inside the path loop, as every batch from now on.
                self.compact = False
                return self._trace(per_spot, initstate, initseq)
            if self.split:   # the pilot of refnlos.transport.thinning: H before connecting
                self.last_H_path = np.array(K.H.numpy(), copy=True)
            if n_rec:
                x, d, seg, hit_u, n_cur, tau, beta, l, lam = K.records.get(K, n_rec)
                v = gather_vertex(K, d, seg, hit_u, n_cur, lam)
                _connect_all(K, v, x, tau, beta, l, dr.full(K.Bool, True, n_rec))
            return K.H, nv, (K.flux, K.back)
        return K.H, dr.sum(nverts), (K.flux, K.back)


dr = _drjit()

#: SIMD lanes of the path loop on the CPU (LLVM). Each lane traces its share of the batch's
#: paths one after the other, and a SIMD packet runs until its slowest lane is done: with few
#: paths per lane, the packet idles on the lanes whose paths were short (fig6 Bunny, 2^17
#: lanes, ~7.6 paths per lane: 71 % of the packets' iterations were used). 2^13 lanes give each
#: lane ~16× more paths, so the sums of path lengths even out. Measured on 2 AVX2 cores,
#: interleaved, 5 rounds, render wall time 2^14 / 2^17 lanes: Line vicinity 0.71, lens
#: connect 0.81, Bunny vicinity 0.83, fig6 0.87, three 0.91, Bunny 128-SPAD bounce 3 0.96;
#: 2^13 / 2^14: 0.94, 0.93, fig6 1.04 (noise). The paths do not depend on it (one random
#: stream per path: path_rng).
LLVM_LANES = 1 << 13
#: SIMD lanes on the GPU (CUDA): enough threads in flight to hide memory latency.
CUDA_LANES = 1 << 20


def default_lanes(backend: str) -> int:
    """Lanes of a render's path loop on ``backend`` (``"cuda"`` or ``"llvm"``)."""
    return CUDA_LANES if backend == "cuda" else LLVM_LANES


#: Largest buffer of connecting vertices of one batch (bytes; see record_capacity).
RECORD_BUDGET_BYTES = 96 << 20


class ConnectionRecords:
    """The connecting vertices of one batch, recorded by the path loop for a second launch
    (:meth:`Kernel._trace`): position, incoming direction, segment and parameter on it,
    medium index, OPL, throughput, laser spot (and wavelength, dispersive scenes) — what the
    connection needs, bit for bit what the loop had. Slots come from an atomic counter;
    vertices past ``capacity`` are counted but not stored.

    Stored as three packets per record (x, d | hit_u, τ, β, n | segment, spot): one packet
    scatter each instead of a scatter per field, so fewer operations (fig6 Bunny on 2 AVX2
    cores: the path loop took the same time within the noise, 444–494 ms against 444–530 ms
    with ten field scatters)."""

    FIELDS = 10   # x (2), d (2), hit_u, tau, beta, n_cur, seg, l: 4 bytes each

    def __init__(self, T, capacity, dispersion):
        self.capacity = int(capacity)
        self.cap = dr.opaque(T.UInt32, self.capacity)
        self.count = dr.zeros(T.UInt32, 1)
        n = self.capacity
        self.xd = dr.empty(T.Float, 4 * n)       # x, d
        self.ftbn = dr.empty(T.Float, 4 * n)     # hit_u, tau, beta, n_cur
        self.sl = dr.empty(T.UInt32, 2 * n)      # seg, l
        self.lam = dr.empty(T.Float, n) if dispersion else None

    @classmethod
    def bytes_per_record(cls, dispersion=False) -> int:
        return 4 * (cls.FIELDS + (1 if dispersion else 0))

    def put(self, K, x, d, seg, hit_u, n_cur, tau, beta, l, lam, active):
        """Record the vertices of the ``active`` lanes (inside the path loop)."""
        A4 = K.g.Array4f
        slot = dr.scatter_inc(self.count, K.UInt32(0), active)
        ok = active & (slot < self.cap)
        dr.scatter(self.xd, A4(x[0], x[1], d[0], d[1]), slot, ok)
        dr.scatter(self.ftbn, A4(hit_u, tau, beta, n_cur), slot, ok)
        dr.scatter(self.sl, K.g.Array2u(seg, l), slot, ok)
        if self.lam is not None:
            dr.scatter(self.lam, lam, slot, ok)

    def get(self, K, n):
        """The first ``n`` records, one lane each, ordered by segment: the lanes of a SIMD
        packet then connect from one segment, so their visible-SPAD lists (gathers, loop
        lengths) are the same (fig6 Bunny render: 1.36 → 1.1 s on 2 cores)."""
        seg = np.asarray(self.sl.numpy()[0:2 * n:2])   # (LLVM: a view, no copy of the buffer)
        if len(seg) and int(seg.max()) < (1 << 16):
            seg = seg.astype(np.uint16)      # NumPy's stable sort is a radix sort: ~5× faster
        # (aligned: a NumPy-made lane input otherwise changes the IR with its address)
        i = K.UInt32(aligned_array(np.argsort(seg, kind="stable"), np.uint32))
        lam = None if self.lam is None else dr.gather(K.Float, self.lam, i)
        xd = dr.gather(K.g.Array4f, self.xd, i)
        ftbn = dr.gather(K.g.Array4f, self.ftbn, i)
        sl = dr.gather(K.g.Array2u, self.sl, i)
        return (K.Array2f(xd[0], xd[1]), K.Array2f(xd[2], xd[3]), sl[0], ftbn[0], ftbn[3],
                ftbn[1], ftbn[2], sl[1], lam)


def record_capacity(n_paths: int, bounce_max: int, dispersion: bool = False) -> int:
    """Connecting vertices the buffer of a batch of ``n_paths`` paths holds: every vertex
    that can connect (at most ``bounce_max − 2`` per path), but no more than
    :data:`RECORD_BUDGET_BYTES` of records (a batch with more is traced again with the
    connections in the path loop)."""
    worst = int(n_paths) * max(1, int(bounce_max) - 2)
    per = ConnectionRecords.bytes_per_record(dispersion)
    return max(1, min(worst, RECORD_BUDGET_BYTES // per))


def record_buffer_bytes(n_paths: int, bounce_max: int, dispersion: bool = False) -> int:
    """Bytes of the connecting-vertex buffer of a batch (the render's memory check)."""
    return record_capacity(n_paths, bounce_max, dispersion) * \
        ConnectionRecords.bytes_per_record(dispersion)


#: The temporal-delay PCG32 streams of a batch use the batch seeds XOR-ed with these.
TEMPORAL_STATE_XOR = 0x5851F42D4C957F2D
TEMPORAL_SEQ_XOR = 0x14057B7EF767814F


def _splitmix64(T, x):
    """splitmix64 finaliser on a UInt64 array (wrapping arithmetic)."""
    U = T.UInt64
    x = x + U(0x9E3779B97F4A7C15)
    z = (x ^ (x >> 30)) * U(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> 27)) * U(0x94D049BB133111EB)
    return z ^ (z >> 31)


def path_rng(T, P, seed_state, seed_seq):
    """PCG32 generators, one per entry of ``P`` (UInt32 path numbers in the batch), with
    *hashed* state and stream: both are splitmix64 hashes of (P, the batch seeds
    ``seed_state`` / ``seed_seq``, opaque UInt64).

    Dr.Jit's ``PCG32(n, initstate, initseq)`` gives entry i the state and increment
    ``initstate + i`` and ``initseq + i``; PCG streams that close together are correlated
    (measured: the per-seed spread of a 10^6-path render was 1.8x the i.i.d. value). As in
    Mitsuba's independent sampler, they are hashed instead.

    The path loop starts each lane with its first path's stream and reseeds it when the lane
    starts its next path, so a path's random numbers depend only on the seed, the batch and
    the path's number: never on the lanes (their count is a speed setting, :data:`LLVM_LANES`,
    :data:`CUDA_LANES`) nor on the paths traced before it in its lane. (Earlier, the paths of
    a lane shared one stream, with 2^17 lanes on the CPU: a batch of at most 2^17 paths had one
    path per lane, and its paths keep the streams they had.)"""
    p = T.UInt64(P)
    s = _splitmix64(T, p ^ seed_state)
    q = _splitmix64(T, (p * T.UInt64(0xD1B54A32D192ED03)) ^ seed_seq)
    rng = T.PCG32(1)
    rng.seed(s, q)
    return rng


def _reseed(K, rng, regen, P, seeds):
    """Give the ``regen`` lanes the stream of their new path number ``P`` (:func:`path_rng`)."""
    fresh = path_rng(K.T, P, *seeds)
    rng.state = dr.select(regen, fresh.state, rng.state)
    rng.inc = dr.select(regen, fresh.inc, rng.inc)


def _wall_vertex(K):
    """The wall's material parameters as a :class:`~refnlos.materials.Vertex` (albedo, and
    the microfacet table of a rough wall)."""
    g, c = K.g, K.c
    v = _materials.Vertex(alb=dr.gather(K.Float, g.mat_albedo, c.wall_mat))
    if dr.hint(K.wall_type.rough, mode='scalar'):
        v.tab = dr.gather(K.UInt32, g.mat_mf, c.wall_mat)
        v.sig = dr.gather(K.Float, g.mf_sigma, v.tab)
    return v


def _wall_eval(K, i, o, v=None):
    """f_wall(i → o) on the wall's front (i: toward the light, o: outgoing direction); ``v``:
    the :func:`_wall_vertex` when the caller has it (gathered once outside a loop)."""
    if v is None:
        v = _wall_vertex(K)
    return K.wall_type.eval(K, v, i, o, K.c.wall_n)


def _deposit(K, value, t_rec, row, s, active):
    """Add ``value`` to H[row, s, bin(t_rec)] (dropped outside the time window)."""
    c = K.c
    fb = dr.floor((t_rec - c.t_start) * c.inv_dt)
    ok = active & (fb >= 0) & (fb < K.Float(c.n_bins)) & (value != 0)
    bi = K.UInt32(dr.maximum(fb, 0.0))
    idx = (row * K.g.n_spads + s) * c.n_bins + bi
    if dr.hint(getattr(K, "acc64", False), mode='scalar'):
        dr.scatter_reduce(dr.ReduceOp.Add, K.H, K.T.Float64(value), idx, ok)
    else:
        dr.scatter_reduce(dr.ReduceOp.Add, K.H, value, idx, ok)


def _deposit_spread(K, value, t_c, half, row, s, active):
    """Deposit ``value`` spread uniformly over the OPL interval [t_c − half, t_c + half]
    (half < Δt/2: at most two bins), the time-Jacobian binning of the quadrature nodes."""
    c = K.c
    t_lo = t_c - half
    f_lo = dr.floor((t_lo - c.t_start) * c.inv_dt)
    edge = c.t_start + (f_lo + 1.0) / c.inv_dt
    frac = dr.select(half > 0, dr.clip((edge - t_lo) / (2.0 * half), 0.0, 1.0), 1.0)
    _deposit(K, value * frac, t_lo, row, s, active & (frac > 0))
    _deposit(K, value * (1.0 - frac), edge + 0.25 / c.inv_dt, row, s, active & (frac < 1))


def _row(K, l):
    return K.UInt32(l) if K.mode == "exhaustive" else K.UInt32(0) + 0 * l


def _temporal(K, what=None):
    """The render's TemporalSpec if it has ``what`` (``"emitter"``, ``"sensor"``,
    ``"scattering"``, ``"wall"``; None: any), else None (Python-level: code specialisation)."""
    tp = getattr(K, "tp", None)
    if tp is None or what is None:
        return tp
    ok = {"emitter": tp.emitter is not None, "sensor": tp.sensor is not None,
          "scattering": bool(tp.scattering), "wall": tp.wall_delay}[what]
    return tp if ok else None


@_syntax
def _vicinity(K, x, d, tau, beta, l, active, trng=None):
    """Vicinity deposit of the wall vertex x (flux beta arriving along d); a sensor profile
    adds one delay per deposit (from ``trng``)."""
    g, c = K.g, K.c
    if dr.hint(K.mode == "confocal", mode='scalar'):
        s = K.UInt32(l)
        s_end = K.UInt32(l) + 1
    elif dr.hint(K.spad_uniform, mode='scalar'):
        uf = (dr.dot(x - c.wall_p0, c.wall_t) - c.spad_u0) * c.spad_inv_du
        lo = dr.maximum(dr.ceil(uf - c.spad_span), 0.0)
        hi = dr.minimum(dr.floor(uf + c.spad_span), K.Float(g.n_spads) - 1.0)
        s = K.UInt32(lo)
        s_end = dr.select(hi >= lo, K.UInt32(dr.maximum(hi, 0.0)) + 1, s)
    else:
        s = K.UInt32(0) + 0 * l
        s_end = K.UInt32(g.n_spads) + 0 * l
    to_sensor = c.sensor_origin - x
    dist_sensor = dr.norm(to_sensor)
    fw = _wall_eval(K, -d, to_sensor / dist_sensor)
    val = beta * fw
    t_rec = tau + c.fal * dist_sensor
    row = _row(K, l)
    s = dr.select(active, s, s_end)
    while dr.hint(s < s_end, label="refnlos vicinity deposits",
                  exclude=[K, g, c]):
        xs = dr.gather(K.Array2f, g.spads, s)
        near = dr.norm(x - xs) <= c.radius
        t_dep = t_rec
        if dr.hint(_temporal(K, "sensor") is not None, mode='scalar'):
            t_dep = t_rec + K.tp.sensor_delay(trng)
        _deposit(K, val * dr.gather(K.Float, g.spad_inv_disc, s, near), t_dep, row, s, near)
        s += 1


@_syntax
def _connect_all(K, v, y, tau, beta, l, active, tangent=None, dl=None, rng=None, trng=None,
                 sink=None):
    """Connection deposits of the hidden vertex y to every SPAD (confocal: SPAD l).

    ``v``: the vertex (:class:`refnlos.materials.Vertex`: incoming direction, facing normal,
    medium index, segment, material kind and parameters); its BSDF is evaluated by the
    non-delta material types the kernel compiles.

    Extruded mode (``rng`` given): each connection segment gets its own 3D length
    r · sec φ (:mod:`.extrusion`). Temporal terms (``trng``, :mod:`.temporal`): each
    connection draws the wall's scattering delay at x_s (if the wall material has one) and a
    sensor delay.

    ``sink`` (the extruded quadrature, :mod:`.deterministic`): instead of depositing,
    ``sink(value, t_flat, r, s, ok)`` receives each connection's value, its in-plane OPL
    t_flat, the length r of the connection segment and the SPAD."""
    g, c = K.g, K.c
    d, nf, n_cur, seg = v.d, v.nf, v.n_cur, v.seg
    if dr.hint(K.mode == "confocal", mode='scalar'):
        s = K.UInt32(l)
        s_end = K.UInt32(l) + 1
    else:
        s = K.UInt32(0) + 0 * l
        s_end = K.UInt32(g.n_spads) + 0 * l
    s = dr.select(active, s, s_end)
    # Table mode: loop over the vertex's visible SPADs only (visible_spads: fully shadowed
    # pairs and SPADs behind the segment left out). Not with random numbers drawn per
    # connection (their streams follow the SPAD index) nor confocal (one SPAD).
    table = (g.occ is not None and len(g.occ) > 2 and K.mode != "confocal" and rng is None
             and trng is None)
    k, k_end = s, s_end                       # the loop runs over SPADs, or table entries
    if dr.hint(table, mode='scalar'):
        e = dr.gather(g.Array4f, g.seg_pe, seg)
        side = dr.select(e[2] * nf[1] - e[3] * nf[0] > 0, 0, 1)
        ran = dr.gather(g.Array2u, g.occ[2], 2 * seg + side, active)
        k = K.UInt32(ran[0])
        k_end = k + dr.select(active, ran[1], 0)
    row = _row(K, l)
    spawn = shadow_origin(y, nf)
    by_intervals = dr.full(K.Bool, False, dr.width(y))
    if dr.hint(g.occ is not None, mode='scalar'):
        pair0 = seg * g.n_spads
        # The intervals cover t in [0, 1]: a hit within the end tolerance just past an end
        # of its segment is decided as at that end (fig6 Bunny: 200 of 655 957 vertices, up
        # to 2.5 % of a sliver segment's length outside; a float64 ray test finds all 2154
        # of their connections in fully shadowed pairs blocked)
        u_iv = dr.clip(v.hit_u, 0.0, 1.0)
    wv = _wall_vertex(K)                      # loop-invariant: gathered once
    while dr.hint(k < k_end, label="refnlos connections", exclude=[K, g, c, v, wv]):
        if dr.hint(table, mode='scalar'):
            ent = dr.gather(g.Array4u, g.occ[3], k)
            s = ent[0]
        else:
            s = k
        xs = dr.gather(K.Array2f, g.spads, s)
        to_s = xs - y
        r = dr.norm(to_s)
        w = to_s / r
        cos_y = dr.dot(w, nf)
        cos_s = -dr.dot(w, c.wall_n)
        ok = (cos_y > 0) & (cos_s > 0)
        fy = dr.zeros(K.Float, dr.width(w))
        for mt in K.non_delta:                # Python loop: the compiled non-delta types
            fy = dr.select(v.kind == mt.kind, mt.eval(K, v, -d, w, nf), fy)
        ds = dr.gather(K.Float, g.spad_sensor_dist, s)
        fw = _wall_eval(K, -w, (c.sensor_origin - xs) / ds, wv)
        val = beta * fy * cos_y * cos_s / r * fw
        ok &= val > 0
        t_ray = shadow_length(r)
        if dr.hint(table, mode='scalar'):
            # The pair's first shadow interval is in the entry; the others (rare) in g.occ[1]
            ta = dr.reinterpret_array(K.Float, ent[1])
            tb = dr.reinterpret_array(K.Float, ent[2])
            ok &= ~((ta <= u_iv) & (u_iv <= tb))
            n_iv = ent[3] & ((1 << _VIS_COUNT_BITS) - 1)
            by_intervals = n_iv <= OCCLUDER_INTERVALS
            more = g.Array2u(ent[3] >> _VIS_COUNT_BITS, n_iv - 1)
            ok &= ~_in_shadow(K, u_iv, more, ok & by_intervals & (n_iv > 1))
        elif dr.hint(g.occ is not None, mode='scalar'):
            # Exact visibility from the pair's shadow intervals (build_occluder_intervals).
            head = dr.gather(g.Array2u, g.occ[0], pair0 + s, ok)
            by_intervals = head[1] <= OCCLUDER_INTERVALS
            ok &= ~_in_shadow(K, u_iv, head, ok & by_intervals)
        ok &= ~_ray_blocked(K, spawn, w, t_ray, seg, ok & ~by_intervals)
        t_dl = c.fal * ds
        if dr.hint(_temporal(K, "wall") is not None, mode='scalar'):
            t_dl = t_dl + K.tp.wall_scatter_delay(trng)
        if dr.hint(_temporal(K, "sensor") is not None, mode='scalar'):
            t_dl = t_dl + K.tp.sensor_delay(trng)
        if dr.hint(sink is not None, mode='scalar'):
            sink(val, tau + r + t_dl, r, s, ok)
        elif dr.hint(rng is not None, mode='scalar'):
            sec = sample_sec_phi(rng)
            _deposit(K, val, tau + n_cur * r * sec + t_dl, row, s, ok)
        elif dr.hint(tangent is None, mode='scalar'):
            _deposit(K, val, tau + n_cur * r + t_dl, row, s, ok)
        else:
            half = 0.5 * dl * dr.abs(dr.dot(tangent, d - w))
            _deposit_spread(K, val, tau + r + c.fal * ds, half, row, s, ok)
        k += 1


@_syntax
def _ray_blocked(K, o, w, t_ray, seg, active):
    """Whether the shadow ray o + t w, 0 < t < t_ray, from segment ``seg`` hits a segment but
    the relay wall (any hit, BVH or brute force). Wrapped in a loop that runs at most once:
    a SIMD packet none of whose lanes needs a ray test (with shadow intervals, nearly all)
    skips the traversal's set-up too."""
    g = K.g
    blocked = dr.full(K.Bool, False, dr.width(t_ray))
    todo = K.Bool(active)
    while dr.hint(todo, label="refnlos shadow ray", exclude=[K, g]):
        t_hit, hit, u_hit = intersect(g, o, w, t_ray, seg, todo, True, to_wall=True)
        blocked |= todo & (hit != NO_HIT)
        todo = dr.full(K.Bool, False, dr.width(t_ray))
    return blocked


@_syntax
def _in_shadow(K, u, head, active):
    """Whether parameter ``u`` lies in one of the pair's shadow intervals (``head``: first
    interval, count; at most OCCLUDER_INTERVALS, sorted)."""
    g = K.g
    blocked = dr.full(K.Bool, False, dr.width(u))
    k = K.UInt32(head[0])
    end = K.UInt32(head[0] + head[1])
    while dr.hint(active & (k < end) & ~blocked, label="refnlos shadow intervals",
                  exclude=[K, g]):
        iv = dr.gather(K.Array2f, g.occ[1], k)
        blocked |= (iv[0] <= u) & (u <= iv[1])
        k = dr.select(iv[0] > u, end, k + 1)      # sorted: none further can hold u
    return blocked


@_syntax
def _trace_paths(K, rng, trng=None):
    """The path loop of one batch; returns the per-lane vertex count.

    ``trng``: the temporal-delay stream (:mod:`.temporal`; emitter delay at the start of a
    path, scattering delay at every vertex on a delayed material, sensor delay per deposit)."""
    g, c, f = K.g, K.c, K.f
    Float, UInt32, Bool = K.Float, K.UInt32, K.Bool

    # ------------------------------------------------------------ the path loop's state
    # One lane traces paths first .. first + count − 1 one after the other (regeneration).
    path = UInt32(0) + 0 * K.first               # the lane's current path (0 .. count − 1)
    # Vertex x_k of the current path: laser spot l, position x, incoming travel direction d,
    # OPL so far tau (m), the segment hit and the parameter on it.
    l, x, d, tau, seg, hit_u, beta = _start_path(K, K.first, rng, K.count > 0)
    if dr.hint(_temporal(K, "emitter") is not None, mode='scalar'):
        tau = tau + K.tp.emitter_delay(trng)     # emitter delay (second RNG stream)
    #                                              beta: flux arriving at x_k (unit power)
    k = UInt32(1) + 0 * l                        # vertex number (x1: the laser spot, or
    #                                              a spread's first hit)
    n_cur = dr.full(Float, 1.0, dr.width(l))     # refractive index of the current medium
    prev_delta = dr.full(Bool, True, dr.width(l))  # x_{k−1} was a delta vertex (or the laser)
    chain = dr.zeros(Float, dr.width(l))         # extruded: in-plane OPL since the last
    #                                              non-delta vertex (committed with one sec φ)
    lam = sample_wavelength(K, rng) if f.get("has_dispersion") else None  # λ (µm) of the path
    active = K.count > 0                         # the lane still traces a path
    nverts = dr.select(active, UInt32(1), UInt32(0))  # vertices traced (statistics)
    # --------------------------------------------------------------------------------------
    while dr.hint(active, label="refnlos path loop", exclude=[K, g, c]):
        # ---------------- process vertex x_k (segment `seg`, incoming direction d)
        is_wall = seg == g.wall_id
        v = gather_vertex(K, d, seg, hit_u, n_cur, lam)
        m, kind, ng = v.m, v.kind, v.ng
        cos_d = dr.dot(d, ng)
        non_delta = dr.full(Bool, False, dr.width(m))
        for mt in K.non_delta:
            non_delta |= kind == mt.kind
        if dr.hint(K.extruded, mode='scalar'):
            # The specular chain that ends at this non-delta vertex gets one elevation φ.
            sec = sample_sec_phi(rng)
            commit = non_delta & (chain > 0)
            tau = dr.select(commit, tau + chain * sec, tau)
            chain = dr.select(commit, 0.0, chain)
        if dr.hint(_temporal(K, "scattering") is not None, mode='scalar'):
            # Scattering delay of this vertex: shared by its deposits and its continuation.
            tau = tau + K.tp.scatter_delay(m, trng)
        in_window = (k >= c.bmin) & (k <= c.bmax)
        if dr.hint(K.connect, mode='scalar'):
            do_vic = is_wall & prev_delta & in_window
        else:
            do_vic = is_wall & in_window
        front = (cos_d < 0) & (dr.dot(c.sensor_origin - x, c.wall_n) > 0)
        _vicinity(K, x, d, tau, beta, l, active & do_vic & front, trng)
        if dr.hint(K.tally, mode='scalar'):
            dr.scatter_reduce(dr.ReduceOp.Add, K.flux, beta, dr.minimum(k, c.bmax + 1), active)
            # Diagnostic: hits on the inside of a closed opaque shape (a leak).
            opaque = dr.full(Bool, True, dr.width(kind))
            for mt in K.transmissive:
                opaque &= kind != mt.kind
            back = active & (dr.gather(UInt32, g.seg_closed, seg) > 0) & opaque & (cos_d > 0)
            dr.scatter_reduce(dr.ReduceOp.Add, K.back, UInt32(1), UInt32(0), back)
        if dr.hint(K.connect, mode='scalar'):
            do_con = (active & ~is_wall & non_delta & (k + 1 >= c.bmin) & (k + 1 <= c.bmax)
                      & (k + 1 != c.skip_bounce))
            beta_con = beta              # flux of the connection (thinned: / p)
            if dr.hint(K.connect_p is not None, mode='scalar'):
                # Thinning (refnlos.transport.thinning): a vertex connects with probability
                # p, weighted 1 / p (unbiased); compiled only for p < 1.
                do_con &= rng.next_float32() < K.connect_p[0]
                beta_con = beta * K.connect_p[1]
            if dr.hint(K.records is not None, mode='scalar'):
                K.records.put(K, x, d, seg, hit_u, n_cur, tau, beta_con, l, lam, do_con)
            elif dr.hint(K.extruded, mode='scalar'):
                _connect_all(K, v, x, tau, beta_con, l, do_con, rng=rng, trng=trng)
            else:
                _connect_all(K, v, x, tau, beta_con, l, do_con, trng=trng)

        # ---------------- sample the continuation
        wo, w, delta, n_next = sample_bsdf(K, v, rng)
        beta *= w

        # ---------------- termination
        if dr.hint(K.connect, mode='scalar'):
            stop = (k >= c.bmax) | (~delta & (k + 1 >= c.bmax))
        else:
            stop = k >= c.bmax
        dist_wall = dr.abs(dr.dot(x - c.wall_p0, c.wall_n))
        if dr.hint(K.extruded, mode='scalar'):
            stop |= tau + chain + dist_wall >= c.t_cull
        else:
            stop |= tau + dist_wall >= c.t_cull
        stop |= beta <= 0
        active &= ~stop

        # ---------------- trace the next segment
        spawn, uc = spawn_on_segment(K, seg, hit_u, ng, wo)
        # Scene box exit (absorbing; geometry on the box edge counts).
        t_box = box_exit(K, c.box_min, c.box_max, spawn, wo) + BOX_EXIT_SLACK_M
        if dr.hint(g.cells is not None, mode='scalar'):
            t, hit, u = intersect_cells(g, spawn, wo, t_box, seg, uc, active)
        else:
            t, hit, u = intersect(g, spawn, wo, t_box, seg, active)
        found = active & (hit != NO_HIT)
        x_next = spawn + t * wo
        # OPL of the segment from the vertex itself, not from the offset spawn point (the
        # spawn offsets would shorten every segment by up to ~1 µm, a bias that matters at a
        # window edge: measured 4 % in the onset bin of a mirror corridor).
        r_seg = dr.norm(x_next - x)
        x = dr.select(found, x_next, x)
        if dr.hint(K.extruded, mode='scalar'):
            chain = dr.select(found, chain + n_next * r_seg, chain)
        else:
            tau = dr.select(found, tau + n_next * r_seg, tau)
        d = dr.select(found, wo, d)
        n_cur = dr.select(found, n_next, n_cur)
        seg = dr.select(found, hit, seg)
        hit_u = dr.select(found, u, hit_u)
        prev_delta = delta
        k += 1
        nverts += dr.select(found, 1, 0)
        # ---------------- regenerate: the lane starts its next path
        regen = ~found & (path + 1 < K.count)
        path = dr.select(regen, path + 1, path)
        _reseed(K, rng, regen, K.first + path, K.seeds)
        if dr.hint(trng is not None, mode='scalar'):
            _reseed(K, trng, regen, K.first + path, K.tseeds)
        l2, x2, d2, tau2, seg2, u2_, beta2 = _start_path(K, K.first + path, rng, regen)
        if dr.hint(_temporal(K, "emitter") is not None, mode='scalar'):
            tau2 = tau2 + K.tp.emitter_delay(trng)
        l = dr.select(regen, l2, l)
        x = dr.select(regen, x2, x)
        d = dr.select(regen, d2, d)
        tau = dr.select(regen, tau2, tau)
        if dr.hint(K.extruded, mode='scalar'):
            chain = dr.select(regen, 0.0, chain)
        if dr.hint(f.get("has_dispersion", False), mode='scalar'):
            lam = dr.select(regen, sample_wavelength(K, rng), lam)
        seg = dr.select(regen, seg2, seg)
        hit_u = dr.select(regen, u2_, hit_u)
        beta = dr.select(regen, beta2, beta)
        k = dr.select(regen, 1, k)
        n_cur = dr.select(regen, 1.0, n_cur)
        prev_delta |= regen
        nverts += dr.select(regen, 1, 0)
        active = found | regen
    return nverts


def sample_wavelength(K, rng):
    """λ in µm of a new path: ``K.wavelength_um`` when fixed, else uniform in
    [WAVELENGTH_MIN_NM, WAVELENGTH_MAX_NM] (one draw)."""
    fixed = getattr(K, "wavelength_um", None)
    u = rng.next_float32()
    if fixed is not None:
        return K.Float(fixed) + 0.0 * u
    lo, hi = WAVELENGTH_MIN_NM * 1e-3, WAVELENGTH_MAX_NM * 1e-3
    return lo + (hi - lo) * u


def gather_vertex(K, d, seg, hit_u, n_cur, lam=None):
    """The :class:`~refnlos.materials.Vertex` of a hit on segment ``seg`` along ``d``: material
    index, kind and albedo, the geometric normal and its copy facing the incoming side, and —
    when the kernel compiles a rough material — the microfacet table and roughness."""
    g = K.g
    m = dr.gather(K.UInt32, g.seg_mat, seg)
    alb = dr.gather(K.Float, g.mat_albedo, m)
    ng = dr.gather(K.Array2f, g.seg_ng, seg)
    v = _materials.Vertex(d=d, ng=ng, nf=dr.select(dr.dot(d, ng) < 0, ng, -ng), seg=seg,
                          hit_u=hit_u, n_cur=n_cur, m=m, kind=dr.gather(K.UInt32, g.mat_kind, m),
                          alb=alb, tab=K.UInt32(0) + 0 * m, sig=K.Float(1.0) + 0 * alb, lam=lam)
    if dr.hint(any(t.rough for t in K.materials), mode='scalar'):
        v.tab = dr.gather(K.UInt32, g.mat_mf, m)
        v.sig = dr.gather(K.Float, g.mf_sigma, v.tab)
    return v


def sample_bsdf(K, v, rng):
    """Sample the continuation at vertex ``v`` (:class:`~refnlos.materials.Vertex`):
    (wo, weight, delta, n_next).

    Two uniform numbers are drawn per vertex whatever the material; each material type the
    kernel compiles (``K.materials``: those the scene uses, :mod:`refnlos.materials`) samples
    and its result is selected on its lanes.
    """
    u1 = rng.next_float32()
    u2 = rng.next_float32()
    wo = dr.zeros(K.Array2f, dr.width(u1))
    w = dr.zeros(K.Float, dr.width(u1))
    delta = dr.full(K.Bool, False, dr.width(u1))
    n_next = K.Float(v.n_cur)
    for mt in K.materials:                     # Python loop: one code block per material type
        wo_m, w_m, n_m = mt.sample(K, v, u1, u2)
        sel = v.kind == mt.kind
        wo = dr.select(sel, wo_m, wo)
        w = dr.select(sel, w_m, w)
        if mt.is_delta:
            delta |= sel
        if n_m is not None:
            n_next = dr.select(sel, n_m, n_next)
    return wo, w, delta, n_next


def _transmissive_kinds():
    return [t.kind for t in _materials.types() if t.transmissive]


def _start_path(K, P, rng, active):
    """Initial state of path number P: (l, x, d, τ, segment, parameter, β).

    Laser: spot l = P // paths_per_spot, x = x_l (vertex 1 on the wall), d = the laser
    direction, τ = |x0 − x_l| (if first_and_last), β = 1; no random number is drawn. Another
    spread (``K.spread``): :func:`_start_spread`, whose draws advance only the ``active``
    lanes' streams."""
    if dr.hint(K.spread is not None, mode='scalar'):
        return _start_spread(K, P, rng, active)
    g, c = K.g, K.c
    l = P // K.per_spot
    x = dr.gather(K.Array2f, g.spots, l)
    to_x = x - c.laser_origin
    dist0 = dr.norm(to_x)
    d = to_x / dist0
    tau = c.fal * dist0
    seg = K.UInt32(g.wall_id) + 0 * l
    q0 = dr.gather(g.Array4f, g.seg_pe, seg)
    il = dr.gather(K.Float, g.seg_aux, 2 * seg)
    hit_u = ((x[0] - q0[0]) * q0[2] + (x[1] - q0[1]) * q0[3]) * il * il  # x1 on the wall
    return l, x, d, tau, seg, hit_u, dr.full(K.Float, 1.0, dr.width(l))


def _start_spread(K, P, rng, active):
    """:func:`_start_path` of a light device with a spread (``K.spread`` = (name, full cone
    angle, width); :class:`~refnlos.scene.model.LaserDevice`): a ray from the device aimed at
    the laser spot x_l, traced to its first hit x1 (any segment). Two uniform numbers per path:

    - ``point``: direction uniform in angle over 2π from x0;
    - ``cone``: uniform in angle over the full angle about the aim, from x0;
    - ``beam``: from x0 + (u − ½)·width·p (p ⊥ aim), along the aim;
    - ``area``: from the same strip, cosine-distributed about the aim (sin θ = 2u − 1).

    β = 1 per path (unit emitted power); a ray that hits nothing before the scene box carries
    β = 0 and ends at its first vertex (placed on the wall, so it deposits nothing)."""
    g, c = K.g, K.c
    Float, Array2f = K.Float, K.Array2f
    name, angle, width = K.spread
    l = P // K.per_spot
    spot = dr.gather(Array2f, g.spots, l)
    aim = dr.normalize(spot - c.laser_origin)
    perp = Array2f(-aim[1], aim[0])
    u1 = rng.next_float32(active)
    u2 = rng.next_float32(active)
    o = Array2f(c.laser_origin)
    if dr.hint(name == "point", mode='scalar'):
        sn, cs = dr.sincos(2.0 * dr.pi * u1)
        w = Array2f(cs, sn)
    elif dr.hint(name == "cone", mode='scalar'):
        sn, cs = dr.sincos((u1 - 0.5) * angle)
        w = cs * aim + sn * perp
    else:   # beam, area: a strip of the given width across the aim
        o = o + ((u1 - 0.5) * width) * perp
        if dr.hint(name == "beam", mode='scalar'):
            w = Array2f(aim)
        else:
            sn = dr.fma(2.0, u2, -1.0)
            w = dr.safe_sqrt(1.0 - sn * sn) * aim + sn * perp
    t_box = box_exit(K, c.box_min, c.box_max, o, w) + BOX_EXIT_SLACK_M
    t, hit, u = intersect(g, o, w, t_box, K.UInt32(NO_HIT), active)
    found = active & (hit != NO_HIT)
    x = dr.select(found, o + t * w, spot)
    seg = dr.select(found, hit, K.UInt32(g.wall_id) + 0 * l)
    beta = dr.select(found, Float(1.0), Float(0.0))
    tau = c.fal * dr.select(found, dr.norm(x - o), 0.0)
    return l, x, w, tau, seg, dr.select(found, u, 0.0), beta
