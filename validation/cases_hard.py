"""Hard cases: degenerate geometry, extreme materials, extreme bins, long paths (``hard/*``).

Every case checks the engine against an *independent* expectation (the analytic quadrature of
:mod:`validation.analytic`, a conservation law, a closed form, or a second estimator) and always
checks that H holds no NaN / inf. Each ``hard_*`` function takes ``full`` (False: the fast sizes
used by ``tests/hard``; True: the larger sizes of ``refnlos validate --full``) and returns a list
of :class:`~validation.report.CaseResult`; a result passes when ``measured <= tolerance``.

Statistical tolerances are k standard errors, the standard error estimated from 16 independent
batches of the same render (batch b of a render is an independent estimate: own RNG stream).

Cases (the reference of each in brackets):

- ``hard/vertices``: a solid box and a triangle (rays through shared polygon vertices) [analytic
  third bounce with exact visibility]; rays aimed exactly through polygon vertices and segment end
  points hit at the right distance (brute-force and BVH traversal) [geometry].
- ``hard/grazing``: a segment edge-on to the laser spot (rays grazing along it) [analytic: 0,
  relative to the same segment turned to face the wall]; rays collinear with a segment skip it
  and hit what lies behind [geometry].
- ``hard/coincident``: a doubled segment and two overlapping halves [analytic of one segment].
- ``hard/degenerate``: a 1e-9 m segment and a polygon with a 1e-9 m edge added to a scene
  [analytic of the scene without them].
- ``hard/spad_wall_ends``: SPADs exactly at the wall end points, connect [analytic] and vicinity
  [analytic averaged over the part of the capture disc that lies on the wall].
- ``hard/laser_wall_end``: the laser spot at the wall end point [analytic].
- ``hard/wall_voxels``: voxels on and 1e-6 m from the relay wall [NumPy backprojection].
- ``hard/critical_angle``: Fresnel scattering exactly at and around the critical angle [float64
  Fresnel formula].
- ``hard/ior1``: an IOR-1 dielectric box in the light path [the same scene without it].
- ``hard/high_ior``: IOR 100 and 1000 boxes [a mirror box × the normal-incidence reflectance;
  flux non-increasing along the path].
- ``hard/rough_limits``: rough mirror σ = 1e-3 [smooth mirror]; σ = 10 [connect vs vicinity].
- ``hard/tiny_bins``: Δt = 1e-5 m, N_t ≈ 1e5 [the same render with Δt = 3 mm, rebinned].
- ``hard/mirror_corridor``: ~700 mirror reflections, OPL up to 8 m [closed-form arrival-time
  distribution in float64].
- ``hard/albedo1_room``: a closed albedo-1 room [flux conserved exactly at every bounce; per-bounce
  radiance → 1/(2P), P the perimeter; bounces 10..30 sum to 21/(2P) in a window that holds them].
- ``hard/exhaustive_128``: a 128 × 128 exhaustive capture [a stack of single captures].
"""
from __future__ import annotations

import math
import time
from pathlib import Path
from typing import List

import numpy as np

from refnlos.scene.model import (Box, CaptureSettings, Dielectric, Diffuse, LaserDevice, Mirror,
                                 Polygon, Polyline, RelayWall, RoughMirror, Scene, SceneBounds,
                                 Segment, SensorDevice, SpadArray)

from .report import CaseResult
from .suite import case

K_SIGMA = 4.0
SEGMENT = Segment((0.0, 0.2), (0.0, -0.2))
# Bins that hold the third bounce of the default devices and a hidden object near x = 0.
_WINDOW = dict(bounce_min=3, bounce_max=3, n_bins=2000, t_start_m=2.0)


