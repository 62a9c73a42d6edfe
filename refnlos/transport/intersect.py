"""Ray–segment intersection kernels (Dr.Jit, symbolic loops): brute force, a threaded BVH, and
the direction cells of rays that leave a segment (:func:`intersect_cells`; the path loop's
rays in scenes with a BVH: 1.6 list tests per Bunny ray against 17.7 BVH iterations).

The segment test solves o + t d = p0 + u e (e = p1 − p0) with 2D cross products,
t = (w × e) / (d × e), u = (w × d) / (d × e), w = p0 − o, and accepts the *closed* interval
u ∈ [−tol/|e|, 1 + tol/|e|] with an absolute tolerance ``SEGMENT_TOL_M``: adjacent segments of a
closed polygon overlap by a micrometre at their shared vertex, so no ray slips between them.
Self-intersection is avoided by excluding the segment the ray starts on (a flat segment cannot be
hit twice in a row) and by spawning rays a little off the surface (see the tracer). Closed opaque
shapes are back-face culled: light cannot be inside them, so a hit on the inside of such a
segment (a grazing ray in the tolerance zone past a convex corner, or a ray spawned across a
sharp reflex corner) is ignored instead of reflecting light into the shape.
"""
from __future__ import annotations

SEGMENT_TOL_M = 1e-6
NO_HIT = 0xFFFFFFFF


from . import bvh as _bvh
from ..runtime.backend import drjit as _drjit, syntax as _syntax

_COUNT_MASK = (1 << _bvh.COUNT_BITS) - 1

dr = _drjit()


def _segment_hit(o, d, q, inv_len, cull, i, exclude, b_num, b_den, active):
    """Division-free test of segment ``i`` (q = (p0_x, p0_y, e_x, e_y)) against the best hit so
    far, t_best = b_num / b_den (b_den > 0).

    With s = sign(d × e) it compares t·|d × e| = s (w × e) and u·|d × e| = s (w × d), so the
    caller divides only for the hit it keeps. Returns ``(hit, tn, aden, un)``: t = tn / aden,
    u = un / aden. ``inv_len`` = 1/|e| scales the end tolerance ``SEGMENT_TOL_M``; ``cull``
    (±1 or 0) rejects hits from inside a closed opaque shape.
    """
    den = d[0] * q[3] - d[1] * q[2]
    sgn = dr.select(den < 0, -1.0, 1.0)
    aden = dr.abs(den)
    wx, wy = q[0] - o[0], q[1] - o[1]
    tn = (wx * q[3] - wy * q[2]) * sgn
    un = (wx * d[1] - wy * d[0]) * sgn
    tol = SEGMENT_TOL_M * inv_len * aden
    hit = (active & (aden > 0) & (tn > 0) & (tn * b_den < b_num * aden) & (un >= -tol)
           & (un <= aden + tol) & (i != exclude) & (cull * den <= 0))
    return hit, tn, aden, un


def _keep(hit, tn, aden, un, i, b_num, b_den, u_num, idx):
    """The best hit as fractions (t = b_num / b_den, u = u_num / b_den) after
    :func:`_segment_hit` of segment ``i``: replaced where ``hit``."""
    return (dr.select(hit, tn, b_num), dr.select(hit, aden, b_den), dr.select(hit, un, u_num),
            dr.select(hit, i, idx))


def _seg_test(g, o, d, i, t_best, idx, u_best, exclude, active):
    """Closest of (segment ``i``, the best hit ``t_best, idx, u_best``)."""
    q = dr.gather(g.Array4f, g.seg_pe, i, active)
    aux = dr.gather(g.Array2f, g.seg_aux, i, active)
    hit, tn, aden, un = _segment_hit(o, d, q, aux[0], aux[1], i, exclude, t_best, 1.0, active)
    inv = dr.rcp(aden)
    return (dr.select(hit, tn * inv, t_best), dr.select(hit, i, idx),
            dr.select(hit, un * inv, u_best))


@_syntax
def intersect_brute_force(g, o, d, t_max, exclude, active, to_wall=False):
    """Closest hit by testing every segment (``to_wall``: but the relay wall)."""
    t_best = g.Float(t_max)
    idx = dr.full(g.UInt32, NO_HIT, dr.width(t_best))
    u_best = dr.zeros(g.Float, dr.width(t_best))
    i = g.UInt32(0)
    while dr.hint(active & (i < g.n_seg), label="refnlos brute-force hit", exclude=[g]):
        test = active
        if dr.hint(to_wall, mode='scalar'):
            test = active & (i != g.wall_id)
        t_best, idx, u_best = _seg_test(g, o, d, i, t_best, idx, u_best, exclude, test)
        i += 1
    return t_best, idx, u_best


