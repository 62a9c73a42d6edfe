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

Performance design: one kernel launch per image. The voxels are the parallel dimension; each lane
loops over the rows in a *symbolic* Dr.Jit loop (no Python loop over SPADs, one compiled loop
body whatever the number of SPADs) and gathers from the opaque H array (real and imaginary parts
as two float32 channels). Every size and coordinate is passed as an opaque scalar, so the compiled
kernel is reused from Dr.Jit's kernel cache for any grid, capture size or gate time; only the
(camera, complex/real, interpolation, steady-state) combination selects a different kernel.
Cost: n_vox × n_rows × (2 or 4) gathers per image. The steady-state camera loops over gates inside
the kernel, restricted per voxel to the gates g for which some row can hit a non-zero bin, so it
costs up to N_t times a time-gated image (document-level warning: ~10¹¹ gathers for a 910 × 512
image of 64 SPADs × 3333 bins; use a coarser grid or ``steady_gate_stride`` > 1, which
evaluates every k-th gate).
A video (several gate times) is a single launch over n_gates × n_vox lanes.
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
class Rows:
    """Per-row geometry of a capture (see the module docstring). All float64 NumPy arrays."""

    spad: np.ndarray    # (n_rows, 2) s_r
    laser: np.ndarray   # (n_rows, 2) l_r
    kappa: np.ndarray   # (n_rows,)   κ_r, device delays (metres)
    H: np.ndarray       # (n_rows, n_bins) the histograms (real or complex)


def capture_rows(capture, H=None, laser_delta: float = 1.0) -> Rows:
    """Flatten a :class:`refnlos.capture.Capture` into rows. ``H`` (same shape as ``capture.H``,
    possibly complex after filtering) replaces ``capture.H`` when given."""
    H = capture.H if H is None else H
    F = 1.0 if capture.first_and_last else 0.0
    x_s0, x_l0 = capture.sensor_origin, capture.laser_origin
    s = capture.spad_points
    d_s = np.linalg.norm(s - x_s0, axis=1)
    if capture.mode == "single":
        lp = np.repeat(capture.laser_points[:1], len(s), axis=0)
        kappa = F * (d_s + laser_delta * np.linalg.norm(lp - x_l0, axis=1))
        return Rows(s, lp, kappa, np.asarray(H).reshape(len(s), -1))
    if capture.mode == "confocal":
        kappa = F * (d_s + laser_delta * np.linalg.norm(s - x_l0, axis=1))
        return Rows(s, s.copy(), kappa, np.asarray(H).reshape(len(s), -1))
    if capture.mode == "exhaustive":
        L = capture.laser_points
        nl, ns = len(L), len(s)
        sp = np.tile(s, (nl, 1))
        lp = np.repeat(L, ns, axis=0)
        kappa = F * (np.tile(d_s, nl) + laser_delta * np.repeat(
            np.linalg.norm(L - x_l0, axis=1), ns))
        return Rows(sp, lp, kappa, np.asarray(H).reshape(nl * ns, -1))
    raise ValueError(f"capture.mode: {capture.mode!r} is not supported")


_KERNELS = {}

# The kernel bodies are module-level functions (``@dr.syntax`` re-parses a function and loses its
# closure); Dr.Jit is imported lazily, so they receive the backend namespace ``T`` and the static
# flags as arguments and are wrapped with ``dr.syntax`` in :func:`_make_kernel`.