# ------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------
def batches(scene, samples, n_batches=16, **kw):
    """Independent per-batch estimates of H, shape (n_batches, *H.shape), and the final
    capture (the mean over all batches)."""
    from refnlos.transport import render_progressive

    bs = max(1, samples // n_batches)
    out, prev, prev_n, cap = [], 0.0, 0, None
    for cap in render_progressive(scene, samples=bs * n_batches, batch_size=bs, **kw):
        tot = cap.H.astype(np.float64) * cap.samples
        out.append((tot - prev) / (cap.samples - prev_n))
        prev, prev_n = tot, cap.samples
    return np.stack(out), cap


def steady_stats(est):
    """(mean, standard error) of the time-integrated H over the batch axis."""
    s = est.sum(-1)
    return s.mean(0), s.std(0, ddof=1) / math.sqrt(s.shape[0])


def n_nonfinite(*arrays) -> int:
    return int(sum(np.count_nonzero(~np.isfinite(np.asarray(a))) for a in arrays))


def finite_result(name, *arrays, what="H") -> CaseResult:
    return CaseResult(name, "finite values", f"NaN/inf entries in {what}",
                      float(n_nonfinite(*arrays)), 0.0)


def z_result(name, reference, mean, err, ref, k=K_SIGMA, notes="") -> CaseResult:
    """max |mean − ref| / (k-independent) standard error, with a float32 floor."""
    ref = np.asarray(ref, float)
    z = np.abs(mean - ref) / (err + 1e-6 * np.abs(ref) + 1e-30)
    rel = np.max(np.abs(mean - ref) / np.maximum(np.abs(ref), 1e-300))
    return CaseResult(name, reference, "max |z| of per-SPAD steady-state H", float(z.max()), k, k=k,
                      notes=(notes + f" max relative difference {rel:.3g}.").strip())


def two_sample(name, reference, m1, e1, m2, e2, k=K_SIGMA, notes="") -> CaseResult:
    z = np.abs(m1 - m2) / (np.hypot(e1, e2) + 1e-6 * np.abs(m2) + 1e-30)
    rel = np.max(np.abs(m1 - m2) / np.maximum(np.abs(m2), 1e-300))
    return CaseResult(name, reference, "max |z| of per-SPAD steady-state H (two samples)",
                      float(z.max()), k, k=k,
                      notes=(notes + f" max relative difference {rel:.3g}.").strip())


def _scene(objects, name, spads=None, **capture):
    kw = dict(_WINDOW)
    kw.update(capture)
    return Scene(name=name, objects=tuple(objects), spads=spads or SpadArray(count=8),
                 capture=CaptureSettings(**kw))


def _n(full, fast, slow):
    return slow if full else fast


# ------------------------------------------------------------------------------------------
# geometry kernels (rays through vertices, along segments)
# ------------------------------------------------------------------------------------------
def cast_rays(scene, origins, directions, bvh=False):
    """Closest hits (t, segment index, u) of rays against the prepared scene geometry (the
    engine's own intersection kernel); index 0xFFFFFFFF = no hit."""
    from refnlos.runtime.backend import types
    from refnlos.transport.intersect import NO_HIT, intersect
    from refnlos.transport.scene_data import prepare
    from refnlos.transport.tracer import upload

    T = types(None)
    sd = prepare(scene, "single", bvh=bvh)
    g = upload(T, sd)
    o = np.asarray(origins, np.float32)
    d = np.asarray(directions, np.float64)
    d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    n = len(o)
    O = T.Array2f(T.Float(o[:, 0]), T.Float(o[:, 1]))
    D = T.Array2f(T.Float(d[:, 0]), T.Float(d[:, 1]))
    t, idx, u = intersect(g, O, D, T.dr.full(T.Float, 1e30, n),
                          T.dr.full(T.UInt32, NO_HIT, n), T.dr.full(T.Bool, True, n))
    T.dr.eval(t, idx, u)
    order = sd.bvh.order if sd.bvh is not None else np.arange(sd.n_segments)
    idx = idx.numpy().astype(np.int64)
    hit = idx != NO_HIT
    seg = np.where(hit, order[np.where(hit, idx, 0)], -1)
    return t.numpy().astype(np.float64), seg, u.numpy().astype(np.float64), sd


def _vertex_rays(vertices, interior, dist=0.5):
    """Rays from outside aimed exactly at each vertex, entering the shape (toward ``interior``
    directions fanned ±40° around the vertex → interior point)."""
    O, D, L = [], [], []
    for v in vertices:
        v = np.asarray(v, float)
        base = np.asarray(interior, float) - v
        base /= np.linalg.norm(base)
        for ang in np.deg2rad([-40, -20, 0, 20, 40]):
            c, s = math.cos(ang), math.sin(ang)
            dvec = np.array([c * base[0] - s * base[1], s * base[0] + c * base[1]])
            O.append(v - dist * dvec)
            D.append(dvec)
            L.append(dist)
    return np.array(O), np.array(D), np.array(L)


def hard_vertices(full: bool) -> List[CaseResult]:
    res = []
    box = Box(-0.2, 0.0, -0.2, 0.2)
    tri = Polygon(((0.3, 0.3), (0.6, 0.5), (0.5, 0.2)))
    sc = _scene((box, tri), "box+triangle")
    from validation.analytic import third_bounce_steady

    est, cap = batches(sc, _n(full, 200_000, 4_000_000), estimator="connect", seed=21)
    m, e = steady_stats(est)
    res.append(z_result("hard/vertices/box_triangle_connect", "analytic third bounce", m, e,
                        third_bounce_steady(sc)))
    res.append(finite_result("hard/vertices/finite", cap.H))
    # Rays aimed exactly through the vertices (float32-exact coordinates), entering the shape.
    verts = [(-0.25, -0.25), (0.0, -0.25), (0.0, 0.25), (-0.25, 0.25)]
    sq = Scene(name="square", objects=(Polygon(tuple(verts)),), spads=SpadArray(count=2))
    O, D, L = _vertex_rays(verts, (-0.125, 0.0))
    worst, misses = 0.0, 0
    for bvh in (False, True):
        t, seg, u, _ = cast_rays(sq, O, D, bvh=bvh)
        misses += int(np.sum((seg < 0) | (seg >= 4)))
        ok = seg >= 0
        worst = max(worst, float(np.max(np.abs(t[ok] - L[ok]))) if ok.any() else math.inf)
    res.append(CaseResult("hard/vertices/rays_through_vertices_missed", "geometry",
                          "rays through a shared vertex that miss the polygon (brute force + BVH)",
                          float(misses), 0.0, notes=f"{2 * len(O)} rays"))
    res.append(CaseResult("hard/vertices/rays_through_vertices_t", "geometry",
                          "max |t − distance to the vertex| (m)", worst, 1e-5))
    # Rays exactly through the end point of a lone segment hit it (closed interval).
    lone = Scene(name="lone", objects=(Segment((0.0, -0.25), (0.0, 0.25)),), spads=SpadArray(count=2))
    O2 = np.array([[-0.5, -0.75], [-0.5, 0.75], [-0.5, 0.25], [-0.5, -0.25]])
    D2 = np.array([[0.0, -0.25], [0.0, 0.25], [0.0, 0.25], [0.0, -0.25]]) - O2
    t, seg, u, _ = cast_rays(lone, O2, D2)
    dist = np.linalg.norm(D2, axis=1)
    bad = np.sum(seg != 0) + np.sum(np.abs(t - dist) > 1e-5)
    res.append(CaseResult("hard/vertices/rays_through_end_points", "geometry",
                          "rays through a segment end point not hitting it at the right t",
                          float(bad), 0.0))
    return res


def hard_grazing(full: bool) -> List[CaseResult]:
    from validation.analytic import third_bounce_steady

    n = _n(full, 200_000, 4_000_000)
    # The laser spot is (1.2, 0): a segment on the line y = 0 is seen exactly edge-on.
    spot = LaserDevice(target=(1.2, 0.0))
    edge_on = _scene((Segment((0.2, 0.0), (0.8, 0.0)),), "edge-on").replace(laser=spot)
    facing = _scene((Segment((0.5, -0.3), (0.5, 0.3)),), "facing").replace(laser=spot)
    ce = batches(edge_on, n, estimator="connect", seed=22)[1]
    cf = batches(facing, n, estimator="connect", seed=22)[1]
    ref_edge = float(np.sum(third_bounce_steady(edge_on)))
    ratio = float(ce.H.astype(np.float64).sum() / cf.H.astype(np.float64).sum())
    res = [CaseResult("hard/grazing/edge_on_segment", "analytic (0: cos θ = 0 at the laser spot)",
                      "H(edge-on) / H(same segment facing the wall)", ratio, 1e-4,
                      notes=f"analytic edge-on total {ref_edge:.3g}"),
           finite_result("hard/grazing/finite", ce.H, cf.H)]
    # Rays collinear with a segment: it is skipped (d × e = 0) and the segment behind is hit.
    sc = Scene(name="collinear", objects=(Segment((0.0, 0.0), (0.5, 0.0)),
                                           Segment((1.0, -0.5), (1.0, 0.5))),
               spads=SpadArray(count=2))
    O = np.array([[-0.5, 0.0], [0.1, 0.0], [0.5, 0.0], [0.0, 0.0]])
    D = np.tile([[1.0, 0.0]], (4, 1))
    bad = 0
    for bvh in (False, True):
        t, seg, u, _ = cast_rays(sc, O, D, bvh=bvh)
        bad += int(np.sum(seg != 1) + np.sum(np.abs(t - (1.0 - O[:, 0])) > 1e-5)
                   + n_nonfinite(t, u))
    res.append(CaseResult("hard/grazing/collinear_rays", "geometry",
                          "collinear rays that hit the collinear segment or miss the one behind",
                          float(bad), 0.0))
    return res


def hard_coincident(full: bool) -> List[CaseResult]:
    from validation.analytic import third_bounce_steady

    n = _n(full, 200_000, 4_000_000)
    single = _scene((SEGMENT,), "single")
    ref = third_bounce_steady(single)
    res = []
    for name, objs in (("doubled", (SEGMENT, SEGMENT)),
                       ("overlapping", (Segment((0.0, 0.2), (0.0, -0.1)),
                                        Segment((0.0, 0.1), (0.0, -0.2))))):
        est, cap = batches(_scene(objs, name), n, estimator="connect", seed=23)
        m, e = steady_stats(est)
        res.append(z_result(f"hard/coincident/{name}", "analytic third bounce of one segment",
                            m, e, ref))
        res.append(finite_result(f"hard/coincident/{name}/finite", cap.H))
    return res


def hard_degenerate(full: bool) -> List[CaseResult]:
    from validation.analytic import third_bounce_steady

    n = _n(full, 200_000, 4_000_000)
    quad = ((0.5, 0.3), (0.7, 0.3), (0.7, 0.5))
    clean = _scene((SEGMENT, Polygon(quad)), "clean")
    tiny = _scene((SEGMENT, Segment((0.3, 0.0), (0.3, 1e-9)),
                   Polygon(quad + ((0.7 + 1e-9, 0.5),))), "tiny")
    est, cap = batches(tiny, n, estimator="connect", seed=24)
    m, e = steady_stats(est)
    return [z_result("hard/degenerate/1e-9m_segments", "analytic of the scene without them",
                     m, e, third_bounce_steady(clean)),
            finite_result("hard/degenerate/finite", cap.H)]


def wall_end_scene(radius=0.01):
    pts = ((1.2, -1.0), (1.2, 1.0), (1.2, 0.0))
    return _scene((SEGMENT,), "spad-ends", spads=SpadArray(points=pts), capture_radius_m=radius)


def disc_on_wall_average(scene, radius, n_nodes=48):
    """Analytic H averaged over the part of each SPAD's capture disc that lies on the wall (what
    an unbiased vicinity estimator with radius r converges to)."""
    from validation.analytic import third_bounce_steady

    w = scene.wall
    out = []
    for p in scene.spads.positions():
        u0 = (np.asarray(p) - np.asarray(w.p0)) @ np.asarray(w.tangent)
        a, b = max(0.0, u0 - radius), min(w.length_m, u0 + radius)
        x, wt = np.polynomial.legendre.leggauss(n_nodes)
        u = 0.5 * (a + b) + 0.5 * (b - a) * x
        pts = np.array([w.point_at(v) for v in u])
        out.append(0.5 * np.sum(wt * third_bounce_steady(scene, spads=pts)))
    return np.array(out)


def hard_spad_wall_ends(full: bool) -> List[CaseResult]:
    from validation.analytic import third_bounce_steady

    sc = wall_end_scene()
    est, cap = batches(sc, _n(full, 200_000, 4_000_000), estimator="connect", seed=25)
    m, e = steady_stats(est)
    res = [z_result("hard/spad_wall_ends/connect", "analytic third bounce", m, e,
                    third_bounce_steady(sc)),
           finite_result("hard/spad_wall_ends/finite", cap.H)]
    est, cap = batches(sc, _n(full, 1_000_000, 8_000_000), estimator="vicinity", seed=26)
    m, e = steady_stats(est)
    res.append(z_result("hard/spad_wall_ends/vicinity", "analytic averaged over the on-wall "
                        "part of the capture disc", m, e, disc_on_wall_average(sc, 0.01),
                        notes="At a wall end the engine's vicinity estimator divides by the "
                              "length of wall inside the capture disc (r here, not 2r), so it "
                              "estimates the average of H over the on-wall part of the disc: "
                              "the reference of this case. (An earlier note said it divides by "
                              "2r; it does not.)"))
    return res


def hard_laser_wall_end(full: bool) -> List[CaseResult]:
    from validation.analytic import third_bounce_steady

    sc = _scene((SEGMENT,), "laser-end").replace(laser=LaserDevice(target=(1.2, 1.0)))
    est, cap = batches(sc, _n(full, 200_000, 4_000_000), estimator="connect", seed=27)
    m, e = steady_stats(est)
    return [z_result("hard/laser_wall_end/connect", "analytic third bounce", m, e,
                     third_bounce_steady(sc)),
            finite_result("hard/laser_wall_end/finite", cap.H)]


# ------------------------------------------------------------------------------------------
# imaging next to the wall
# ------------------------------------------------------------------------------------------
def numpy_backprojection(capture, x_m, y_m, camera="time-gated", gate=0.0):
    """Independent float64 NumPy backprojection (linear interpolation between bin centres)."""
    from refnlos.imaging.backprojection import capture_rows

    rows = capture_rows(capture)
    X, Y = np.meshgrid(x_m, y_m)
    img = np.zeros(X.shape, complex)
    c = 1.0 if camera == "confocal" else 0.0
    nb = rows.H.shape[1]
    for r in range(len(rows.kappa)):
        t = (np.hypot(X - rows.spad[r, 0], Y - rows.spad[r, 1])
             + c * np.hypot(X - rows.laser[r, 0], Y - rows.laser[r, 1]) + rows.kappa[r] + gate)
        u = (t - capture.t_start_m) / capture.delta_t_m - 0.5
        i0 = np.floor(u).astype(int)
        w1 = u - i0
        for i, w in ((i0, 1 - w1), (i0 + 1, w1)):
            ok = (i >= 0) & (i < nb)
            img += np.where(ok, w * rows.H[r, np.clip(i, 0, nb - 1)], 0)
    return np.abs(img)


def hard_wall_voxels(full: bool) -> List[CaseResult]:
    import warnings

    from refnlos.imaging import reconstruct

    sc = _scene((SEGMENT,), "wall-voxels", spads=SpadArray(count=16))
    cap = batches(sc, _n(full, 50_000, 1_000_000), estimator="connect", seed=28)[1]
    res = [finite_result("hard/wall_voxels/H_finite", cap.H)]
    GATE = 2.3  # the gate at which voxels on the wall read the third-bounce signal
    # x = 1.2 (on the wall, through the SPAD points), 1.2 - 1e-6, and 1.2 + 1e-6 (behind it).
    worst, bad = 0.0, 0
    for cam in ("time-gated", "confocal"):
        for x in (1.2, 1.2 - 1e-6, 1.2 + 1e-6):
            ext = (x - 1e-7, x + 1e-7, -0.5, 0.5)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                rec = reconstruct(cap, camera=cam, filter="none", resolution=(1, 64), extent=ext,
                                  gate_time_m=GATE)
            ref = numpy_backprojection(cap, rec.x_m, rec.y_m, camera=cam, gate=GATE)
            bad += n_nonfinite(rec.image)
            scale = float(np.max(ref))
            worst = max(worst, float(np.max(np.abs(rec.image - ref))) / scale if scale > 0
                        else math.inf)
            for filt in ("phasor", "laplacian", "log"):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    r2 = reconstruct(cap, camera=cam, filter=filt, resolution=(3, 64),
                                     extent=(x - 1e-6, x + 1e-6, -0.5, 0.5), gate_time_m=GATE)
                bad += n_nonfinite(r2.image)
    res.append(CaseResult("hard/wall_voxels/backprojection", "NumPy float64 backprojection",
                          "max |I − I_ref| / max I_ref on voxels at the wall", worst, 1e-3,
                          notes="tolerance: the kernel's float32 delays (ulp 5e-7 m at 5 m) on "
                                "histograms that change by O(1) per 3 mm bin"))
    res.append(CaseResult("hard/wall_voxels/finite", "finite values",
                          "NaN/inf voxels (all filters, voxels within 1e-6 m of the wall)",
                          float(bad), 0.0))
    return res


# ------------------------------------------------------------------------------------------
# materials
# ------------------------------------------------------------------------------------------
def fresnel64(cos_i, eta):
    sin2_t = eta * eta * (1 - cos_i * cos_i)
    if sin2_t >= 1:
        return 1.0
    cos_t = math.sqrt(1 - sin2_t)
    rs = (eta * cos_i - cos_t) / (eta * cos_i + cos_t)
    rp = (eta * cos_t - cos_i) / (eta * cos_t + cos_i)
    return 0.5 * (rs * rs + rp * rp)


def kernel_fresnel(theta_i, eta, n_u=4096):
    """Reflection fraction of the engine's ``fresnel_scatter`` over a uniform grid of u (= its
    Fresnel factor F to 1/n_u), and whether all outgoing directions are finite unit vectors."""
    from types import SimpleNamespace

    from refnlos.materials.kernel import fresnel_scatter
    from refnlos.runtime.backend import types

    T = types(None)
    K = SimpleNamespace(dr=T.dr, Float=T.Float, UInt32=T.UInt32, Array2f=T.Array2f)
    th = np.repeat(np.asarray(theta_i, np.float64), n_u)
    u = np.tile((np.arange(n_u) + 0.5) / n_u, len(theta_i))
    # travel direction d hitting a surface with normal m = (0, 1) from above
    d = T.Array2f(T.Float(np.sin(th).astype(np.float32)), T.Float(-np.cos(th).astype(np.float32)))
    m = T.Array2f(T.Float(np.zeros(len(th), np.float32)), T.Float(np.ones(len(th), np.float32)))
    wo, refr = fresnel_scatter(K, d, m, T.Float(np.full(len(th), eta, np.float32)),
                               T.Float(u.astype(np.float32)))
    T.dr.eval(wo, refr)
    w = np.stack([wo[0].numpy(), wo[1].numpy()], 1).reshape(len(theta_i), n_u, 2)
    F = 1.0 - refr.numpy().reshape(len(theta_i), n_u).mean(1)
    unit = np.all(np.isfinite(w)) and np.allclose(np.linalg.norm(w, axis=-1), 1, atol=1e-5)
    return F, bool(unit)


def hard_critical_angle(full: bool) -> List[CaseResult]:
    eta = 1.5  # from glass (n = 1.5) into air: critical angle asin(1/1.5)
    tc = math.asin(1 / eta)
    offsets = np.array([-1e-2, -1e-3, -1e-4, -1e-5, 0.0, 1e-5, 1e-3])
    # the float32 direction closest to the critical angle, evaluated in float64 for the reference
    th = tc + offsets
    F, unit = kernel_fresnel(th, eta, n_u=_n(full, 4096, 65536))
    ref = []
    for t in th:
        c = float(np.float32(math.cos(t)))
        ref.append(fresnel64(c, float(np.float32(eta))))
    ref = np.array(ref)
    err = float(np.max(np.abs(F - ref)))
    return [CaseResult("hard/critical_angle/fresnel", "float64 Fresnel formula",
                       "max |F_kernel − F| at θc + (−1e-2 … 1e-3) rad", err, 2e-3,
                       notes=f"F = {np.round(F, 4).tolist()}"),
            CaseResult("hard/critical_angle/finite", "finite values",
                       "outgoing directions not finite unit vectors", 0.0 if unit else 1.0, 0.0)]


def hard_ior1(full: bool) -> List[CaseResult]:
    """An IOR-1 dielectric box between the wall and the target changes nothing (bounce window
    [3, 15] so that the two extra vertices per crossing stay inside it)."""
    seg = SEGMENT
    plain = _scene((seg,), "no-box", spads=SpadArray(count=4), bounce_max=15,
                   capture_radius_m=0.01)
    boxed = plain.replace(objects=(seg, Box(0.4, 0.6, -0.5, 0.5, material=Dielectric(ior=1.0))),
                          name="ior1-box")
    res = []
    for est_name, n in (("vicinity", _n(full, 400_000, 8_000_000)),
                        ("connect", _n(full, 400_000, 8_000_000))):
        e0, c0 = batches(plain, n, estimator=est_name, seed=31)
        e1, c1 = batches(boxed, n, estimator=est_name, seed=32)
        m0, s0 = steady_stats(e0)
        m1, s1 = steady_stats(e1)
        res.append(two_sample(f"hard/ior1/{est_name}", "the same scene without the box",
                              m1, s1, m0, s0))
        res.append(finite_result(f"hard/ior1/{est_name}/finite", c0.H, c1.H))
    return res


def hard_high_ior(full: bool) -> List[CaseResult]:
    """Very high IOR: the slab is nearly a mirror. Same seed → the same paths, except the few
    that refract: at bounce 3 (one slab reflection per path) H(n)/H(mirror) ≈ R(0°) =
    ((n − 1)/(n + 1))²; over bounces 3–6 the flux never grows from one vertex to the next.

    The ratio is taken at bounce 3 alone: in a wider window the paths that reflect off the slab
    twice (weight R(0°)² in the slab, 1 at the mirror) pull the ratio below R(0°)."""
    n = _n(full, 1_000_000, 8_000_000)

    def box(mat, bounce_max):
        # a thin slab facing the wall: incidence angles stay below ~20 degrees, where the
        # unpolarised Fresnel factor equals R(0°) to < 1e-3 for these indices
        return _scene((Box(-0.01, 0.0, -0.3, 0.3, material=mat),), "high-ior",
                      spads=SpadArray(count=4), bounce_max=bounce_max, capture_radius_m=0.01)

    e_m, _ = batches(box(Mirror(1.0), 3), n, estimator="vicinity", seed=33, tally=True)
    Hm = e_m.sum(-1)                                    # (batches, SPADs)
    res = []
    for ior in (100.0, 1000.0):
        e_d, cap = batches(box(Dielectric(ior=ior), 3), n, estimator="vicinity", seed=33,
                           tally=True)
        Hd = e_d.sum(-1)
        ratio = Hd.sum(0) / Hm.sum(0)
        # batch b of both renders uses the same random stream: the spread of the per-batch
        # ratios is the (correlated) standard error of the ratio
        per_batch = Hd / np.where(Hm > 0, Hm, np.nan)
        err = np.nanstd(per_batch, 0, ddof=1) / math.sqrt(len(Hm))
        R0 = ((ior - 1) / (ior + 1)) ** 2
        z = np.abs(ratio - R0) / (err + 1e-6)
        res.append(CaseResult(f"hard/high_ior/{ior:g}", "mirror slab × R(0°)",
                              "max |H/H_mirror − R(0°)| / standard error at bounce 3",
                              float(z.max()), K_SIGMA, k=K_SIGMA,
                              notes=f"R(0°) = {R0:.5f}, ratios {np.round(ratio, 5).tolist()} "
                                    f"± {np.round(err, 5).tolist()}"))
        _, wide = batches(box(Dielectric(ior=ior), 6), n // 4, estimator="vicinity", seed=34,
                          tally=True)
        flux = np.array(wide.metadata["flux_per_bounce"][1:])
        res.append(CaseResult(f"hard/high_ior/{ior:g}/flux", "conservation (weights ≤ 1)",
                              "max increase of the flux from one vertex to the next "
                              "(bounces 3–6)",
                              float(max(0.0, np.max(np.diff(flux)))), 1e-6))
        res.append(finite_result(f"hard/high_ior/{ior:g}/finite", cap.H, wide.H))
    return res


def hard_rough_limits(full: bool) -> List[CaseResult]:
    n = _n(full, 1_000_000, 8_000_000)

    def box(mat):
        return _scene((Box(-0.2, 0.0, -0.3, 0.3, material=mat),), "rough",
                      spads=SpadArray(count=4), capture_radius_m=0.01)

    e0, c0 = batches(box(Mirror(1.0)), n, estimator="vicinity", seed=34)
    e1, c1 = batches(box(RoughMirror(roughness=1e-3)), n, estimator="vicinity", seed=35)
    res = [two_sample("hard/rough_limits/sigma_1e-3_vs_mirror", "smooth mirror",
                      *steady_stats(e1), *steady_stats(e0)),
           finite_result("hard/rough_limits/sigma_1e-3/finite", c1.H)]
    e2, c2 = batches(box(RoughMirror(roughness=10.0)), n, estimator="vicinity", seed=36)
    e3, c3 = batches(box(RoughMirror(roughness=10.0)), n // 10, estimator="connect", seed=37)
    res += [two_sample("hard/rough_limits/sigma_10_vicinity_vs_connect",
                       "second estimator (connect: BSDF evaluation)",
                       *steady_stats(e2), *steady_stats(e3)),
            finite_result("hard/rough_limits/sigma_10/finite", c2.H, c3.H)]
    return res


# ------------------------------------------------------------------------------------------
# bins, long paths, closed rooms, big captures
# ------------------------------------------------------------------------------------------
def hard_tiny_bins(full: bool) -> List[CaseResult]:
    """Δt = 1e-5 m and N_t = 100 200: the same seed with Δt = 3 mm gives the same paths, so the
    fine histogram rebinned by 300 must equal the coarse one (up to float32 binning of deposits
    within ~1e-6 m of a coarse edge)."""
    n = _n(full, 200_000, 4_000_000)
    coarse = _scene((SEGMENT,), "coarse", spads=SpadArray(count=4), n_bins=334, t_start_m=4.8,
                    delta_t_m=3e-3)
    fine = coarse.with_capture(n_bins=334 * 300, delta_t_m=1e-5)
    from refnlos.transport import render

    cc = render(coarse, samples=n, seed=38, estimator="connect")
    cf = render(fine, samples=n, seed=38, estimator="connect")
    reb = cf.H.astype(np.float64).reshape(4, 334, 300).sum(-1)
    C = cc.H.astype(np.float64)
    l1 = float(np.abs(reb - C).sum() / C.sum())
    return [CaseResult("hard/tiny_bins/rebinned_vs_coarse", "the same render with 3 mm bins",
                       "L1(rebinned fine − coarse) / L1(coarse)", l1, 1e-4,
                       notes=f"H shape {cf.H.shape}"),
            finite_result("hard/tiny_bins/finite", cf.H)]


def corridor_scene(W=2.0, a=0.005, rho=0.5, dt=1e-3):
    """A mirror corridor of length W and half-height a in front of the wall, closed by a mirror
    end cap; the laser spot and the only SPAD at its mouth (the capture disc r = a covers the
    whole mouth), devices on the axis, first_and_last off."""
    corr = Polyline(((1.2, a), (1.2 - W, a), (1.2 - W, -a), (1.2, -a)), material=Mirror(1.0))
    nb = int(round(2 * W / dt))
    return Scene(
        name="mirror-corridor", objects=(corr,), wall=RelayWall(material=Diffuse(rho)),
        spads=SpadArray(points=((1.2, 0.0),)),
        laser=LaserDevice(origin=(0.0, 0.0), target=(1.2, 0.0)),
        sensor=SensorDevice(origin=(0.0, 0.0)),
        capture=CaptureSettings(bounce_min=3, bounce_max=100_000, delta_t_m=dt, t_start_m=2 * W,
                                n_bins=nb, first_and_last=False, estimator="vicinity",
                                capture_radius_m=a))


def corridor_expected(W, rho, a, edges):
    """float64 expectation of the corridor histogram: a path leaving the spot at angle θ
    (density cos θ / 2) returns to the mouth after OPL 2W / cos θ whatever its number of mirror
    reflections (unfolding), so H over [2W, 4W) (one round trip) is
    ρ² / (4a) · [F(t_hi) − F(t_lo)] with F(t) = sqrt(1 − (2W/t)²)."""
    F = np.sqrt(np.clip(1 - (2 * W / edges) ** 2, 0, None))
    return rho * rho / (4 * a) * np.diff(F)


def hard_mirror_corridor(full: bool) -> List[CaseResult]:

    W, a, rho, dt = 2.0, 0.005, 0.5, 1e-3
    sc = corridor_scene(W, a, rho, dt)
    n = _n(full, 100_000, 4_000_000)
    # 32 batches: the standard errors come from the batches' spread, and 8 gave a poor estimate
    # of it (the onset bin's relative error: 0.0104 … 0.0190 across seeds 39–41, 0.0192 …
    # 0.0202 with 32), so |z| reached 5.6 at seed 39 where the bin was 0.94 × its expectation
    n_b = 32
    est, cap = batches(sc, n, n_b, estimator="vicinity", seed=39)
    edges = 2 * W + dt * np.arange(sc.capture.n_bins + 1)
    tc = 0.5 * (edges[1:] + edges[:-1])
    ref = corridor_expected(W, rho, a, edges)
    H = cap.H[0].astype(np.float64)
    # mean arrival time of the per-batch histograms (its spread gives the standard error)
    means = np.array([(b[0] * tc).sum() / b[0].sum() for b in est])
    mean_t, err_t = means.mean(), means.std(ddof=1) / math.sqrt(n_b)
    mean_ref = float((ref * tc).sum() / ref.sum())
    totals = est[:, 0].sum(-1)
    tot, tot_err = totals.mean(), totals.std(ddof=1) / math.sqrt(n_b)
    onset_err = est[:, 0, 0].std(ddof=1) / math.sqrt(n_b)
    reflections = 2 * W * math.tan(math.acos(0.5)) / (2 * a)
    notes = (f"W = {W} m, a = {a} m: up to {reflections:.0f} mirror reflections per path, OPL up "
             f"to {4 * W} m; mean vertices per path {cap.metadata['vertices'] / cap.samples:.0f}. "
             f"Mean arrival {mean_t:.6f} m vs float64 {mean_ref:.6f} m.")
    return [
        CaseResult("hard/mirror_corridor/mean_arrival_time", "float64 closed form",
                   "|mean OPL − float64| (m)", float(abs(mean_t - mean_ref)),
                   max(K_SIGMA * err_t, 5e-4), k=K_SIGMA, notes=notes),
        CaseResult("hard/mirror_corridor/total", "float64 closed form", "|z| of ΣH",
                   float(abs(tot - ref.sum()) / tot_err), K_SIGMA, k=K_SIGMA),
        CaseResult("hard/mirror_corridor/onset_bin", "float64 closed form (bin [2W, 2W + Δt))",
                   "|z| of the first bin", float(abs(H[0] - ref[0]) / onset_err), K_SIGMA,
                   k=K_SIGMA,
                   notes=f"The first bin holds {ref[0] / ref.sum():.3f} of the mass (H/H_ref = "
                         f"{H[0] / ref[0]:.4f}); a timing offset δ would change it by about "
                         f"δ/(2Δt) relative."),
        finite_result("hard/mirror_corridor/finite", cap.H)]


def room_scene(k_min, k_max, n_bins=4000, dt=0.01):
    room = Polyline(((1.2, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.2, -1.0)), material=Diffuse(1.0))
    return Scene(name="albedo-1 room", objects=(room,), wall=RelayWall(material=Diffuse(1.0)),
                 spads=SpadArray(count=4), bounds=SceneBounds(half_size=(2.0, 1.5)),
                 capture=CaptureSettings(bounce_min=k_min, bounce_max=k_max, n_bins=n_bins,
                                         t_start_m=0.0, delta_t_m=dt))


def hard_albedo1_room(full: bool) -> List[CaseResult]:
    """A closed room (relay wall + 3 walls), every surface albedo 1. No light is lost, so the
    flux arriving at every vertex is exactly 1; after enough bounces the radiosity is uniform,
    B = 1/P per bounce (P = perimeter), so the radiance of one bounce is L = B/2 = 1/(2P)."""
    P = 2 * 2.2 + 2 * 2.0
    n = _n(full, 200_000, 4_000_000)
    est, cap = batches(room_scene(10, 10), n, estimator="connect", seed=40, tally=True)
    m, e = steady_stats(est)
    # connect records bounce 10 from vertex 9, so paths end at vertex 9
    flux = np.array(cap.metadata["flux_per_bounce"][1:10])
    res = [CaseResult("hard/albedo1_room/flux", "energy conservation (albedo 1, closed)",
                      "max |flux at vertex k − 1|, k = 1..9", float(np.max(np.abs(flux - 1))),
                      1e-6),
           CaseResult("hard/albedo1_room/uniform_radiance", "uniform radiosity 1/(2P)",
                      "max |H·2P − 1| at bounce 10", float(np.max(np.abs(m * 2 * P - 1))),
                      0.01 + K_SIGMA * float(np.max(e * 2 * P)),
                      notes=f"H·2P = {np.round(m * 2 * P, 4).tolist()}"),
           finite_result("hard/albedo1_room/finite", cap.H)]
    # Bounces 10..30 in one render: each bounce's radiance is the uniform 1/(2P) (the room is
    # closed and lossless, and bounce 10 is already uniform to the 1 % of uniform_radiance), so
    # the time-integrated sum is (K − 9)/(2P) exactly, given a time window that holds every
    # path of ≤ K bounces: K segments of at most the room's diagonal (2.97 m) → 100 m window.
    K = 30
    diag = math.hypot(2.2, 2.0)
    nb, dt = 1000, 0.1
    assert nb * dt > K * diag
    est, cap = batches(room_scene(10, K, n_bins=nb, dt=dt), n // 4, estimator="connect",
                       seed=41)
    m, e = steady_stats(est)
    per = m * 2 * P / (K - 9)
    err = e * 2 * P / (K - 9)
    res.append(CaseResult(
        "hard/albedo1_room/bounded_total", "sum rule: (K − 9) bounces of uniform radiance",
        f"max_s |ΣH(bounces 10..{K})·2P / {K - 9} − 1|", float(np.max(np.abs(per - 1))),
        0.01 + K_SIGMA * float(np.max(err)), k=K_SIGMA,
        notes=(f"ΣH·2P / {K - 9} = {np.round(per, 4).tolist()} (SE {float(np.max(err)):.1e}, "
               f"16 batches); window {nb * dt:g} m > {K} × {diag:.2f} m, so no path of ≤ {K} "
               "bounces leaves it. Tolerance: the 1 % uniformity of bounce 10 (case "
               "uniform_radiance) + 4 SE. Before: max_s ΣH(3..30)·2P / 28 ≤ 1.5, with a 40 m "
               "window that cut late bounces off (measured 0.77).")))
    res.append(finite_result("hard/albedo1_room/finite_30", cap.H))
    return res


def hard_exhaustive_128(full: bool) -> List[CaseResult]:
    """A 128 × 128 exhaustive capture equals the stack of 128 single captures (one per laser
    spot, laser aimed at it) statistically: per-(laser, SPAD) steady-state values agree."""

    n_l = 128
    sp = SpadArray(count=128)
    ex = _scene((SEGMENT,), "exhaustive", spads=sp, mode="exhaustive", n_bins=200,
                t_start_m=4.8, delta_t_m=0.01)
    # 8 batches of n/8 paths: below ~1000 paths per batch the per-batch steady-state values are
    # too heavy-tailed for the Student-t statistic (measured: mean z² 2.2 at n = 1600, 1.25 at
    # n = 8000).
    n = _n(full, 8_000, 20_000)
    est, cap = batches(ex, n, 8, estimator="connect", seed=42)
    mE, eE = steady_stats(est)              # (128, 128)
    rows = range(0, n_l, 8) if not full else range(n_l)
    spots = cap.laser_points
    zs, nonfinite = [], n_nonfinite(cap.H)
    for l in rows:
        single = ex.replace(laser=LaserDevice(origin=ex.laser.origin, target=tuple(spots[l])))
        e1, c1 = batches(single.with_capture(mode="single"), n, 8, estimator="connect",
                         seed=1000 + l)
        m1, s1 = steady_stats(e1)
        nonfinite += n_nonfinite(c1.H)
        zs.append((mE[l] - m1) / (np.hypot(eE[l], s1) + 1e-30))
    zs = np.concatenate(zs)
    chi2 = float(np.mean(zs ** 2))
    # 8 batches: z follows roughly a Student t with 7 dof, variance 7/5
    return [CaseResult("hard/exhaustive_128/chi2", "stack of single captures",
                       "mean z² over (laser, SPAD) pairs (Student-t(7) variance 1.4)", chi2, 2.0,
                       notes=f"H shape {cap.H.shape}, {len(zs)} pairs compared, max |z| "
                             f"{np.max(np.abs(zs)):.2f}"),
            CaseResult("hard/exhaustive_128/finite", "finite values", "NaN/inf entries",
                       float(nonfinite), 0.0)]


# ------------------------------------------------------------------------------------------
# registration
# ------------------------------------------------------------------------------------------
HARD_CASES = {
    "vertices": hard_vertices, "grazing": hard_grazing, "coincident": hard_coincident,
    "degenerate": hard_degenerate, "spad_wall_ends": hard_spad_wall_ends,
    "laser_wall_end": hard_laser_wall_end, "wall_voxels": hard_wall_voxels,
    "critical_angle": hard_critical_angle, "ior1": hard_ior1, "high_ior": hard_high_ior,
    "rough_limits": hard_rough_limits, "tiny_bins": hard_tiny_bins,
    "mirror_corridor": hard_mirror_corridor, "albedo1_room": hard_albedo1_room,
    "exhaustive_128": hard_exhaustive_128,
}


def _register(name, fn):
    def run(full: bool, out: Path):
        t0 = time.perf_counter()
        res = fn(full)
        dt = time.perf_counter() - t0
        for r in res:
            r.seconds = dt / len(res)
        return res

    run.__name__ = f"case_hard_{name}"
    case(f"hard/{name}")(run)


for _name, _fn in HARD_CASES.items():
    _register(_name, _fn)