@_syntax
def intersect_bvh(g, o, d, t_max, exclude, active, any_hit=False, to_wall=False):
    """Closest hit (or any hit) by stackless traversal of the threaded BVH.

    One flat loop (a small state machine, no nested loop): an iteration tests one segment of
    the current leaf while ``j < j_end``, else visits the node ``node``. SIMD lanes then stay in
    step whatever mix of node visits and segment tests they need. Segments and nodes are items
    of one table (:func:`refnlos.transport.bvh.item_records`), so every iteration gathers one
    4-float and one 2-word record for either kind.

    The segment test is :func:`_segment_hit` (division-free); the best hit is kept as the
    fraction t = b_num / b_den, and the two divisions happen once, after the loop.
    """
    tiny = 1e-12
    dx = dr.select(dr.abs(d[0]) < tiny, dr.select(d[0] < 0, -tiny, tiny), d[0])
    dy = dr.select(dr.abs(d[1]) < tiny, dr.select(d[1] < 0, -tiny, tiny), d[1])
    ix, iy = dr.rcp(dx), dr.rcp(dy)
    ox, oy = o[0] * ix, o[1] * iy
    # Direction quadrant -> near-first layout, items [base, end).
    quad = dr.select(d[0] < 0, g.UInt32(1), g.UInt32(0)) + dr.select(d[1] < 0, g.UInt32(2),
                                                                      g.UInt32(0))
    base = g.node_base + quad * g.n_nodes
    end = base + g.n_nodes
    b_num = g.Float(t_max)
    idx = dr.full(g.UInt32, NO_HIT, dr.width(b_num))
    u_num = dr.zeros(g.Float, dr.width(b_num))
    if dr.hint(g.bvh.separate_wall and not to_wall, mode='scalar'):
        b_num, idx, u_num = _seg_test(g, o, d, g.wall_id, b_num, idx, u_num, exclude, active)
    b_den = g.Float(1.0) + 0 * b_num
    node = dr.select(active, base, end)
    j = g.UInt32(0) + 0 * node
    j_end = g.UInt32(0) + 0 * node
    go = active & (node < end)
    if dr.hint(any_hit, mode='scalar'):
        go &= idx == NO_HIT
    while dr.hint(go, label="refnlos BVH traversal", exclude=[g]):
        in_leaf = j < j_end
        visit = ~in_leaf
        item = dr.select(in_leaf, j, node)
        q = dr.gather(g.Array4f, g.item4, item, go)
        w = dr.gather(g.Array2u, g.item2, item, go)
        # -- a segment of the current leaf: q = (p0, e), w = bits of (1/|e|, cull)
        hit, tn, aden, un = _segment_hit(o, d, q, dr.reinterpret_array(g.Float, w[0]),
                                         dr.reinterpret_array(g.Float, w[1]), j, exclude,
                                         b_num, b_den, in_leaf)
        b_num, b_den, u_num, idx = _keep(hit, tn, aden, un, j, b_num, b_den, u_num, idx)
        # -- or a node: q = box, w = (escape item, start << COUNT_BITS | count)
        tx0, tx1 = dr.fma(q[0], ix, -ox), dr.fma(q[2], ix, -ox)
        ty0, ty1 = dr.fma(q[1], iy, -oy), dr.fma(q[3], iy, -oy)
        tnear = dr.maximum(dr.maximum(dr.minimum(tx0, tx1), dr.minimum(ty0, ty1)), 0.0)
        tfar = dr.minimum(dr.maximum(tx0, tx1), dr.maximum(ty0, ty1))
        hitbox = visit & (tnear <= tfar) & (tnear * b_den <= b_num)
        cnt = w[1] & _COUNT_MASK
        leaf = hitbox & (cnt > 0)
        start = w[1] >> _bvh.COUNT_BITS
        j = dr.select(in_leaf, j + 1, dr.select(leaf, start, j))
        j_end = dr.select(leaf, start + cnt, j_end)
        node = dr.select(visit, dr.select(hitbox & ~leaf, node + 1, w[0]), node)
        go = (j < j_end) | (node < end)
        if dr.hint(any_hit, mode='scalar'):
            go &= idx == NO_HIT
    inv_den = dr.rcp(b_den)
    return b_num * inv_den, idx, u_num * inv_den


