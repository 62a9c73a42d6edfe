"""Fluence pictures of free-emitter scenes (Tantalum's light-propagation image).

:func:`render_fluence` traces light paths from the scene's emitters (or, for an NLOS scene
without emitters, from the laser device) through the same materials as :func:`render`, and
estimates the fluence rate φ(x) = ∫ L(x, θ) dθ (W/m in flatland for a total emitted power of
``Σ power_w``) averaged over each pixel with a *track-length* estimator: every path segment of
length ℓ carrying flux β deposits β ℓ / A_pixel at a point drawn uniformly along it (an unbiased
one-sample estimate of the segment's track length in each pixel).

With ``time_gates`` (OPL metres) the picture is a snapshot of the light at OPL t_g instead: a
segment spanning [τ_a, τ_b] ∋ t_g deposits β / A_pixel where the light is at t_g (the density of
the flux in flight; in a medium of index n, OPL grows n times faster than distance).
"""
from __future__ import annotations

import math
from typing import Optional, Sequence, Tuple

import numpy as np

from ..scene.model import (AreaEmitter, BeamEmitter, ConeEmitter, LaserEmitter, PointEmitter,
                           Scene)
from ..runtime import backend as _backend
from ..runtime.backend import aligned_array, syntax as _syntax
from .intersect import NO_HIT, intersect
from .kernel_types import FluenceContext, PixelGrid
from .rays import BOX_EXIT_SLACK_M, SPAWN_OFFSET_M, box_exit, spawn_on_segment
from .render import batch_seed
from .scene_data import TransportError, prepare
from ..materials import registry as _materials
from .tracer import gather_vertex, sample_bsdf, sample_wavelength, upload

EMITTER_POINT, EMITTER_CONE, EMITTER_BEAM, EMITTER_AREA = range(4)


def _emitter_table(scene: Scene):
    """Rows (kind, px, py, dx, dy, a, b, power): point/cone/beam/laser/area, see _emit."""
    rows = []
    ems = list(scene.emitters)
    if not ems:
        if scene.wall is None:
            raise TransportError("scene.emitters: render_fluence needs an emitter (or an NLOS "
                                 "scene with a laser device)")
        ems = [device_emitter(scene.laser)]
    for e in ems:
        if not e.power_w > 0:
            raise TransportError(f"emitter {e!r}: power_w must be > 0")
        if isinstance(e, PointEmitter):
            rows.append((EMITTER_CONE, *e.position, 1.0, 0.0, 2 * math.pi, 0.0, e.power_w))
        elif isinstance(e, ConeEmitter):
            a = math.radians(e.direction_deg)
            rows.append((EMITTER_CONE, *e.position, math.cos(a), math.sin(a), e.spread_rad, 0.0,
                         e.power_w))
        elif isinstance(e, (BeamEmitter, LaserEmitter)):
            a = math.radians(e.direction_deg)
            w = e.width_m if isinstance(e, BeamEmitter) else 0.0
            rows.append((EMITTER_BEAM, *e.position, math.cos(a), math.sin(a), w, 0.0, e.power_w))
        elif isinstance(e, AreaEmitter):
            ex, ey = e.p1[0] - e.p0[0], e.p1[1] - e.p0[1]
            if not math.hypot(ex, ey) > 0:
                raise TransportError(f"emitter {e!r}: p0 and p1 must differ")
            rows.append((EMITTER_AREA, *e.p0, ex, ey, 1.0 if e.two_sided else 0.0, 0.0,
                         e.power_w))
        else:
            raise TransportError(f"emitter {e!r}: unsupported type")
    return np.array(rows, float)


