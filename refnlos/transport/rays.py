"""Where rays start and stop: spawn offsets, the scene-box exit and the shadow-ray epsilons.

One home for the small lengths every kernel uses (the path tracer, the connect estimator, the
deterministic quadrature, the fluence pictures); the direction cells (:mod:`.direction_cells`)
and the occluder lists pad their geometry by these same values.

- A ray that leaves a surface starts ``SPAWN_OFFSET_M`` off it, on the side it leaves to, and at
  least ``SPAWN_END_MARGIN_M`` (along the segment) from the segment's end points, so it neither
  re-hits its own segment nor slips between two segments of a closed polygon.
- A shadow ray from y (spawned ``SPAWN_OFFSET_M`` off its surface) toward a point at distance r
  is tested up to r − 2 ``SPAWN_OFFSET_M`` − ``SHADOW_EPSILON_M``: it stops short of the target's
  surface.
- The scene box is absorbing; a ray is traced up to its box exit plus ``BOX_EXIT_SLACK_M``, so
  geometry lying on the box edge still counts.

The functions take the kernel context ``K`` (``K.dr``, ``K.Array2f``, ``K.Float``, ``K.g``).
"""
from __future__ import annotations

#: Spawned rays start this far off the surface (metres) ...
SPAWN_OFFSET_M = 1e-6
#: ... and at least this far from a segment end point (metres, along the segment).
SPAWN_END_MARGIN_M = 1e-5
#: Shadow rays stop this much (metres) before their (offset) target.
SHADOW_EPSILON_M = 1e-6
#: Rays are traced this far (metres) past the scene-box exit (geometry on the box edge counts).
BOX_EXIT_SLACK_M = 1e-5


def spawn_on_segment(K, seg, hit_u, ng, wo):
    """The start of the ray leaving segment ``seg`` at parameter ``hit_u`` in direction ``wo``:
    (spawn point, the clamped parameter u). ``ng``: the segment's geometric normal."""
    dr, g = K.dr, K.g
    q = dr.gather(g.Array4f, g.seg_pe, seg)
    e = K.Array2f(q[2], q[3])
    margin = SPAWN_END_MARGIN_M * dr.gather(K.Float, g.seg_inv_len, seg)
    uc = dr.clip(hit_u, dr.minimum(margin, 0.5), dr.maximum(1.0 - margin, 0.5))
    side_n = dr.select(dr.dot(wo, ng) >= 0, ng, -ng)
    return K.Array2f(q[0], q[1]) + uc * e + SPAWN_OFFSET_M * side_n, uc


def box_exit(K, box_min, box_max, o, d):
    """Distance (≥ 0) from ``o`` along ``d`` to the exit of the box [box_min, box_max]."""
    dr = K.dr
    tx = dr.select(d[0] > 0, box_max[0] - o[0], box_min[0] - o[0]) / d[0]
    ty = dr.select(d[1] > 0, box_max[1] - o[1], box_min[1] - o[1]) / d[1]
    tx = dr.select(d[0] == 0, dr.inf, tx)
    ty = dr.select(d[1] == 0, dr.inf, ty)
    return dr.maximum(dr.minimum(tx, ty), 0.0)


def shadow_origin(y, nf):
    """The origin of a shadow ray from surface point ``y`` on the side of normal ``nf``."""
    return y + SPAWN_OFFSET_M * nf


def shadow_length(r):
    """How far a shadow ray toward a point at distance ``r`` is tested."""
    return r - 2 * SPAWN_OFFSET_M - SHADOW_EPSILON_M
