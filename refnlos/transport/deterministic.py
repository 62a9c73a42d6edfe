"""The deterministic third bounce (``estimator="deterministic"``).

Bounce 3 (x1 → y → x_s) is an integral over the hidden curves. Instead of sampling it, the engine
evaluates it by quadrature: every non-delta hidden segment (diffuse, rough mirror) is cut into
cells of length h ≤ Δt/8 (midpoint nodes y, length dl), and for every laser spot x_l and SPAD x_s

    H3 += I_l(x_l → y) · cos θ_y,l / r_ly · V(x_l, y) · dl            (flux arriving at the cell)
          · f_y(x_l → y → x_s) · cos θ_y,s cos θ_s / r_ys · V(y, x_s)  (connection, as in "connect")
          · f_wall(y → x_s → x_s0)

with I_l(ω) = f_wall(laser → x_l → ω) cos θ_l the radiant intensity of the laser spot for unit
power (REFERENCE §2). Visibility is tested with shadow rays at the nodes (exact up to the cell
size at shadow boundaries). Each node's value is spread over the OPL interval its cell covers
(time Jacobian |d(r_ly + r_ys)/dl| · dl), so the binned shape has no aliasing. Bounces ≥ 4 come
from the Monte Carlo connect estimator, which skips its bounce-3 connections; bounce-3 paths
through a delta vertex (mirror, glass) keep their vicinity deposits.
"""
from __future__ import annotations

import math

import numpy as np

from ..runtime.backend import aligned_array, drjit as _drjit
from ..materials import registry as _materials
from .intersect import NO_HIT, intersect
from .rays import shadow_length, shadow_origin
from . import tracer as _tr

dr = _drjit()


def third_bounce_quadrature(kernel, cell_m=None) -> np.ndarray:
    """H of bounce 3 by quadrature, shape (n_rows, n_spads, n_bins), for a compiled
    :class:`~refnlos.transport.tracer.Kernel` (same scene, mode and bins)."""
    T, g, c, sd = kernel.T, kernel.g, kernel.c, kernel.sd
    Float, UInt32, Array2f = T.Float, T.UInt32, T.Array2f
    dt = 1.0 / float(c.inv_dt[0])
    h = float(cell_m) if cell_m else dt / 8.0
    # Nodes (in the kernel's segment order: BVH-reordered when there is a BVH).
    order = sd.bvh.order if sd.bvh is not None else np.arange(sd.n_segments)
    p0, e, mat = sd.p0[order], sd.e[order], sd.mat[order]
    kinds = sd.kinds[mat]
    non_delta = [t.kind for t in _materials.types() if not t.is_delta]
    ok = np.isin(kinds, non_delta) & (order != sd.wall_id)
    ys, us, segs, dls, tans = [], [], [], [], []
    for i in np.nonzero(ok)[0]:
        L = float(np.hypot(*e[i]))
        n = max(1, int(math.ceil(L / h)))
        u = (np.arange(n) + 0.5) / n
        ys.append(p0[i] + u[:, None] * e[i])
        us.append(u)
        segs.append(np.full(n, i))
        dls.append(np.full(n, L / n))
        tans.append(np.tile(e[i] / L, (n, 1)))
    n_rows, n_spads, n_bins = kernel.n_rows, kernel.n_spads, kernel.n_bins
    if not ys:
        return np.zeros((n_rows, n_spads, n_bins))
    Y, U, S, DL, TG = (np.concatenate(a) for a in (ys, us, segs, dls, tans))
    n_nodes, n_spots = len(Y), kernel.n_spots
    # Lanes: node-major × laser spot.
    node = np.repeat(np.arange(n_nodes), n_spots)
    spot = np.tile(np.arange(n_spots), n_nodes)
    # lane inputs in aligned buffers: the same IR (kernel-cache hit) for every geometry
    F32 = lambda a: Float(aligned_array(a, np.float32))  # noqa: E731
    # The connect estimator's deposits, without temporal terms, extrusion or tallies.
    K = kernel.context(connect=True, tally=False, extruded=False, tp=None,
                       wavelength_um=None, acc64=False)
    K.H = dr.zeros(Float, n_rows * n_spads * n_bins)
    y = Array2f(F32(Y[node, 0]), F32(Y[node, 1]))
    seg = UInt32(aligned_array(S[node], np.uint32))
    hit_u = F32(U[node])                      # (the shadow intervals' parameter)
    dl = F32(DL[node])
    tangent = Array2f(F32(TG[node, 0]), F32(TG[node, 1]))
    l = UInt32(aligned_array(spot, np.uint32))
    x_l = dr.gather(Array2f, g.spots, l)
    to_dev = x_l - c.laser_origin
    d_laser = to_dev / dr.norm(to_dev)
    v = y - x_l
    r_ly = dr.norm(v)
    d = v / r_ly
    ng = dr.gather(Array2f, g.seg_ng, seg)
    nf = dr.select(dr.dot(d, ng) < 0, ng, -ng)
    cos_yl = -dr.dot(d, nf)
    intensity = _tr._wall_eval(K, -d_laser, d) * dr.dot(d, c.wall_n)
    active = (cos_yl > 0) & (dr.dot(d, c.wall_n) > 0) & (intensity > 0)
    # Closed opaque shapes are lit from outside only (their shadow rays are back-face culled).
    culled = dr.gather(g.Array2f, g.seg_aux, seg)[1] != 0
    active &= ~culled | (dr.dot(d, ng) < 0)
    _, hit, _ = intersect(g, shadow_origin(y, nf), -d, shadow_length(r_ly), seg, active, True,
                         to_wall=True)
    active &= hit == NO_HIT
    beta = intensity * cos_yl / r_ly * dl
    v = _tr.gather_vertex(K, d, seg, hit_u, Float(1.0))
    tau = c.fal * dr.norm(to_dev) + r_ly
    _tr._connect_all(K, v, y, tau, beta, l, active, tangent, dl)
    dr.eval(K.H)
    return K.H.numpy().astype(np.float64).reshape(n_rows, n_spads, n_bins)
