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

Extruded (``extruded=True``, the z-invariant 3D line-source transient, REFERENCE §7): the two
legs x_l → y and y → x_s get independent elevations, so a node–SPAD pair's OPL is its in-plane
OPL plus r_ly (sec φ1 − 1) + r_ys (sec φ2 − 1). The kernel hands every connection (value,
in-plane OPL, r_ys) to the host, where :func:`extruded_delays` adds the two excess-delay laws
exactly (their CDF integrals in closed form) by FFT convolution on a fine delay grid.
"""
from __future__ import annotations

import math
import time

import numpy as np

from ..runtime.backend import aligned_array, drjit as _drjit
from ..materials import registry as _materials
from .intersect import NO_HIT, intersect
from .rays import shadow_length, shadow_origin
from . import tracer as _tr

dr = _drjit()


def third_bounce_quadrature(kernel, cell_m=None, extruded=False) -> np.ndarray:
    """H of bounce 3 by quadrature, shape (n_rows, n_spads, n_bins), for a compiled
    :class:`~refnlos.transport.tracer.Kernel` (same scene, mode and bins); ``extruded``: the
    z-invariant 3D line-source transient, each leg with its own elevation
    (:func:`extruded_delays`)."""
    c = kernel.c
    dt = 1.0 / float(c.inv_dt[0])
    h = float(cell_m) if cell_m else dt / 8.0
    n_rows, n_spads, n_bins, n_spots = kernel.n_rows, kernel.n_spads, kernel.n_bins, \
        kernel.n_spots
    check_quadrature_memory(_node_count(kernel.sd, h), n_spots)   # before any node is built
    nodes = _nodes(kernel.sd, h)
    H = np.zeros((n_rows, n_spads, n_bins))
    if nodes is None:
        return H
    # The connect estimator's deposits, without temporal terms, extrusion or tallies.
    K = kernel.context(connect=True, tally=False, extruded=False, tp=None,
                       wavelength_um=None, acc64=False)
    if not extruded:
        K.H = dr.zeros(kernel.T.Float, n_rows * n_spads * n_bins)
        # spots in chunks of at most QUADRATURE_LANES_MAX lanes (one launch when they fit)
        chunk = max(1, QUADRATURE_LANES_MAX // len(nodes[0]))
        for a in range(0, n_spots, chunk):
            _node_connections(K, nodes, np.arange(a, min(n_spots, a + chunk)), spread=True)
            dr.eval(K.H)
            if chunk < n_spots:     # several launches: Dr.Jit's allocation cache grew by ~40 B
                _flush_allocations()   # per lane and launch (3.4 GB after 10 launches)
        return K.H.numpy().astype(np.float64).reshape(n_rows, n_spads, n_bins)
    # Extruded: every connection (node, spot, SPAD) is a contribution whose two legs get
    # their delays on the host; spots in chunks of at most EXTRUDED_CHUNK_PAIRS pairs.
    confocal = kernel.mode == "confocal"
    per_lane = 1 if confocal else n_spads
    chunk = max(1, EXTRUDED_CHUNK_PAIRS // (len(nodes[0]) * per_lane))
    if kernel.mode == "exhaustive":            # and at most EXTRUDED_CHUNK_VALUES grid values
        chunk = min(chunk, max(1, EXTRUDED_CHUNK_VALUES // (n_spads * _grid_nodes(n_bins, dt))))
    for a in range(0, n_spots, chunk):
        spots = np.arange(a, min(n_spots, a + chunk))
        value, t_flat, r1, r2, spad, spot = _extruded_pairs(K, nodes, spots, per_lane)
        if kernel.mode == "exhaustive":       # rows a … : one per spot
            H[spots] += extruded_delays(
                value, t_flat, r1, r2, (spot - a) * n_spads + spad, len(spots) * n_spads,
                n_bins, dt, float(c.t_start[0]), workers=int(dr.thread_count())
            ).reshape(len(spots), n_spads, n_bins)
        else:
            H[0] += extruded_delays(value, t_flat, r1, r2, spad, n_spads, n_bins, dt,
                                    float(c.t_start[0]), workers=int(dr.thread_count()))
    return H


def _flush_allocations() -> None:
    """Return Dr.Jit's cached allocations (between launches of one quadrature)."""
    flush = getattr(dr, "flush_malloc_cache", None)
    if flush is not None:
        flush()