def pseudo_angle(d):
    """Pseudo-angle in [0, 4) of the direction d (0 at +x, 1 at +y, 2 at −x, 3 at −y), monotone
    in the polar angle: y/(|x|+|y|) per quadrant (any Dr.Jit float type; the direction cells
    bin rays by it, :mod:`refnlos.transport.direction_cells`)."""
    a = dr.abs(d[0]) + dr.abs(d[1])
    x, y = d[0] / a, d[1] / a
    return dr.select(y >= 0, dr.select(x >= 0, y, 1.0 - x), dr.select(x < 0, 2.0 - y, 3.0 + x))


@_syntax
def intersect_cells(g, o, d, t_max, seg, u_seg, active):
    """Closest hit of a ray that leaves segment ``seg`` at parameter ``u_seg``, from the
    candidate list of its direction cell (:mod:`refnlos.transport.direction_cells`).

    ``o`` must be the tracer's spawn point: the segment point at ``u_seg`` (within the spawn
    margins, :mod:`.rays`) moved 1 µm off the surface; the lists are padded for
    no more. The relay wall is tested first; then the cell's segments in increasing order of
    their distance bound, stopping once the best hit is closer than the next bound. The list
    holds every segment a ray of the cell can hit, so the result is the brute-force closest hit.
    """
    t_best = g.Float(t_max)
    idx = dr.full(g.UInt32, NO_HIT, dr.width(t_best))
    u_best = dr.zeros(g.Float, dr.width(t_best))
    if dr.hint(g.bvh.separate_wall, mode='scalar'):
        t_best, idx, u_best = _seg_test(g, o, d, g.wall_id, t_best, idx, u_best, seg, active)
    org = dr.gather(g.Array2u, g.cell_origin, seg, active)
    piece = dr.minimum(g.UInt32(dr.maximum(u_seg, 0.0) * g.Float(org[1])), org[1] - 1)
    b = dr.minimum(g.UInt32(pseudo_angle(d) * g.cell_bin_scale), g.cell_n_bins - 1)
    cell = (org[0] + piece) * g.cell_n_bins + b
    i = dr.gather(g.UInt32, g.cell_start, cell, active)
    i_end = dr.gather(g.UInt32, g.cell_start, cell + 1, active)
    b_num = t_best
    b_den = g.Float(1.0) + 0 * b_num
    u_num = u_best
    while dr.hint(i < i_end, label="refnlos cell list", exclude=[g]):
        ent = dr.gather(g.UInt32, g.cell_entry, i)
        j = ent & 0xFFFF
        more = g.Float(ent >> 16) * g.cell_lb_scale * b_den < b_num
        q = dr.gather(g.Array4f, g.seg_pe, j, more)
        aux = dr.gather(g.Array2f, g.seg_aux, j, more)
        hit, tn, aden, un = _segment_hit(o, d, q, aux[0], aux[1], j, seg, b_num, b_den, more)
        b_num, b_den, u_num, idx = _keep(hit, tn, aden, un, j, b_num, b_den, u_num, idx)
        i = dr.select(more, i + 1, i_end)
    inv_den = dr.rcp(b_den)
    return b_num * inv_den, idx, u_num * inv_den


def intersect(g, o, d, t_max, exclude, active, any_hit=False, to_wall=False):
    """``(t, index, u)`` of the closest segment hit closer than ``t_max`` (index ``NO_HIT`` if
    none), skipping segment ``exclude``. ``g`` is the uploaded geometry. ``any_hit``: stop at
    the first hit found (shadow rays; t and u are then not the closest). ``to_wall``: the ray
    ends at a point of the relay wall (shadow rays to a SPAD or laser spot), which is not
    tested: the wall cannot block a ray to its own point, and a grazing ray's float32 hit
    test did find it a few micrometres short of that point (the wall is separate from the
    tree, see :mod:`.bvh`, or skipped in the brute-force loop)."""
    if g.bvh is None:
        return intersect_brute_force(g, o, d, t_max, exclude, active, to_wall)
    return intersect_bvh(g, o, d, t_max, exclude, active, any_hit, to_wall)