def device_emitter(lo) -> "Emitter":
    """The emitter of an NLOS scene's light device (:class:`~refnlos.scene.model.LaserDevice`,
    by its ``spread``), aimed from its origin at its target."""
    ang = math.degrees(math.atan2(lo.target[1] - lo.origin[1], lo.target[0] - lo.origin[0]))
    if lo.spread == "point":
        return PointEmitter(position=lo.origin)
    if lo.spread == "cone":
        return ConeEmitter(position=lo.origin, direction_deg=ang, spread_rad=lo.spread_rad)
    if lo.spread == "beam":
        return BeamEmitter(position=lo.origin, direction_deg=ang, width_m=lo.width_m)
    if lo.spread == "area":   # a strip across the aim, facing it (its left normal)
        a = math.radians(ang)
        t = (math.sin(a) * lo.width_m / 2, -math.cos(a) * lo.width_m / 2)
        return AreaEmitter(p0=(lo.origin[0] - t[0], lo.origin[1] - t[1]),
                           p1=(lo.origin[0] + t[0], lo.origin[1] + t[1]))
    return LaserEmitter(position=lo.origin, direction_deg=ang)


def render_fluence(scene: Scene, resolution: Tuple[int, int] = (512, 288), *,
                   extent: Optional[Tuple[float, float, float, float]] = None,
                   samples: int = 1_000_000, seed: int = 0, max_bounces: int = 16,
                   time_gates: Optional[Sequence[float]] = None,
                   backend: Optional[str] = None, batch_size: int = 1 << 20,
                   threads: Optional[int] = None,
                   wavelength_nm: Optional[float] = None) -> np.ndarray:
    """Fluence-rate picture of ``scene``.

    Parameters
    ----------
    scene : Scene with ``emitters`` (point, cone, beam, laser, area), or an NLOS scene (its laser
        device is then the source). The relay wall, when present, is ordinary geometry.
    resolution : (width, height) in pixels.
    extent : (x_min, x_max, y_min, y_max) metres; default the scene box (``scene.bounds``).
    samples : light paths.
    seed : random seed.
    max_bounces : scattering events per path.
    time_gates : OPL times t_g (metres) for transient snapshots; None for steady state.
    backend, batch_size, threads : as for :func:`refnlos.transport.render`.
    wavelength_nm : fixed wavelength of every path for dispersive (Sellmeier) dielectrics;
        default: uniform in [380, 780] nm per path (a white source).

    Returns
    -------
    numpy.ndarray
        (height, width) steady fluence rate in W/m (for the emitters' total ``power_w``),
        averaged over each pixel, row 0 at the top (y_max); or (n_gates, height, width)
        snapshots (flux in flight per area, W·m/m² per OPL metre... i.e. ∫ over the picture =
        the power in flight at t_g).
    """
    W, Hh = (int(resolution[0]), int(resolution[1]))
    if W < 1 or Hh < 1:
        raise TransportError(f"resolution: {resolution} must be two positive integers")
    if samples < 1:
        raise TransportError(f"samples: {samples} must be >= 1")
    b = scene.bounds
    if extent is None:
        extent = (b.center[0] - b.half_size[0], b.center[0] + b.half_size[0],
                  b.center[1] - b.half_size[1], b.center[1] + b.half_size[1])
    x0, x1, y0, y1 = map(float, extent)
    if not (x1 > x0 and y1 > y0):
        raise TransportError(f"extent: {extent} must be (x_min, x_max, y_min, y_max) with "
                             "x_max > x_min and y_max > y_min")
    em = _emitter_table(scene)
    gates = None if time_gates is None else np.asarray(time_gates, float).ravel()
    n_gates = 1 if gates is None else len(gates)

    T = _backend.types(backend)
    dr = T.dr
    # Emitter points (area lights: both ends and the middle) decide which closed shapes
    # contain light and must not be back-face culled.
    starts = np.concatenate([em[:, 1:3], em[:, 1:3] + 0.5 * em[:, 3:5] * (em[:, :1] == EMITTER_AREA)])
    sd = prepare(scene, "single", need_nlos=False, light_points=starts)
    g = upload(T, sd, cells=False)
    features = dict(sd.features)
    mats = [t for t in _materials.types() if features[t.flag]]
    K = FluenceContext(T=T, dr=dr, g=g, f=features, Float=T.Float, UInt32=T.UInt32,
                        Bool=T.Bool, Array2f=T.Array2f, materials=mats)
    Fo = lambda v: dr.opaque(T.Float, float(v))
    K.px = PixelGrid(x0=Fo(x0), y1=Fo(y1), sx=Fo(W / (x1 - x0)), sy=Fo(Hh / (y1 - y0)),
                           W=dr.opaque(T.UInt32, W), H=dr.opaque(T.UInt32, Hh),
                           inv_area=Fo(W * Hh / ((x1 - x0) * (y1 - y0))))
    K.box_min = T.Array2f(Fo(sd.bounds_min[0]), Fo(sd.bounds_min[1]))
    K.box_max = T.Array2f(Fo(sd.bounds_max[0]), Fo(sd.bounds_max[1]))
    K.max_bounces = dr.opaque(T.UInt32, int(max_bounces))
    K.wavelength_um = None if wavelength_nm is None else Fo(float(wavelength_nm) * 1e-3)
    power = em[:, 7]
    cdf = np.cumsum(power) / power.sum()
    K.em = T.Float(aligned_array(em, np.float32))
    dr.make_opaque(K.em)
    K.em_cdf = T.Float(aligned_array(cdf, np.float32))
    dr.make_opaque(K.em_cdf)
    K.n_em_py = len(em)
    K.power = Fo(power.sum())
    K.gates = None
    K.n_gates_py = 1
    if gates is not None:
        K.gates = T.Float(aligned_array(gates, np.float32))
        dr.make_opaque(K.gates)
    K.n_gates_py = n_gates

    total = np.zeros(n_gates * Hh * W)
    done = 0
    batch = 0
    while done < samples:
        n = min(batch_size, samples - done)
        s, q = batch_seed(seed, batch)
        K.img = dr.zeros(T.Float, n_gates * Hh * W)
        rng = T.PCG32(n, dr.opaque(T.UInt64, s), dr.opaque(T.UInt64, q))
        _fluence_paths(K, rng)
        with _backend.threads_for(threads):   # this picture's launches only
            dr.eval(K.img)
        total += K.img.numpy().astype(np.float64)
        done += n
        batch += 1
    img = (total / samples).reshape(n_gates, Hh, W)
    return img[0] if gates is None else img