def _quadrature_segments(sd):
    """(order, p0, e, ok): the kernel's segment order and the mask of the segments that get
    quadrature nodes (non-delta materials, not the relay wall)."""
    order = sd.bvh.order if sd.bvh is not None else np.arange(sd.n_segments)
    p0, e, mat = sd.p0[order], sd.e[order], sd.mat[order]
    kinds = sd.kinds[mat]
    non_delta = [t.kind for t in _materials.types() if not t.is_delta]
    ok = np.isin(kinds, non_delta) & (order != sd.wall_id)
    return order, p0, e, ok


def _node_count(sd, h) -> int:
    """How many nodes :func:`_nodes` builds (without building them)."""
    _, _, e, ok = _quadrature_segments(sd)
    L = np.hypot(e[ok, 0], e[ok, 1])
    return int(np.maximum(1, np.ceil(L / h)).sum()) if L.size else 0


def check_quadrature_memory(n_nodes: int, n_spots: int, available=None) -> int:
    """Plan the bounce-3 quadrature's memory before its nodes are built (#35: its nodes were
    not in the render's plan): the host node arrays and the lanes of one launch
    (:data:`QUADRATURE_LANES_MAX` at most). Raises TransportError naming the sizes and the
    fix; returns the total."""
    from ..runtime.resources import check_memory
    from .scene_data import TransportError

    lanes = min(int(n_nodes) * int(n_spots), QUADRATURE_LANES_MAX)
    items = [(f"bounce-3 quadrature nodes ({n_nodes}, host)", NODE_HOST_BYTES * int(n_nodes)),
             (f"bounce-3 quadrature lanes ({lanes} per launch)", QUADRATURE_LANE_BYTES * lanes)]
    return check_memory(items, what="bounce-3 quadrature", available=available,
                        error=TransportError,
                        fix="Use a larger capture.delta_t_m (nodes are Δt/8 apart), fewer "
                            "segments, or estimator = \"connect\".")


def _nodes(sd, h):
    """The quadrature nodes of the non-delta hidden segments, cells of length ≤ h (in the
    kernel's segment order: BVH-reordered when there is a BVH): (y (n, 2), parameter on the
    segment (n,), segment (n,), cell length (n,), unit tangent (n, 2)), or None."""
    order, p0, e, ok = _quadrature_segments(sd)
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
    if not ys:
        return None
    return tuple(np.concatenate(a) for a in (ys, us, segs, dls, tans))


def _node_connections(K, nodes, spots, spread=False, sink=None):
    """Light the nodes from the laser spots ``spots`` and connect them to the SPADs:
    ``spread``: deposit into K.H (each node over its cell's OPL interval); ``sink``: hand each
    connection to ``sink`` (:func:`refnlos.transport.tracer._connect_all`). Lanes are
    node-major × spot; returns (node, spot, r_ly) of the lanes (r_ly: the laser leg)."""
    T, g, c = K.T, K.g, K.c
    Float, UInt32, Array2f = T.Float, T.UInt32, T.Array2f
    Y, U, S, DL, TG = nodes
    node = np.repeat(np.arange(len(Y)), len(spots))
    spot = np.tile(spots, len(Y))
    # lane inputs in aligned buffers: the same IR (kernel-cache hit) for every geometry
    F32 = lambda a: Float(aligned_array(a, np.float32))  # noqa: E731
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
    if spread:
        _tr._connect_all(K, v, y, tau, beta, l, active, tangent, dl)
    else:
        _tr._connect_all(K, v, y, tau, beta, l, active, sink=sink)
    return node, spot, r_ly