def _sample(T, Hre, Him, row, u, n_bins, linear, complex_):
    """(re, im) of row ``row`` at the fractional bin coordinate ``u`` (0 outside the window)."""
    dr, Float, UInt32, Int32 = T.dr, T.Float, T.UInt32, T.Int32
    base = row * n_bins
    nb = Int32(n_bins)
    if linear:
        uf = dr.floor(u)
        w1 = u - uf
        n0 = Int32(uf)
        n1 = n0 + 1
        ok0 = (n0 >= 0) & (n0 < nb)
        ok1 = (n1 >= 0) & (n1 < nb)
        i0 = base + UInt32(dr.select(ok0, n0, 0))
        i1 = base + UInt32(dr.select(ok1, n1, 0))
        re = (1.0 - w1) * dr.gather(Float, Hre, i0, ok0) + w1 * dr.gather(Float, Hre, i1, ok1)
        im = Float(0)
        if complex_:
            im = (1.0 - w1) * dr.gather(Float, Him, i0, ok0) + w1 * dr.gather(Float, Him, i1, ok1)
        return re, im
    n0 = Int32(dr.floor(u))
    ok = (n0 >= 0) & (n0 < nb)
    i0 = base + UInt32(dr.select(ok, n0, 0))
    re = dr.gather(Float, Hre, i0, ok)
    im = dr.gather(Float, Him, i0, ok) if complex_ else Float(0)
    return re, im


def _voxel(T, idx, nvox, nx, x0, dx, y0, dy):
    """(frame, x_v, y_v) of lane ``idx``: lanes run over frames × rows of voxels × columns."""
    Float = T.Float
    frame = idx // nvox
    p = idx - frame * nvox
    iy = p // nx
    ix = p - iy * nx
    return frame, x0 + (Float(ix) + 0.5) * dx, y0 + (Float(iy) + 0.5) * dy


def _delay(T, geo, r, vx, vy, cam_c):
    """|s_r − x_v| + c·|l_r − x_v| + κ_r."""
    dr, Float = T.dr, T.Float
    sx, sy, lx, ly, kappa = geo
    px = dr.gather(Float, sx, r) - vx
    py = dr.gather(Float, sy, r) - vy
    qx = dr.gather(Float, lx, r) - vx
    qy = dr.gather(Float, ly, r) - vy
    return (dr.sqrt(px * px + py * py) + cam_c * dr.sqrt(qx * qx + qy * qy)
            + dr.gather(Float, kappa, r))


def _gated(T, linear, complex_, Hre, Him, geo, gates, n_rows, n_bins, nx, nvox, n_lanes,
           x0, dx, y0, dy, cam_c, inv_dt, u_off, g_lo_u, g_hi_u, stride):
    """Confocal / time-gated camera: Σ_r H_f(r, t_r(x_v) + t_g), one lane per (gate, voxel)."""
    dr, Float, UInt32 = T.dr, T.Float, T.UInt32
    idx = dr.arange(UInt32, n_lanes)
    frame, vx, vy = _voxel(T, idx, nvox, nx, x0, dx, y0, dy)
    tg = dr.gather(Float, gates, frame)
    acc_re = Float(0)
    acc_im = Float(0)
    r = UInt32(0)
    while r < n_rows:
        t = _delay(T, geo, r, vx, vy, cam_c) + tg
        re, im = _sample(T, Hre, Him, r, t * inv_dt - u_off, n_bins, linear, complex_)
        acc_re += re
        acc_im += im
        r += 1
    return acc_re, acc_im


def _steady(T, linear, complex_, Hre, Him, geo, gates, n_rows, n_bins, nx, nvox, n_lanes,
            x0, dx, y0, dy, cam_c, inv_dt, u_off, g_lo_u, g_hi_u, stride):
    """Steady-state camera: Σ_g |Σ_r H_f(r, t_r(x_v) + gΔt)|, the gate loop restricted per voxel
    to the g for which some row reads inside the recorded signal u ∈ [g_lo_u, g_hi_u]."""
    dr, Float, UInt32, Int32 = T.dr, T.Float, T.UInt32, T.Int32
    idx = dr.arange(UInt32, n_lanes)
    frame, vx, vy = _voxel(T, idx, nvox, nx, x0, dx, y0, dy)
    dmin = Float(1e30)
    dmax = Float(-1e30)
    r = UInt32(0)
    while r < n_rows:
        ud = _delay(T, geo, r, vx, vy, cam_c) * inv_dt - u_off
        dmin = dr.minimum(dmin, ud)
        dmax = dr.maximum(dmax, ud)
        r += 1
    g = Int32(dr.maximum(dr.floor(g_lo_u - dmax), 0.0))
    g_end = Int32(dr.minimum(dr.ceil(g_hi_u - dmin) + 1.0, Float(n_bins)))
    total = Float(0)
    while g < g_end:
        acc_re = Float(0)
        acc_im = Float(0)
        gf = Float(g)
        r = UInt32(0)
        while r < n_rows:
            u = _delay(T, geo, r, vx, vy, cam_c) * inv_dt - u_off + gf
            re, im = _sample(T, Hre, Him, r, u, n_bins, linear, complex_)
            acc_re += re
            acc_im += im
            r += 1
        total += dr.sqrt(acc_re * acc_re + acc_im * acc_im)
        g += stride
    return total * Float(stride), Float(0)