def _emit(K, rng):
    """Sample an emitter ∝ power and a ray from it: (origin, direction). Cones (and isotropic
    points, spread 2π) are uniform in angle; beams uniform across their width; area lights
    uniform in position and cosine-distributed in direction."""
    T = K.T
    dr = T.dr
    Float, UInt32, Array2f = K.Float, K.UInt32, K.Array2f
    u0 = rng.next_float32()
    idx = dr.zeros(UInt32, dr.width(u0))
    # Index of the emitter: count of CDF entries below u0 (short list, unrolled).
    for e in range(K.n_em_py - 1):
        idx += dr.select(u0 >= dr.gather(Float, K.em_cdf, UInt32(e)), 1, 0)
    row = idx * 8
    G = lambda k: dr.gather(Float, K.em, row + k)
    kind = UInt32(G(0))
    p = Array2f(G(1), G(2))
    dvec = Array2f(G(3), G(4))
    a = G(5)
    two = G(6)
    u1 = rng.next_float32()
    u2 = rng.next_float32()
    # Cone / point: angle uniform in [-a/2, a/2] around dvec.
    phi = dr.atan2(dvec[1], dvec[0]) + (u1 - 0.5) * a
    s, c = dr.sincos(phi)
    o_c, d_c = p, Array2f(c, s)
    # Beam / laser: position uniform across the width, perpendicular to dvec.
    perp = Array2f(-dvec[1], dvec[0])
    o_b, d_b = p + (u1 - 0.5) * a * perp, dvec
    # Area: point uniform on p + u e, cosine direction on the left-normal side (both if two).
    L = dr.norm(dvec)
    t = dvec / L
    nrm = Array2f(-t[1], t[0])
    side = dr.select((two == 1.0) & (u2 < 0.5), -1.0, 1.0)
    sn = dr.fma(2.0, rng.next_float32(), -1.0)
    cs = dr.safe_sqrt(1.0 - sn * sn)
    o_a = p + u1 * dvec + SPAWN_OFFSET_M * side * nrm
    d_a = side * cs * nrm + sn * t
    o = dr.select(kind == EMITTER_CONE, o_c, dr.select(kind == EMITTER_BEAM, o_b, o_a))
    d = dr.select(kind == EMITTER_CONE, d_c, dr.select(kind == EMITTER_BEAM, d_b, d_a))
    return o, d