def _extruded_pairs(K, nodes, spots, per_lane):
    """The connections of the nodes lit from ``spots`` as host arrays (float64): value, in-plane
    OPL t_flat (m), laser leg r1 (m), connection leg r2 (m), SPAD, spot; only those with a
    value > 0. ``per_lane``: SPADs a lane connects to (1 when confocal)."""
    T = K.T
    n_lanes = len(nodes[0]) * len(spots)
    n_pairs = n_lanes * per_lane
    pair_value = dr.zeros(T.Float, n_pairs)   # flux × BSDF × geometry of the connection
    pair_t = dr.zeros(T.Float, n_pairs)       # its in-plane OPL (m)
    pair_r = dr.zeros(T.Float, n_pairs)       # length of the connection leg y → x_s (m)
    lane = dr.arange(T.UInt32, n_lanes)

    def sink(val, t_flat, r, s, ok):
        idx = lane if per_lane == 1 else lane * per_lane + s
        dr.scatter(pair_value, val, idx, ok)
        dr.scatter(pair_t, t_flat, idx, ok)
        dr.scatter(pair_r, r, idx, ok)

    _, spot, r_ly = _node_connections(K, nodes, spots, sink=sink)
    dr.eval(pair_value, pair_t, pair_r, r_ly)
    value = pair_value.numpy().astype(np.float64)
    keep = np.nonzero(value > 0)[0]
    lane_of = keep // per_lane
    spot_of = spot[lane_of]
    spad_of = spot_of if per_lane == 1 else keep % per_lane
    return (value[keep], pair_t.numpy().astype(np.float64)[keep],
            r_ly.numpy().astype(np.float64)[lane_of], pair_r.numpy().astype(np.float64)[keep],
            spad_of.astype(np.int64), spot_of.astype(np.int64))


def _fast_length(n: int) -> int:
    """The smallest 2^a 3^b 5^c ≥ n (a fast FFT length)."""
    best = 1 << max(0, int(n - 1).bit_length())
    p5 = 1
    while p5 < best:
        p35 = p5
        while p35 < best:
            m = p35
            while m < n:
                m *= 2
            best = min(best, m)
            p35 *= 3
        p5 *= 5
    return best


def _substeps(delta_t_m) -> int:
    """Grid steps per time bin: at least EXTRUDED_SUBSTEPS, steps ≤ EXTRUDED_MAX_STEP_M."""
    return max(EXTRUDED_SUBSTEPS, math.ceil(delta_t_m / EXTRUDED_MAX_STEP_M - 1e-9))


def _grid_nodes(n_bins, delta_t_m) -> int:
    """Nodes of the delay grid over the window (n_bins · substeps + 1)."""
    return int(n_bins) * _substeps(delta_t_m) + 1


