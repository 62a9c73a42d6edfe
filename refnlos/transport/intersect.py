"""Ray–segment intersection kernels (Dr.Jit, symbolic loops): brute force and a threaded BVH.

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


from .backend import drjit as _drjit

dr = _drjit()


def _seg_test(g, o, d, i, t_best, idx, u_best, exclude, active):
    q = dr.gather(g.Array4f, g.seg_pe, i, active)
    ex, ey = q[2], q[3]
    wx, wy = q[0] - o[0], q[1] - o[1]
    den = d[0] * ey - d[1] * ex
    inv = dr.rcp(den)
    t = (wx * ey - wy * ex) * inv
    u = (wx * d[1] - wy * d[0]) * inv
    aux = dr.gather(g.Array2f, g.seg_aux, i, active)
    tol = SEGMENT_TOL_M * aux[0]
    hit = (active & (den != 0) & (t > 0) & (t < t_best) & (u >= -tol) & (u <= 1 + tol)
           & (i != exclude) & (aux[1] * den <= 0))
    return (dr.select(hit, t, t_best), dr.select(hit, i, idx), dr.select(hit, u, u_best))


@dr.syntax
def intersect_brute_force(g, o, d, t_max, exclude, active):
    """Closest hit by testing every segment."""
    t_best = g.Float(t_max)
    idx = dr.full(g.UInt32, NO_HIT, dr.width(t_best))
    u_best = dr.zeros(g.Float, dr.width(t_best))
    i = g.UInt32(0)
    while active & (i < g.n_seg):
        t_best, idx, u_best = _seg_test(g, o, d, i, t_best, idx, u_best, exclude, active)
        i += 1
    return t_best, idx, u_best


@dr.syntax
def intersect_bvh(g, o, d, t_max, exclude, active, any_hit=False):
    """Closest hit (or any hit) by stackless traversal of the threaded BVH.

    One flat loop (a small state machine, no nested loop): an iteration tests one segment of
    the current leaf while ``j < j_end``, else visits the node ``node``. SIMD lanes then stay in
    step whatever mix of node visits and segment tests they need.
    """
    t_best = g.Float(t_max)
    idx = dr.full(g.UInt32, NO_HIT, dr.width(t_best))
    u_best = dr.zeros(g.Float, dr.width(t_best))
    tiny = 1e-12
    dx = dr.select(dr.abs(d[0]) < tiny, dr.select(d[0] < 0, -tiny, tiny), d[0])
    dy = dr.select(dr.abs(d[1]) < tiny, dr.select(d[1] < 0, -tiny, tiny), d[1])
    ix, iy = dr.rcp(dx), dr.rcp(dy)
    ox, oy = o[0] * ix, o[1] * iy
    # Direction quadrant -> near-first layout [base, end).
    quad = dr.select(d[0] < 0, g.UInt32(1), g.UInt32(0)) + dr.select(d[1] < 0, g.UInt32(2),
                                                                      g.UInt32(0))
    base = quad * g.n_nodes
    end = base + g.n_nodes
    if dr.hint(g.bvh.separate_wall, mode='scalar'):
        t_best, idx, u_best = _seg_test(g, o, d, g.wall_id, t_best, idx, u_best, exclude,
                                        active)
    node = dr.select(active, base, end)
    j = g.UInt32(0) + 0 * node
    j_end = g.UInt32(0) + 0 * node
    go = active & (node < end)
    while go:
        in_leaf = j < j_end
        # -- a segment of the current leaf
        t_seg, idx_seg, u_seg = _seg_test(g, o, d, j, t_best, idx, u_best, exclude, in_leaf)
        t_best = dr.select(in_leaf, t_seg, t_best)
        idx = dr.select(in_leaf, idx_seg, idx)
        u_best = dr.select(in_leaf, u_seg, u_best)
        # -- or a node
        visit = ~in_leaf
        b = dr.gather(g.Array4f, g.node_box, node, visit)
        tx0, tx1 = dr.fma(b[0], ix, -ox), dr.fma(b[2], ix, -ox)
        ty0, ty1 = dr.fma(b[1], iy, -oy), dr.fma(b[3], iy, -oy)
        tnear = dr.maximum(dr.maximum(dr.minimum(tx0, tx1), dr.minimum(ty0, ty1)), 0.0)
        tfar = dr.minimum(dr.minimum(dr.maximum(tx0, tx1), dr.maximum(ty0, ty1)), t_best)
        hitbox = visit & (tnear <= tfar)
        cnt = dr.gather(g.UInt32, g.node_count, node, visit)
        leaf = hitbox & (cnt > 0)
        start = dr.gather(g.UInt32, g.node_start, node, leaf)
        esc = dr.gather(g.UInt32, g.node_escape, node, visit)
        j = dr.select(in_leaf, j + 1, dr.select(leaf, start, j))
        j_end = dr.select(leaf, start + cnt, j_end)
        node = dr.select(visit, dr.select(hitbox & ~leaf, node + 1, esc), node)
        go = (j < j_end) | (node < end)
        if dr.hint(any_hit, mode='scalar'):
            go &= idx == NO_HIT
    return t_best, idx, u_best


def intersect(g, o, d, t_max, exclude, active, any_hit=False):
    """``(t, index, u)`` of the closest segment hit closer than ``t_max`` (index ``NO_HIT`` if
    none), skipping segment ``exclude``. ``g`` is the uploaded geometry. ``any_hit``: stop at
    the first hit found (shadow rays; t and u are then not the closest)."""
    if g.bvh is None:
        return intersect_brute_force(g, o, d, t_max, exclude, active)
    return intersect_bvh(g, o, d, t_max, exclude, active, any_hit)