def _deposit_track(K, a, d, length, tau, n_cur, beta, active, u):
    """Track-length (or time-gate) deposit of the segment a + s d, s in [0, length]."""
    dr = K.T.dr
    Float, UInt32 = K.Float, K.UInt32
    px = K.px

    def pix(pt, ok, val):
        fx = (pt[0] - px.x0) * px.sx
        fy = (px.y1 - pt[1]) * px.sy
        ok = ok & (fx >= 0) & (fy >= 0) & (fx < Float(px.W)) & (fy < Float(px.H))
        ix = UInt32(dr.maximum(fx, 0.0))
        iy = UInt32(dr.maximum(fy, 0.0))
        return ok, iy * px.W + ix

    if K.gates is None:
        pt = a + (u * length) * d
        ok, idx = pix(pt, active, None)
        dr.scatter_reduce(dr.ReduceOp.Add, K.img, beta * length * px.inv_area, idx, ok)
        return
    # Time gates: the light is at OPL t_g at s = (t_g - tau) / n.
    for gi in range(K.n_gates_py):
        tg = dr.gather(Float, K.gates, UInt32(gi))
        s = (tg - tau) / n_cur
        pt = a + s * d
        ok, idx = pix(pt, active & (s >= 0) & (s < length), None)
        off = UInt32(gi) * (px.W * px.H)
        dr.scatter_reduce(dr.ReduceOp.Add, K.img, beta * px.inv_area, off + idx, ok)


dr = _backend.drjit()


@_syntax
def _fluence_paths(K, rng):
    """Trace one batch of emitter paths, depositing track lengths into K.img."""
    g = K.g
    Float, UInt32 = K.Float, K.UInt32
    o, d = _emit(K, rng)
    width = dr.width(o[0])
    beta = dr.full(Float, 1.0, width) * K.power
    tau = dr.zeros(Float, width)
    n_cur = dr.full(Float, 1.0, width)
    seg = dr.full(UInt32, NO_HIT, width)
    k = dr.zeros(UInt32, width)
    active = dr.full(K.Bool, True, width)
    lam = sample_wavelength(K, rng) if K.f.get("has_dispersion") else None
    while dr.hint(active, label="refnlos fluence path loop", exclude=[K, g]):
        t_box = box_exit(K, K.box_min, K.box_max, o, d)
        t, hit, u = intersect(g, o, d, t_box + BOX_EXIT_SLACK_M, seg, active)
        found = active & (hit != NO_HIT)
        length = dr.select(found, t, t_box)
        _deposit_track(K, o, d, length, tau, n_cur, beta, active, rng.next_float32())
        x = o + length * d
        tau += n_cur * length
        k += 1
        active = found & (k <= K.max_bounces)
        # Scatter at the hit.
        hs = dr.select(found, hit, 0)
        v = gather_vertex(K, d, hs, u, n_cur, lam)
        ng = v.ng
        wo, w, delta, n_next = sample_bsdf(K, v, rng)
        beta *= w
        active &= beta > 0
        spawn, _ = spawn_on_segment(K, hs, u, ng, wo)
        o = dr.select(active, spawn, x)
        d = dr.select(active, wo, d)
        seg = dr.select(active, hit, seg)
        n_cur = dr.select(active, n_next, n_cur)