def _make_kernel(T, steady: bool):
    """The ``dr.syntax``-wrapped kernel (built once per backend and camera kind)."""
    key = (T.name, steady)
    if key not in _KERNELS:
        _KERNELS[key] = T.dr.syntax(_steady if steady else _gated)
    return _KERNELS[key]


def backproject(rows: Rows, x_m: np.ndarray, y_m: np.ndarray, *, delta_t_m: float,
                t_start_m: float = 0.0, camera: str = "confocal",
                gate_times_m: Sequence[float] = (0.0,), interpolation: str = "linear",
                steady_gate_stride: int = 1, backend: Optional[str] = None):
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

    Returns
    -------
    (field, magnitude): ``field`` complex64 (n_frames, ny, nx) for the confocal and time-gated
    cameras (None for steady-state), ``magnitude`` float32 (n_frames, ny, nx).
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
    nvox = nx * ny
    n_lanes = nvox * len(gates)
    dx = (x_m[-1] - x_m[0]) / (nx - 1) if nx > 1 else 1.0
    dy = (y_m[-1] - y_m[0]) / (ny - 1) if ny > 1 else 1.0
    x0 = x_m[0] - 0.5 * dx
    y0 = y_m[0] - 0.5 * dy
    linear = interpolation == "linear"
    u_off = t_start_m / delta_t_m + (0.5 if linear else 0.0)

    # bins that hold any signal (for the steady-state gate range)
    nz = np.nonzero(np.any(Hc != 0, axis=0))[0]
    if len(nz):
        g_lo_u, g_hi_u = float(nz[0]) - 1.0, float(nz[-1]) + 1.0
    else:
        g_lo_u, g_hi_u = 0.0, -1.0

    kernel = _make_kernel(T, steady)
    F, U = T.Float, T.UInt32
    op = dr.opaque
    Hre = F(np.ascontiguousarray(Hc.real, dtype=np.float32).ravel())
    Him = F(np.ascontiguousarray(Hc.imag, dtype=np.float32).ravel()) if complex_ else F(0)
    f32 = np.float32
    geo = (F(rows.spad[:, 0].astype(f32)), F(rows.spad[:, 1].astype(f32)),
           F(rows.laser[:, 0].astype(f32)), F(rows.laser[:, 1].astype(f32)),
           F(rows.kappa.astype(f32)))
    re, im = kernel(
        T, linear, complex_, Hre, Him, geo, F(gates.astype(f32)),
        op(U, n_rows), op(U, n_bins), op(U, nx), op(U, nvox), n_lanes,
        op(F, x0), op(F, dx), op(F, y0), op(F, dy),
        op(F, 1.0 if camera == "confocal" else 0.0), op(F, 1.0 / delta_t_m), op(F, u_off),
        op(F, g_lo_u), op(F, g_hi_u), op(T.Int32, int(steady_gate_stride)))
    dr.eval(re, im)
    shape = (len(gates), ny, nx)
    re_np = re.numpy().reshape(shape)
    if steady:
        return None, re_np.astype(np.float32)
    im_np = im.numpy().reshape(shape) if complex_ else np.zeros(shape, np.float32)
    field = (re_np + 1j * im_np).astype(np.complex64)
    return field, np.abs(field).astype(np.float32)
