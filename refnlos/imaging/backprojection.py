"""Backprojection camera models of Flatland (REFERENCE §5) as Dr.Jit kernels (CPU and GPU).

Every capture mode reduces to a list of *rows* r, one per measured histogram H[r, ·]: a SPAD point
s_r, a laser spot l_r and a constant device delay κ_r. A voxel x_v reads row r at the OPL

    t_r(x_v) = |s_r − x_v| + c·|l_r − x_v| + κ_r + t_g,

with c = 1 for the confocal camera and 0 for the time-gated / steady-state cameras, and

    single:     l_r = x_l (the one spot),  κ_r = F·(|s_r − x_s0| + δ|x_l − x_l0|)
    confocal:   l_r = s_r,                 κ_r = F·(|s_r − x_s0| + δ|s_r − x_l0|)
                (so the distance term is (1 + c)|s_r − x_v|, REFERENCE §5)
    exhaustive: r = (l, s) for every laser spot and SPAD, l_r = x_l, κ_r = F·(|s − x_s0| + δ|x_l − x_l0|)

where F = ``first_and_last`` (device distances recorded or not) and δ = 1 for a laser device.
The image is I(x_v) = |Σ_r H_f(r, t_r(x_v))| for the confocal and time-gated cameras and
Σ_g |Σ_r H_f(r, t_r(x_v; t_g = gΔt))| over the gates g = 0 … N_t − 1 for the steady-state camera.

Sampling H at an OPL t: ``linear`` interpolates between bin centres t_start + (n + ½)Δt (what
Flatland's linearly filtered texture does), ``nearest`` takes the bin that contains t. Outside the
recorded window H is 0.

Performance design (the voxels are the parallel dimension):

- **Separable delays.** The OPL splits into a laser term and a SPAD term,
  t = a_l(x_v) + b_s(x_v) with a_l = c·|l − x_v| + κ_l and b_s = w_s·|s − x_v| + κ_s
  (κ_l = F·δ|l − x_l0|, κ_s = F·|s − x_s0|; w_s = 1, or 1 + c for a confocal capture whose laser
  term is then 0). a_l is evaluated once per laser spot, voxel and launch, so a (laser, SPAD)
  row of an exhaustive capture costs one distance, as a row of a single or confocal capture
  does. Captures without that structure (hand-made :class:`Rows`) run every row as its own
  laser spot and SPAD (two distances per row).
- **Unrolled row runs, geometry as kernel parameters** (confocal and time-gated cameras). A
  launch covers a run of up to :data:`BLOCK` rows of one laser spot, unrolled in Python; each
  row's SPAD (x, y, κ) and H row offset are opaque scalars of the launch, so the kernel has no
  loop, no per-row geometry gather, and compiles once per run length (32, then a tail of 16,
  8, 4, 2, 1) whatever the coordinates or sizes. Runs add to the previous sums in row order
  (the same additions as one loop over all rows: the same image bit for bit). Each lane runs
  a launch's rows before the next lanes start, so runs also keep the rows a launch touches in
  the core's caches: a (laser, SPAD) row of an exhaustive capture costs what a row of a
  single-spot capture costs. The steady-state camera keeps one symbolic-loop launch over all
  rows (its magnitude is taken per gate inside the kernel) with the geometry gathered.
- **Packed gathers.** H is uploaded with each bin next to its successor: for linear
  interpolation of a complex H, element j of row r holds (Re, Im) of bins j − 1 and j, so one
  4-float packet gather (Dr.Jit's ``PacketOps``) replaces four scalar gathers, and the zero
  bins outside the window are part of the table. A zero *sentinel* element per row takes the
  samples outside the window, so the gather needs no mask (a masked packet gather cost ~20 %).
- **Voxel tiles.** Consecutive lanes cover 8 × 8 voxel tiles (:data:`TILE`), so successive SIMD
  packets read nearly the same bins of a row from the L1 cache; the grid is padded to whole
  tiles. One download kernel gathers the lanes back into image order (index cached per grid
  shape), computes |z| and arg z and writes them, with the field, into one float32 buffer
  that NumPy views without a copy.
- **Kernel cache.** Every size and coordinate is an opaque scalar, so the compiled kernels are
  reused for any grid, capture size, gate time or laser/SPAD layout; only (camera kind,
  complex/real, interpolation, steady-state, run length) select a different kernel.

Cost: n_vox × n_rows × (one square root, one H packet) per image. The
steady-state camera loops over gates inside the kernel, restricted per voxel to the gates g for
which some row can hit a non-zero bin, so it costs up to N_t times a time-gated image
(document-level warning: ~10¹¹ gathers for a 910 × 512 image of 64 SPADs × 3333 bins; use a
coarser grid or ``steady_gate_stride`` > 1, which evaluates every k-th gate).
A video (several gate times) runs n_gates × n_vox lanes per launch.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from refnlos.options import Camera, Interpolation
from refnlos.runtime import backend as _backend

CAMERAS = Camera.values()
INTERPOLATIONS = Interpolation.values()


@dataclass
class RowGrid:
    """The separable structure of a capture's rows: row r = l·n_spads + s reads
    t = c·|l − x_v| + laser_kappa[l] + spad_factor·|s − x_v| + spad_kappa[s] (+ t_g), where
    spad_factor is 1, or 1 + c when ``confocal`` (the laser spot is the SPAD and the laser term
    is 0). All float64 NumPy arrays (metres)."""

    lasers: np.ndarray       # (n_lasers, 2)
    laser_kappa: np.ndarray  # (n_lasers,)
    spads: np.ndarray        # (n_spads, 2)
    spad_kappa: np.ndarray   # (n_spads,)
    confocal: bool = False


@dataclass
class Rows:
    """Per-row geometry of a capture (see the module docstring). All float64 NumPy arrays;
    ``grid`` (set by :func:`capture_rows`) gives the separable form the kernel uses."""

    spad: np.ndarray    # (n_rows, 2) s_r
    laser: np.ndarray   # (n_rows, 2) l_r
    kappa: np.ndarray   # (n_rows,)   κ_r, device delays (metres)
    H: np.ndarray       # (n_rows, n_bins) the histograms (real or complex)
    grid: Optional[RowGrid] = None


def capture_rows(capture, H=None, laser_delta: Optional[float] = None) -> Rows:
    """Flatten a :class:`refnlos.capture.Capture` into rows. ``H`` (same shape as ``capture.H``,
    possibly complex after filtering) replaces ``capture.H`` when given."""
    H = capture.H if H is None else H
    F = 1.0 if capture.first_and_last else 0.0
    laser_delta = capture.laser_delta if laser_delta is None else float(laser_delta)
    x_s0, x_l0 = capture.sensor_origin, capture.laser_origin
    s = np.asarray(capture.spad_points, dtype=np.float64)
    d_s = np.linalg.norm(s - x_s0, axis=1)
    if capture.mode == "single":
        lp = np.repeat(capture.laser_points[:1], len(s), axis=0)
        k_l = F * laser_delta * np.linalg.norm(lp[:1] - x_l0, axis=1)
        kappa = F * d_s + k_l[0]
        grid = RowGrid(np.asarray(lp[:1], np.float64), k_l, s, F * d_s)
        return Rows(s, lp, kappa, np.asarray(H).reshape(len(s), -1), grid)
    if capture.mode == "confocal":
        kappa = F * (d_s + laser_delta * np.linalg.norm(s - x_l0, axis=1))
        grid = RowGrid(np.zeros((1, 2)), np.zeros(1), s, kappa, confocal=True)
        return Rows(s, s.copy(), kappa, np.asarray(H).reshape(len(s), -1), grid)
    if capture.mode == "exhaustive":
        L = np.asarray(capture.laser_points, dtype=np.float64)
        nl, ns = len(L), len(s)
        sp = np.tile(s, (nl, 1))
        lp = np.repeat(L, ns, axis=0)
        k_l = F * laser_delta * np.linalg.norm(L - x_l0, axis=1)
        kappa = np.tile(F * d_s, nl) + np.repeat(k_l, ns)
        grid = RowGrid(L, k_l, s, F * d_s)
        return Rows(sp, lp, kappa, np.asarray(H).reshape(nl * ns, -1), grid)
    raise ValueError(f"capture.mode: {capture.mode!r} is not supported")


_KERNELS = {}

# The kernel bodies are module-level functions (``@dr.syntax`` re-parses a function and loses its
# closure); Dr.Jit is imported lazily, so they receive the backend namespace ``T`` and the static
# flags as arguments and are wrapped with ``dr.syntax`` in :func:`_make_kernel`.


def _sample(T, Hp, row, u, n_bins, linear, complex_):
    """(re, im) of row ``row`` at the fractional bin coordinate ``u`` (0 outside the window),
    from the packed table ``Hp`` (see :func:`pack_H`)."""
    dr, Float, UInt32, Int32 = T.dr, T.Float, T.UInt32, T.Int32
    if linear:
        uf = dr.floor(u)
        w1 = u - uf
        j = Int32(uf) + 1                     # element j holds bins j − 1 and j
        ok = (j >= 0) & (j <= Int32(n_bins))
        i = row * (n_bins + 1) + UInt32(dr.select(ok, j, 0))
        if complex_:
            p = dr.gather(T.Array4f, Hp, i, ok)
            r0, i0, r1, i1 = p[0], p[1], p[2], p[3]
            return dr.fma(w1, r1 - r0, r0), dr.fma(w1, i1 - i0, i0)
        p = dr.gather(T.Array2f, Hp, i, ok)
        h0, h1 = p[0], p[1]
        return dr.fma(w1, h1 - h0, h0), Float(0)
    n0 = Int32(dr.floor(u))
    ok = (n0 >= 0) & (n0 < Int32(n_bins))
    i = row * n_bins + UInt32(dr.select(ok, n0, 0))
    if complex_:
        p = dr.gather(T.Array2f, Hp, i, ok)
        return p[0], p[1]
    return dr.gather(Float, Hp, i, ok), Float(0)


#: Voxel tiles: consecutive lanes run over TILE × TILE voxel tiles (TILE along x per SIMD
#: packet, then the next voxel row of the tile), so that successive packets read nearly the same
#: bins of each row and find them in the L1 cache (with row-major lanes every gather of a
#: 910-voxel-wide row touched a new cache line). The grid is padded to whole tiles.
TILE = 8


def _voxel(T, idx, nvox, ntx, x0, dx, y0, dy):
    """(frame, x_v, y_v) of lane ``idx``: lanes run over frames × tile rows × tile columns ×
    TILE rows of TILE voxels (``nvox`` lanes per frame, ``ntx`` tiles along x)."""
    Float = T.Float
    frame = idx // nvox
    p = idx - frame * nvox
    tile = p // (TILE * TILE)
    q = p - tile * (TILE * TILE)
    ty = tile // ntx
    tx = tile - ty * ntx
    jy = q // TILE
    jx = q - jy * TILE
    ix = tx * TILE + jx
    iy = ty * TILE + jy
    return frame, x0 + (Float(ix) + 0.5) * dx, y0 + (Float(iy) + 0.5) * dy


def _term(T, geo, k, vx, vy, w):
    """w·|p_k − x_v| + κ_k for the packed geometry table ``geo`` (x, y, κ, 0 per entry)."""
    dr = T.dr
    g = dr.gather(T.Array4f, geo, k)
    px = g[0] - vx
    py = g[1] - vy
    return dr.fma(w, dr.sqrt(dr.fma(px, px, py * py)), g[2])


def _spads(T, Hp, sgeo, a, row, sk, vx, vy, s_w, inv_dt, u_off, n_bins, linear, complex_,
           unroll, acc_re, acc_im):
    """``unroll`` consecutive SPADs of one laser spot (a Python loop: unrolled when traced)."""
    for k in range(unroll):
        u = (a + _term(T, sgeo, sk + k, vx, vy, s_w)) * inv_dt - u_off
        re, im = _sample(T, Hp, row + k, u, n_bins, linear, complex_)
        acc_re = acc_re + re
        acc_im = acc_im + im
    return acc_re, acc_im


def _sample_flat(T, Hp, base, u, n_bins, sentinel, linear, complex_):
    """(re, im) at the fractional bin coordinate ``u`` of the row whose packed elements start at
    ``base``, from a table with a zero *sentinel* element per row (:func:`pack_H` with
    ``sentinel=True``; ``sentinel`` = its index in the row, n_bins + 1 resp. n_bins): the
    element index is clamped to it with one unsigned minimum (a negative index wraps above
    it), so samples outside the window read 0 (as a masked gather would) without a mask.
    ``n_bins`` is unused (the sentinel encodes it). ``im`` is None for a real H."""
    dr, UInt32, Int32 = T.dr, T.UInt32, T.Int32
    if linear:
        uf = dr.floor(u)
        w1 = u - uf
        # element j = ⌊u⌋ + 1 holds bins j − 1 and j; valid for 0 ≤ j ≤ n_bins
        i = base + dr.minimum(UInt32(Int32(uf) + 1), sentinel)
        if complex_:
            p = dr.gather(T.Array4f, Hp, i)
            r0, i0, r1, i1 = p[0], p[1], p[2], p[3]
            return dr.fma(w1, r1 - r0, r0), dr.fma(w1, i1 - i0, i0)
        p = dr.gather(T.Array2f, Hp, i)
        h0, h1 = p[0], p[1]
        return dr.fma(w1, h1 - h0, h0), None
    i = base + dr.minimum(UInt32(Int32(dr.floor(u))), sentinel)   # valid 0 ≤ n < n_bins
    if complex_:
        p = dr.gather(T.Array2f, Hp, i)
        return p[0], p[1]
    return dr.gather(T.Float, Hp, i), None


def _gated(T, linear, complex_, Hp, gates, acc_re, acc_im, lasers, slots, n_bins, sentinel,
           ntx, nvox, n_lanes, x0, dx, y0, dy, l_w, s_w, inv_dt, u_off):
    """Confocal / time-gated camera, one launch over a block of rows unrolled in Python:
    (acc_re, acc_im) + Σ_k H_f(row_k, a_{l(k)} + b_k + t_g), one lane per (gate, voxel).

    ``lasers``: (x, y, κ) opaque scalars per laser spot of the block, ``slots``: per row
    (index of its laser in ``lasers``, SPAD x, y, κ, packed start of its H row) with the
    geometry as opaque scalars too, so the compiled kernel depends only on the block's length
    and laser pattern (not on coordinates or sizes). The laser term a_l = l_w·|l − x_v| + κ_l
    is evaluated once per laser of the block, b_k = s_w·|s_k − x_v| + κ_k per row; the sums
    are in row order (the same additions as one loop over all rows)."""
    dr, Float, UInt32 = T.dr, T.Float, T.UInt32
    idx = dr.arange(UInt32, n_lanes)
    frame, vx, vy = _voxel(T, idx, nvox, ntx, x0, dx, y0, dy)
    tg = dr.gather(Float, gates, frame)
    a = []
    for lx, ly, lk in lasers:
        px = lx - vx
        py = ly - vy
        a.append(dr.fma(l_w, dr.sqrt(dr.fma(px, px, py * py)), lk) + tg)
    for li, sx, sy, sk, base in slots:
        px = sx - vx
        py = sy - vy
        u = (a[li] + dr.fma(s_w, dr.sqrt(dr.fma(px, px, py * py)), sk)) * inv_dt - u_off
        re, im = _sample_flat(T, Hp, base, u, n_bins, sentinel, linear, complex_)
        acc_re = acc_re + re
        if im is not None:
            acc_im = acc_im + im
    return acc_re, acc_im


def _steady(T, linear, complex_, unroll, Hp, lgeo, sgeo, gates, acc0_re, acc0_im, l0, n_lasers,
            s0, s1, n_spads, s_stride, n_bins, ntx, nvox, n_lanes, x0, dx, y0, dy, cam_c, s_w,
            inv_dt, u_off, g_lo_u, g_hi_u, stride):
    """Steady-state camera: Σ_g |Σ_r H_f(r, t_r(x_v) + gΔt)|, the gate loop restricted per voxel
    to the g for which some row reads inside the recorded signal u ∈ [g_lo_u, g_hi_u]. Always
    all rows in one launch (the magnitude is taken per gate): ``acc0_*``, ``l0``, ``s0``, ``s1``
    are not used."""
    dr, Float, UInt32, Int32 = T.dr, T.Float, T.UInt32, T.Int32
    idx = dr.arange(UInt32, n_lanes)
    frame, vx, vy = _voxel(T, idx, nvox, ntx, x0, dx, y0, dy)
    dmin = Float(1e30)
    dmax = Float(-1e30)
    l = UInt32(0)
    while l < n_lasers:
        a = _term(T, lgeo, l, vx, vy, cam_c)
        sk = l * s_stride
        s = UInt32(0)
        while s < n_spads:
            ud = (a + _term(T, sgeo, sk, vx, vy, s_w)) * inv_dt - u_off
            dmin = dr.minimum(dmin, ud)
            dmax = dr.maximum(dmax, ud)
            sk += 1
            s += 1
        l += 1
    g = Int32(dr.maximum(dr.floor(g_lo_u - dmax), 0.0))
    g_end = Int32(dr.minimum(dr.ceil(g_hi_u - dmin) + 1.0, Float(n_bins)))
    total = Float(0)
    while g < g_end:
        acc_re = Float(0)
        acc_im = Float(0)
        gf = Float(g)
        l = UInt32(0)
        while l < n_lasers:
            a = _term(T, lgeo, l, vx, vy, cam_c)
            row = l * n_spads
            sk = l * s_stride
            s = UInt32(0)
            while s < n_spads:
                acc_re, acc_im = _spads(T, Hp, sgeo, a, row, sk, vx, vy, s_w, inv_dt,
                                        u_off - gf, n_bins, linear, complex_, unroll, acc_re, acc_im)
                row += unroll
                sk += unroll
                s += unroll
            l += 1
        total += dr.sqrt(acc_re * acc_re + acc_im * acc_im)
        g += stride
    return total * Float(stride), Float(0)


#: SPADs per iteration of the steady-state kernel's inner loop (the SPAD count is padded to a
#: multiple with zero rows, which add exactly 0).
UNROLL = 4
#: Rows per launch of the confocal / time-gated kernel, unrolled in Python with every row's
#: geometry an opaque scalar of the launch: no per-row geometry gather, no loop, and an
#: unmasked H gather (the zero sentinel of :func:`pack_H`). A laser spot's rows run as blocks
#: of BLOCK rows and a binary tail (16, 8, 4, 2, 1), so at most six kernel lengths per camera
#: kind are compiled, whatever the SPAD count. Each lane runs a launch's rows before the next
#: lanes start, so blocks also keep the rows a launch touches in the core's caches (an
#: exhaustive capture costs per row what a small one does). Measured on the 2-core EPYC
#: (910 × 512, 64 SPADs, interleaved, machine shared): the symbolic-loop kernel with gathered
#: geometry and masked gathers 1.9× the time of 32-row unrolled launches.
BLOCK = 32


def _make_kernel(T, steady: bool):
    """The kernel body: ``dr.syntax``-wrapped for the steady-state camera (built once per
    backend), plain Python (unrolled rows) for the others."""
    if not steady:
        return _gated
    key = (T.name, steady)
    if key not in _KERNELS:
        from ..runtime.backend import syntax

        _KERNELS[key] = syntax(_steady)
    return _KERNELS[key]


def _aligned_empty(n: int, alignment: int = 64) -> np.ndarray:
    """An uninitialised float32 array of ``n`` entries whose buffer starts on an
    ``alignment``-byte boundary."""
    buf = np.empty(n + alignment // 4, np.float32)
    off = (-buf.ctypes.data % alignment) // 4
    return buf[off:off + n]


def pack_H(H: np.ndarray, linear: bool, n_lasers: int = 1, n_pad: int = 0,
           sentinel: bool = False) -> np.ndarray:
    """The float32 table the kernel gathers from, flattened, in a 64-byte-aligned buffer
    (see :func:`aligned_f32`).

    Linear interpolation: element j = 0 … n_bins of row r holds bins j − 1 and j (zero outside
    the window): (Re, Im, Re, Im) for a complex H, (H, H) for a real one. Nearest: (Re, Im) per
    bin, or the bin itself for a real H. Shape before flattening: (n_rows, n_bins + 1, 4 or 2)
    resp. (n_rows, n_bins, 2 or 1). ``n_pad`` zero rows are appended after each of the
    ``n_lasers`` groups of rows (the kernel's SPAD padding). ``sentinel``: one more element of
    zeros at the end of every row (index n_bins + 1 resp. n_bins), which out-of-window samples
    of the unmasked gather read.
    """
    H = np.asarray(H)
    complex_ = np.iscomplexobj(H)
    n_rows, n_bins = H.shape
    n_s = n_rows // n_lasers
    n_el = n_bins + (1 if linear else 0)            # elements per row before the sentinel
    k = (4 if complex_ else 2) if linear else (2 if complex_ else 1)
    n_tot = n_el + (1 if sentinel else 0)
    flat = _aligned_empty(n_lasers * (n_s + n_pad) * n_tot * k)
    out = flat.reshape(n_lasers, n_s + n_pad, n_tot, k)
    out[:, n_s:] = 0.0
    out[:, :, n_el:] = 0.0                          # the sentinel
    Hg = H.reshape(n_lasers, n_s, n_bins)
    o = out[:, :n_s, :n_el]                         # a view: writes land in ``flat``
    if not linear:
        if complex_:
            o[..., 0] = Hg.real
            o[..., 1] = Hg.imag
        else:
            o[..., 0] = Hg
        return flat
    if complex_:
        o[:, :, 0, 0:2] = 0.0
        o[:, :, 1:, 0] = Hg.real
        o[:, :, 1:, 1] = Hg.imag
        o[:, :, :-1, 2] = Hg.real
        o[:, :, :-1, 3] = Hg.imag
        o[:, :, -1, 2:4] = 0.0
    else:
        o[:, :, 0, 0] = 0.0
        o[:, :, 1:, 0] = Hg
        o[:, :, :-1, 1] = Hg
        o[:, :, -1, 1] = 0.0
    return flat


def aligned_f32(a: np.ndarray, alignment: int = 64) -> np.ndarray:
    """A C-contiguous float32 copy of ``a`` (flattened) whose buffer starts on an
    ``alignment``-byte boundary. Dr.Jit's LLVM backend wraps a NumPy buffer without copying
    and marks it *unaligned* unless it is; a packet gather from an unaligned source silently
    falls back to one scalar gather per component (which is why the kernel IR of the same code
    could differ between calls: it depended on where NumPy's allocator put the array)."""
    return _backend.aligned_array(a, np.float32, alignment)


def _geometry(rows: Rows, unroll: int):
    """(laser table, SPAD table, n_lasers, n_spads, SPAD index stride, confocal, unroll) of the
    rows, the SPAD count padded to a multiple of ``unroll`` (1 for rows without a grid)."""
    g = rows.grid
    if g is None:   # no separable structure: every row is a "laser" with one SPAD of its own
        lasers, lk = np.asarray(rows.laser, float), np.asarray(rows.kappa, float)
        spads, sk = np.asarray(rows.spad, float), np.zeros(len(rows.kappa))
        n_l, n_s, stride, confocal, unroll = len(lk), 1, 1, False, 1
    else:
        lasers, lk, spads, sk = g.lasers, g.laser_kappa, g.spads, g.spad_kappa
        n_l, n_s, stride, confocal = len(lk), len(sk), 0, bool(g.confocal)

    def table(p, k, n):
        t = np.zeros((n, 4), np.float32)
        t[:len(k), 0:2] = p
        t[:len(k), 2] = k
        t[len(k):] = t[len(k) - 1]      # padding: a copy of the last entry (finite delays)
        return t.ravel()
    n_pad = -(-n_s // unroll) * unroll if stride == 0 else n_s
    return (table(lasers, lk, n_l), table(spads, sk, len(sk) + n_pad - n_s), n_l, n_s, n_pad,
            stride, confocal, unroll)


def _runs(n: int, block: int):
    """(start, length) runs covering range(n) in order: runs of ``block``, then a tail of
    decreasing powers of two (so few distinct lengths occur)."""
    out, s, b = [], 0, 1 << max(int(block), 1).bit_length()
    while n - s >= block:
        out.append((s, block))
        s += block
    while s < n:
        while b > n - s:
            b //= 2
        out.append((s, b))
        s += b
    return out


def _launches(rows: Rows, row_elems: int, block: int):
    """(lasers, slots) of every launch of the confocal / time-gated kernel, in row order
    (see :func:`_gated`): per laser spot of the separable grid, runs of its SPADs; for rows
    without a grid (every row its own laser spot and SPAD), runs of rows. Coordinates and
    delays rounded to float32 (what the kernel computes with); ``row_elems`` packed elements
    per H row."""
    def f32(a):
        return np.asarray(a, np.float64).astype(np.float32).tolist()

    g = rows.grid
    out = []
    if g is None:
        lp, sp = np.asarray(rows.laser, np.float64), np.asarray(rows.spad, np.float64)
        lx, ly, lk = f32(lp[:, 0]), f32(lp[:, 1]), f32(rows.kappa)
        sx, sy = f32(sp[:, 0]), f32(sp[:, 1])
        for r0, n in _runs(len(lk), block):
            out.append(([(lx[r], ly[r], lk[r]) for r in range(r0, r0 + n)],
                        [(k, sx[r], sy[r], 0.0, r * row_elems)
                         for k, r in enumerate(range(r0, r0 + n))]))
        return out
    lp, sp = np.asarray(g.lasers, np.float64), np.asarray(g.spads, np.float64)
    lx, ly, lk = f32(lp[:, 0]), f32(lp[:, 1]), f32(g.laser_kappa)
    sx, sy, sk = f32(sp[:, 0]), f32(sp[:, 1]), f32(g.spad_kappa)
    n_s = len(sk)
    for l in range(len(lk)):
        for s0, n in _runs(n_s, block):
            out.append(([(lx[l], ly[l], lk[l])],
                        [(0, sx[s], sy[s], sk[s], (l * n_s + s) * row_elems)
                         for s in range(s0, s0 + n)]))
    return out


_UNTILE = {}


def _untile_index(T, n_frames: int, nx: int, ny: int):
    """UInt32 lane of every output voxel (frame, iy, ix) in image order (lanes run over frames ×
    tile rows × tile columns × TILE × TILE, see :func:`_voxel`). One frame's index is built
    once per grid shape (a few entries kept); a video's is that index offset per frame."""
    key = (T.name, nx, ny)
    if key not in _UNTILE:
        ntx = -(-nx // TILE)
        iy, ix = np.divmod(np.arange(ny * nx), nx)
        lane = (((iy // TILE) * ntx + ix // TILE) * (TILE * TILE)
                + (iy % TILE) * TILE + ix % TILE).astype(np.uint32)
        if len(_UNTILE) >= 8:
            _UNTILE.clear()
        _UNTILE[key] = (lane, T.UInt32(lane))
    lane, lane_dr = _UNTILE[key]
    if n_frames == 1:
        return lane_dr
    nvox = -(-nx // TILE) * -(-ny // TILE) * TILE * TILE
    frames = np.arange(n_frames, dtype=np.uint32)[:, None] * np.uint32(nvox)
    return T.UInt32((frames + lane[None, :]).ravel())


def _download(T, re, im, n_frames: int, nx: int, ny: int, field: bool, phase: bool):
    """One kernel: the lanes in image order, |z| (and arg z) of z = re + i·im on the backend's
    threads, written into one float32 buffer; returns NumPy views of it: (field complex64 or
    None, magnitude float32, phase float32 or None), each (n_frames, ny, nx). Without
    ``field``, ``re`` itself is the magnitude (steady-state camera)."""
    dr, U = T.dr, T.UInt32
    n = n_frames * ny * nx
    lane = _untile_index(T, n_frames, nx, ny)
    p = dr.arange(U, n)
    vr = dr.gather(T.Float, re, lane)
    if not field:
        buf = vr
    else:
        vi = dr.gather(T.Float, im, lane)
        buf = dr.empty(T.Float, (4 if phase else 3) * n)
        n2 = dr.opaque(U, 2 * n)            # opaque: one compiled kernel for every grid size
        dr.scatter(buf, vr, 2 * p)
        dr.scatter(buf, vi, 2 * p + 1)
        dr.scatter(buf, dr.sqrt(dr.fma(vr, vr, vi * vi)), p + n2)
        if phase:
            dr.scatter(buf, dr.atan2(vi, vr), p + n2 + dr.opaque(U, n))
    dr.eval(buf)
    a = buf.numpy()
    shape = (n_frames, ny, nx)
    if not field:
        return None, a.reshape(shape), None
    return (a[:2 * n].view(np.complex64).reshape(shape), a[2 * n:3 * n].reshape(shape),
            a[3 * n:].reshape(shape) if phase else None)


def backproject(rows: Rows, x_m: np.ndarray, y_m: np.ndarray, *, delta_t_m: float,
                t_start_m: float = 0.0, camera: str = "confocal",
                gate_times_m: Sequence[float] = (0.0,), interpolation: str = "linear",
                steady_gate_stride: int = 1, backend: Optional[str] = None,
                return_phase: bool = False):
    """Backproject the rows onto the voxel grid ``(x_m, y_m)`` (uniform centres).

    Parameters
    ----------
    rows : :class:`Rows` (``rows.H`` real or complex, (n_rows, n_bins)).
    x_m, y_m : voxel centres (uniformly spaced, metres).
    delta_t_m, t_start_m : bin width and start of bin 0 (OPL metres).
    camera : ``confocal``, ``time-gated`` or ``steady-state``.
    gate_times_m : gate times t_g (metres); several give a video (one frame each; not for the
        steady-state camera, which sums all gates gΔt itself).
    interpolation : ``linear`` or ``nearest``.
    steady_gate_stride : steady-state camera only: evaluate every k-th gate and weight it by k
        (1 = Flatland's sum over all N_t gates; larger values trade accuracy for k× speed).
    backend : ``llvm`` / ``cuda`` / None (``$REFNLOS_BACKEND`` or llvm).
    return_phase : also return the phase arg(field) (float32 radians; None for steady-state).

    Returns
    -------
    (field, magnitude): ``field`` complex64 (n_frames, ny, nx) for the confocal and time-gated
    cameras (None for steady-state), ``magnitude`` float32 (n_frames, ny, nx);
    (field, magnitude, phase) with ``return_phase``.
    """
    if camera not in CAMERAS:
        raise ValueError(f"camera: {camera!r} is not one of {CAMERAS}")
    if interpolation not in INTERPOLATIONS:
        raise ValueError(f"interpolation: {interpolation!r} is not one of {INTERPOLATIONS}")
    T = _backend.types(backend)
    dr = T.dr
    Hc = np.asarray(rows.H)
    complex_ = np.iscomplexobj(Hc)
    n_rows, n_bins = Hc.shape
    steady = camera == "steady-state"
    gates = np.asarray(gate_times_m, dtype=np.float64).reshape(-1)
    if steady:
        gates = np.zeros(1)
    nx, ny = len(x_m), len(y_m)
    ntx, nty = -(-nx // TILE), -(-ny // TILE)
    nvox = ntx * nty * TILE * TILE       # lanes per frame (the grid padded to whole tiles)
    n_lanes = nvox * len(gates)
    dx = (x_m[-1] - x_m[0]) / (nx - 1) if nx > 1 else 1.0
    dy = (y_m[-1] - y_m[0]) / (ny - 1) if ny > 1 else 1.0
    x0 = x_m[0] - 0.5 * dx
    y0 = y_m[0] - 0.5 * dy
    linear = interpolation == "linear"
    u_off = t_start_m / delta_t_m + (0.5 if linear else 0.0)
    cam_c = 1.0 if camera == "confocal" else 0.0
    l_w, s_w = cam_c, 1.0
    if rows.grid is not None and rows.grid.confocal:
        l_w, s_w = 0.0, 1.0 + cam_c
    n_l = len(rows.grid.laser_kappa) if rows.grid is not None else n_rows
    n_s = len(rows.grid.spad_kappa) if rows.grid is not None else 1
    if n_l * n_s != n_rows:
        raise ValueError(f"rows.grid: {n_l} lasers x {n_s} SPADs do not match the {n_rows} "
                         "rows of rows.H (build Rows with capture_rows)")
    F, U = T.Float, T.UInt32
    op = dr.opaque
    geo = (op(U, ntx), op(U, nvox), n_lanes, op(F, x0), op(F, dx), op(F, y0), op(F, dy))
    gates_f = F(gates.astype(np.float32))
    if steady:
        re = _steady_image(T, rows, Hc, linear, complex_, gates_f, geo, cam_c, delta_t_m, u_off,
                           steady_gate_stride)
        _, mag, _ = _download(T, re, None, 1, nx, ny, False, False)
        return (None, mag, None) if return_phase else (None, mag)
    Hp = F(pack_H(Hc, linear, sentinel=True))
    row_elems = n_bins + (2 if linear else 1)
    re, im = op(F, 0.0, n_lanes), op(F, 0.0, n_lanes)
    consts = (op(U, n_bins), op(U, row_elems - 1)) + geo + (
        op(F, l_w), op(F, s_w), op(F, 1.0 / delta_t_m), op(F, u_off))
    for lasers, slots in _launches(rows, row_elems, BLOCK):
        lasers = [tuple(op(F, v) for v in las) for las in lasers]
        slots = [(li, op(F, sx), op(F, sy), op(F, sk), op(U, base))
                 for li, sx, sy, sk, base in slots]
        re, im = _gated(T, linear, complex_, Hp, gates_f, re, im, lasers, slots, *consts)
        dr.eval(re, im)
    field, mag, phase = _download(T, re, im, len(gates), nx, ny, True, return_phase)
    return (field, mag, phase) if return_phase else (field, mag)


def _steady_image(T, rows, Hc, linear, complex_, gates_f, geo, cam_c, delta_t_m, u_off,
                  steady_gate_stride):
    """The steady-state camera's lanes (one symbolic-loop launch over all rows)."""
    dr = T.dr
    F, U = T.Float, T.UInt32
    op = dr.opaque
    n_bins = Hc.shape[1]
    lgeo, sgeo, n_l, n_s, n_pad, s_stride, confocal, unroll = _geometry(rows, UNROLL)
    l_w, s_w = (0.0, 1.0 + cam_c) if confocal else (cam_c, 1.0)
    # bins that hold any signal (the gate range)
    nz = np.nonzero(np.any(Hc != 0, axis=0))[0]
    if len(nz):
        g_lo_u, g_hi_u = float(nz[0]) - 1.0, float(nz[-1]) + 1.0
    else:
        g_lo_u, g_hi_u = 0.0, -1.0
    kernel = _make_kernel(T, True)
    n_lanes = geo[2]
    # zero rows for the padding SPADs (they add exactly 0)
    Hp = F(pack_H(Hc, linear, n_l, n_pad - n_s))
    re, _ = kernel(T, linear, complex_, unroll, Hp, F(aligned_f32(lgeo)), F(aligned_f32(sgeo)),
                   gates_f, op(F, 0.0, n_lanes), op(F, 0.0, n_lanes), op(U, 0), op(U, n_l),
                   op(U, 0), op(U, n_pad), op(U, n_pad), op(U, s_stride), op(U, n_bins), *geo,
                   op(F, l_w), op(F, s_w), op(F, 1.0 / delta_t_m), op(F, u_off),
                   op(F, g_lo_u), op(F, g_hi_u), op(T.Int32, int(steady_gate_stride)))
    dr.eval(re)
    return re