def extruded_host_bytes(n_spads, n_bins, delta_t_m, exhaustive=False) -> int:
    """Host memory of the extruded quadrature at its largest (one chunk of contributions,
    ~200 B each, two float64 grids of the chunk's channels and a block of spectra), for the
    render's memory check."""
    n = _grid_nodes(n_bins, delta_t_m)
    spots = max(1, EXTRUDED_CHUNK_VALUES // (n_spads * n)) if exhaustive else 1
    return EXTRUDED_CHUNK_PAIRS * 200 + 16 * spots * n_spads * n + 16 * _BLOCK_VALUES


def _fft_functions(workers):
    """rfft, irfft over the last axis in single precision on ``workers`` threads (SciPy's
    pocketfft; its float32 transforms take ~1/4 of NumPy's float64 ones). The rounding,
    ~1e-7 of the largest value, is far below the quadrature's error."""
    from scipy import fft as sfft

    def rfft(a, n):
        return sfft.rfft(np.asarray(a, np.float32), n, axis=-1, workers=workers)

    def irfft(a, n):
        return sfft.irfft(a, n, axis=-1, workers=workers)
    return rfft, irfft


#: Most lanes (node × spot) of one quadrature launch: larger sets of spots are split (the
#: scenes of the tests and reports fit one launch).
QUADRATURE_LANES_MAX = 1 << 21
#: Planned bytes per quadrature lane (the studio measured 112–124 B on LLVM) and per node on
#: the host (seven float64 columns, twice while they are concatenated: 113 B measured).
QUADRATURE_LANE_BYTES = 160
NODE_HOST_BYTES = 128

#: Most connections (node, spot, SPAD) of one extruded chunk (host memory ~200 B each).
EXTRUDED_CHUNK_PAIRS = 1 << 20
#: Most grid values (channels × grid nodes, float64) of one extruded chunk.
EXTRUDED_CHUNK_VALUES = 1 << 24
#: Sub-steps per time bin of the extruded quadrature's delay grid (at least) …
EXTRUDED_SUBSTEPS = 4
#: … and its largest step (m): the grid blurs the onsets by ~0.7 step (Line, 2 cm bins:
#: 0.61 % L2 at 4 sub-steps of 5 mm, 0.21 % at 1.25 mm).
EXTRUDED_MAX_STEP_M = 1e-3
#: Spacing of the segment-length classes of the extruded quadrature, in ln r.
EXTRUDED_LOG_STEP = 0.2
#: Sizes of the last :func:`extruded_delays` call (diagnostics).
last_extruded: dict = {}
#: Largest block of grid values (class pairs × FFT length) :func:`extruded_delays` holds.
_BLOCK_VALUES = 1 << 22


def extruded_delays(value, t_flat_m, r1_m, r2_m, channel, n_channels, n_bins, delta_t_m,
                    t_start_m, substeps=None, log_step=None, workers=1) -> np.ndarray:
    """Binned H of point contributions whose two segments get extruded delays (REFERENCE §7).

    Contribution p adds ``value[p]`` at the OPL t_flat + r1 (sec φ1 − 1) + r2 (sec φ2 − 1), with
    φ1, φ2 independent, p(φ) = (2/π) cos² φ (:mod:`.extrusion`): the laser leg (length r1) and
    the connection (r2) of a bounce-3 path each get their own elevation.

    Method: the excess delays of a segment of length r have the scale family
    p_r(e) = p_1(e / r) / r. The lengths are put on classes r_g = exp(g · log_step), each
    contribution split bilinearly in (ln r1, ln r2) between its four neighbouring classes
    (the interpolation error is O(log_step²): 9/8 log_step² of the density in the far tail,
    log_step²/32 at the onset). Per channel and class pair the contributions are point masses
    on a grid of Δt / substeps (linear interpolation), convolved by FFT with the two classes'
    exact excess masses (:func:`~refnlos.transport.extrusion.excess_hat_masses`; their
    product cut to the window first, so nothing wraps around), summed and binned. Mass that
    arrives after the window is dropped, as the renders drop it. Measured on Flatland's Line
    and Bunny (3 mm bins): 0.07 % and 0.13 % L2 from a grid of 8 sub-steps and classes of
    0.05; against four extruded connect renders (4 · 10^6 paths each on the Line, 2 · 10^6
    on the Bunny) the bias estimate is 0.1 % on both.

    Parameters
    ----------
    value, t_flat_m, r1_m, r2_m : ndarray, shape (P,)
        Value, in-plane OPL (m) and the two segment lengths (m) of each contribution.
    channel : ndarray of int, shape (P,)
        Output row of each contribution (row · n_spads + SPAD).
    n_channels, n_bins : int
        Shape of the result.
    delta_t_m, t_start_m : float
        The capture's time bins.
    substeps : int, optional
        Grid steps per bin (default: at least EXTRUDED_SUBSTEPS, steps ≤ 1 mm).
    log_step : float, optional
        Spacing of the length classes in ln r (default EXTRUDED_LOG_STEP).
    workers : int
        Threads of the FFTs.

    Returns
    -------
    ndarray, shape (n_channels, n_bins), float64
    """
    from .extrusion import excess_hat_masses

    t_begin = time.perf_counter()
    last_extruded.clear()
    _rfft, _irfft = _fft_functions(workers)

    M = int(substeps or _substeps(delta_t_m))
    lstep = float(log_step or EXTRUDED_LOG_STEP)
    step = delta_t_m / M
    out = np.zeros((n_channels, n_bins))
    if len(value) == 0:
        return out
    n_fine = n_bins * M + 1                      # grid nodes t_start + j step, j = 0 … n_bins M
    u = (np.asarray(t_flat_m, np.float64) - t_start_m) / step
    inside = u < n_fine - 1
    if not inside.any():
        return out
    value, u, r1, r2, channel = (a[inside] for a in (np.asarray(value, np.float64), u,
                                                      np.asarray(r1_m, np.float64),
                                                      np.asarray(r2_m, np.float64),
                                                      np.asarray(channel, np.int64)))
    j0 = int(np.floor(u.min()))                  # first grid node with mass
    L = n_fine - j0                              # nodes j0 … n_fine − 1
    n_fft = _fast_length(2 * L)
    # contributions → (channel, class pair) point masses on the grid
    g1f, g2f = np.log(r1) / lstep, np.log(r2) / lstep
    g1, g2 = np.floor(g1f).astype(np.int64), np.floor(g2f).astype(np.int64)
    a1, a2 = g1f - g1, g2f - g2
    jf = np.floor(u).astype(np.int64)
    b = u - jf
    i = jf - j0
    g_lo = int(min(g1.min(), g2.min()))
    n_g = int(max(g1.max(), g2.max())) + 2 - g_lo
    # each contribution → its four class pairs (bilinear weights), at grid nodes i (1 − b) and
    # i + 1 (b); keys class pair-major, then channel
    keys = np.concatenate([((g1 + d1 - g_lo) * n_g + (g2 + d2 - g_lo)) * n_channels + channel
                           for d1 in (0, 1) for d2 in (0, 1)])
    w = np.concatenate([value * w1 * w2 for w1 in (1.0 - a1, a1) for w2 in (1.0 - a2, a2)])
    keep = np.nonzero(w > 0)[0]
    node = np.tile(i, 4)[keep]
    keys, w, frac = keys[keep], w[keep], np.tile(b, 4)[keep]
    combos, inverse = np.unique(keys, return_inverse=True)
    last_extruded.update(pairs=int(len(value)), class_pairs=int(len(combos)), fft_length=n_fft)
    combo_class, combo_channel = combos // n_channels, combos % n_channels
    # the class pairs' spectra: products of the two classes' excess-delay spectra
    classes = np.unique(combo_class)
    spectra = {}
    for g in np.unique(np.concatenate([classes // n_g, classes % n_g])):
        spectra[int(g)] = _rfft(excess_hat_masses(math.exp((g + g_lo) * lstep), step, L),
                                n_fft)
    # (the two-leg kernel cut to the window's L nodes: D * kernel then fits in n_fft ≥ 2 L)
    pair_spectra = _rfft(_irfft(np.stack([spectra[int(c // n_g)] * spectra[int(c % n_g)]
                                          for c in classes]), n_fft)[:, :L], n_fft)
    spectrum_of = dict(zip(classes.tolist(), range(len(classes))))
    # per block of (class pair, channel) rows: point masses → spectrum × the class pair's
    # spectrum, added to the channel's spectrum (rows of one class pair: distinct channels)
    F = np.zeros((n_channels, n_fft // 2 + 1), np.complex64)
    order = np.argsort(inverse, kind="stable")
    inverse, node, w, frac = inverse[order], node[order], w[order], frac[order]
    block = max(1, _BLOCK_VALUES // n_fft)
    edges = np.searchsorted(inverse, np.arange(0, len(combos) + block, block))
    for k, c0 in enumerate(range(0, len(combos), block)):
        c1 = min(len(combos), c0 + block)
        e0, e1 = edges[k], edges[k + 1]
        at = (inverse[e0:e1] - c0) * n_fft + node[e0:e1]
        wk, fk = w[e0:e1], frac[e0:e1]
        D = np.bincount(np.concatenate([at, at + 1]),
                        np.concatenate([wk * (1.0 - fk), wk * fk]),
                        minlength=(c1 - c0) * n_fft).astype(np.float32)
        S = _rfft(D.reshape(c1 - c0, n_fft), n_fft)
        cls = combo_class[c0:c1]
        runs = np.flatnonzero(np.diff(cls)) + 1
        for q0, q1 in zip(np.concatenate([[0], runs]), np.concatenate([runs, [c1 - c0]])):
            S[q0:q1] *= pair_spectra[spectrum_of[int(cls[q0])]]
            F[combo_channel[c0 + q0:c0 + q1]] += S[q0:q1]
    fine = _irfft(F, n_fft)[:, :L]
    # grid nodes → bins: node j lies in bin j // M, a node on a bin edge half in each
    full = np.zeros((n_channels, n_fine))
    lo = max(j0, 0)
    full[:, lo:] = fine[:, lo - j0:]
    inner = full[:, :-1].reshape(n_channels, n_bins, M).copy()
    edge = full[:, ::M]                                   # nodes on the bin edges
    inner[:, :, 0] *= 0.5
    out = inner.sum(-1)
    out[:, :-1] += 0.5 * edge[:, 1:-1]
    out[:, -1] += 0.5 * edge[:, -1]
    last_extruded["seconds"] = time.perf_counter() - t_begin
    return out
