"""refnlos versus mitransient on an all-Lambertian scene (Flatland's Line, one diffuse segment,
bounce window [3, 3], 64 SPADs × 3333 bins).

Both simulate the same z-invariant 3D scene (REFERENCE §7): refnlos with
``render(..., extruded=True)`` (per-segment line-source delays; falls back to the flatland render
when the engine has no extruded mode, whose steady state is the same), mitransient through
``validation.extruded_mitsuba.render_extruded`` (20 m tall extrusion, ``transient_path``,
``max_depth = 3``) at increasing samples per SPAD.

- **Steady state** (time-integrated H per SPAD): reference = the analytic third bounce
  (``third_bounce_steady``; for mitransient the finite-height version
  ``third_bounce_steady_finite_height``, so neither curve carries a bias). refnlos's curves
  (its default estimator, ``auto`` = the bounce-3 quadrature, and plain ``connect``, Monte
  Carlo against Monte Carlo) are the flatland render, whose time integral is the z-invariant 3D steady state exactly (the
  extruded transient has a heavy delay tail, ∝ τ⁻⁴, part of which leaves the 10 m window).
- **Transient** H[s, t] (only with the extruded mode): reference = one long refnlos extruded
  ``connect`` render; its own error, from two independent halves, is recorded as ``ref_error``
  and removed in quadrature from the measured errors (``transient_error``; raw values are
  kept). refnlos's curves: its default (``auto`` = the extruded bounce-3 quadrature) and plain
  ``connect``.

Every refnlos call of the compared curves renders a new scene: each setup cache (memory and
disk) is emptied before it (:func:`_new_scene`), so a time is what computing the answer costs,
not a lookup (issue #32). The ``*_cached`` curves re-render the warm-up's scene with its stored
quadrature H; they are reported apart, as "cached: lookup", with no target and no ratio.

The Bunny (:func:`test_refnlos_vs_mitransient_bunny`: 779 segments, 128 SPADs, bounce 3)
compares the same way: the steady state against a long refnlos ``connect`` render (the
analytic value has no occlusion), the transient against a long extruded render; mitransient's reference is that render × κ, κ the
finite-height factor of the unoccluded analytic steady state at ±10 m (≈ 0.998).

Times are wall-clock per call, each point after one untimed warm-up call at that point's own
size (refnlos paths, mitransient spp: no recompile inside the timed calls, the same for both
tools); each point is the median over REPEATS seeds (SHORT_REPEATS = 11 while its warm-up
call took < 0.5 s), min–max recorded. "time to 1 % / 5 %" interpolates the curves (log-log).

mitransient's settings, the fairest we know: ``transient_path`` (the only mitransient
integrator that is unbiased here, ``transient_nlos_path`` over-counts area emitters, REFERENCE
§7), ``max_depth = 3`` (bounce 3 only, like refnlos's window), the laser as a 1 mm Lambertian
strip emitter sampled by area. The steady-state curve is measured at STEADY_HALF_HEIGHTS_M and
the fastest is mitransient's figure: its reference is the finite-height analytic steady state at
that height, so every height is unbiased and a shorter strip wastes fewer emitter samples. The
transient needs the extrusion to hold every path that arrives inside the time window t_max:
a surface point at height |z| > h_min = √(t_max² − (2 d)²) (d = the hidden geometry's distance
from the wall) arrives after t_max, so HALF_HEIGHT_M = 10 m ≥ h_min (9.7 m for the Line) is
the smallest round height that is unbiased for the transient.
"""
import time

import numpy as np
import pytest

import refnlos
from _common import (REPEATS, SMOKE, interp_time_to, median, new_scene as _new_scene, rel_l2,
                     reps_for, scene, shrink, size, with_capture)

HALF_HEIGHT_M = 10.0
STEADY_HALF_HEIGHTS_M = size((10.0, 2.0, 0.5), (10.0, 0.5))
TIME_CAP_S = size(8.0, 0.05)        # stop a curve once one call takes longer than this
R_N0, R_NMAX = size(250, 200), size(250 * 4**9, 800)
M_SPP0, M_SPPMAX = size(256, 16), size(1 << 20, 32)
REF_PATHS = size(20_000_000, 2_000)
STOP = size(0.003, 10.0)


#: (summary quantity, refnlos curve): the default estimator (auto) and plain connect, steady
#: (the flatland render) and transient (extruded). Every one of these calls renders a new
#: scene: each setup cache (memory and disk: quadrature H, occluder lists, direction cells,
#: BVH, prepared scene) is emptied before it, so its time is the computation of the answer
#: (issue #32). "cached: lookup" rows re-render the scene of the warm-up call with its stored
#: quadrature H: a lookup, reported apart, never a target nor a ratio against mitransient.
QUANTITIES = (("steady", "refnlos_steady"), ("steady (connect)", "refnlos_steady_connect"),
              ("transient", "refnlos_transient"),
              ("transient (connect)", "refnlos_transient_connect"),
              ("steady (auto, cached: lookup)", "refnlos_steady_cached"),
              ("transient (auto, cached: lookup)", "refnlos_transient_cached"))


def _transient_curves(sc, ref, corrected):
    """The three refnlos transient curves of ``sc`` against ``ref`` (``corrected``: the error
    with the reference's own removed): auto and connect, each call a new scene (every setup
    cache emptied before it), and auto re-rendering its cached quadrature ("cached: lookup")."""
    def with_(estimator, new_scene=True):
        def fn(n, seed):
            with _new_scene(new_scene):
                H = refnlos.render(sc, samples=n, estimator=estimator, threads=2, seed=seed,
                                   extruded=True).H
            e = rel_l2(H, ref)
            return {"transient_error_raw": e, "transient_error": corrected(e)}
        return fn

    return {"refnlos_transient": _curve(with_("auto"), R_N0, R_NMAX, "transient_error"),
            "refnlos_transient_cached": _curve(with_("auto", False), R_N0, R_NMAX,
                                               "transient_error"),
            "refnlos_transient_connect": _curve(with_("connect"), 4 * R_N0, R_NMAX,
                                                "transient_error")}


def _quadrature_sizes():
    """Sizes and host time of the last extruded quadrature (the last "new scene" call)."""
    from refnlos.transport import deterministic

    return dict(deterministic.last_extruded)


def _scene():
    sc = with_capture(scene("line"), bounce_min=3, bounce_max=3)
    return shrink(sc)


def _has_extruded(sc) -> bool:
    try:
        refnlos.render(sc, samples=10, estimator="connect", threads=2, extruded=True)
        return True
    except TypeError:
        return False


def _curve(fn, n0, nmax, key):
    """Error/time points of ``fn(n, seed) -> {error name: value}`` for n = n0·4^k, until the
    ``key`` error is below STOP or one call takes longer than TIME_CAP_S."""
    pts = []
    n = n0
    while n <= nmax:
        t_warm = time.perf_counter()
        fn(n, 1)                  # warm-up at this point's own size (not in the median)
        t_warm = time.perf_counter() - t_warm
        errs, times = {}, []
        # repeats from the warm-up's duration at this size (an upper bound: it may compile)
        for rep in range(reps_for(t_warm)):
            t0 = time.perf_counter()
            e = fn(n, 2000 + rep)
            times.append(time.perf_counter() - t0)
            for k, v in e.items():
                errs.setdefault(k, []).append(v)
        p = dict(samples=n, time_s=median(times), times=times)
        for k, v in errs.items():
            p[k] = median(v)
            p[k + "_runs"] = v
        pts.append(p)
        if p[key] < STOP or p["time_s"] > TIME_CAP_S:
            break
        n *= 4
    return pts


def test_refnlos_vs_mitransient(record):
    pytest.importorskip("mitsuba")
    from validation import analytic
    from validation import extruded_mitsuba as em

    sc = _scene()
    ref_steady = analytic.third_bounce_steady(sc)
    t_max = sc.capture.t_start_m + sc.capture.n_bins * sc.capture.delta_t_m
    d_wall = _min_wall_distance(sc)
    h_min = float(np.sqrt(max(t_max ** 2 - (2 * d_wall) ** 2, 0.0)))
    extruded = _has_extruded(sc)

    ref_H, ref_err = None, None
    if extruded:
        ref_H, ref_err = _two_halves(sc, REF_PATHS, (77, 78), extruded=True)

    def corrected(e):
        """Error against the true H: the reference's own (independent) error removed in
        quadrature, E|H − ref|² = |H − H*|² + |ref − H*|²."""
        return float(np.sqrt(max(e * e - ref_err * ref_err, 0.0)))

    # steady state: the flatland render (its time integral is the 3D steady state exactly,
    # REFERENCE §7; the extruded transient's heavy delay tail leaves the 10 m window), with
    # refnlos's default estimator (auto: the bounce-3 quadrature) and with plain connect
    # (Monte Carlo against Monte Carlo)
    def refnlos_steady_with(estimator, new_scene=True):
        def fn(n, seed):
            with _new_scene(new_scene):
                H = refnlos.render(sc, samples=n, estimator=estimator, threads=2, seed=seed).H
            return {"steady_error": rel_l2(H.sum(-1), ref_steady)}
        return fn

    def mitsuba_fn_at(h, transient):
        ref_fh = em.third_bounce_steady_finite_height(sc, h)

        def fn(spp, seed):
            tr, st = em.render_extruded(sc, spp=spp, seed=seed, return_steady=True,
                                        max_depth=3, half_height_m=h)
            out = {"steady_error": rel_l2(st, ref_fh)}
            if transient and ref_H is not None:
                e = rel_l2(tr, ref_H)
                out.update(transient_error_raw=e, transient_error=corrected(e))
            return out
        return fn

    curves = {"refnlos_steady": _curve(refnlos_steady_with("auto"), R_N0, R_NMAX,
                                       "steady_error"),
              "refnlos_steady_cached": _curve(refnlos_steady_with("auto", False), R_N0,
                                              R_NMAX, "steady_error"),
              "refnlos_steady_connect": _curve(refnlos_steady_with("connect"), R_N0, R_NMAX,
                                               "steady_error")}
    if extruded:
        curves.update(_transient_curves(sc, ref_H, corrected))
    # the transient (and its steady state) at the smallest height unbiased for the window
    curves["mitransient"] = _curve(mitsuba_fn_at(HALF_HEIGHT_M, True), M_SPP0, M_SPPMAX,
                                   "steady_error")
    steady_by_height = {HALF_HEIGHT_M: curves["mitransient"]}
    for h in STEADY_HALF_HEIGHTS_M:
        if h != HALF_HEIGHT_M:
            steady_by_height[h] = _curve(mitsuba_fn_at(h, False), M_SPP0, M_SPPMAX,
                                         "steady_error")
            curves[f"mitransient_steady_h{h:g}"] = steady_by_height[h]

    def t_to(curve, ek, target):
        c = [p for p in curve if p.get(ek) is not None]
        return interp_time_to([p[ek] for p in c], [p["time_s"] for p in c], target)

    # mitransient's best steady height: the fastest to 1 % (else to 5 %, else the lowest error)
    def best_key(h):
        c = steady_by_height[h]
        t1, t5 = t_to(c, "steady_error", 0.01), t_to(c, "steady_error", 0.05)
        return (t1 is None, t1 or 0, t5 is None, t5 or 0, min(p["steady_error"] for p in c))
    best_h = min(steady_by_height, key=best_key)

    summary, last_measured = {}, {}
    for quantity, rkey in QUANTITIES:
        rc = curves.get(rkey)
        if rc is None:
            continue
        transient = quantity.startswith("transient")
        ek = "transient_error" if transient else "steady_error"
        m_curve = curves["mitransient"] if transient else steady_by_height[best_h]
        mc = [p for p in m_curve if p.get(ek) is not None]
        # the ratio at mitransient's largest measured point, no extrapolation: its error there
        # and the time refnlos's measured curve needs for that error
        last = mc[-1] if mc else None
        tr_last = (interp_time_to([p[ek] for p in rc], [p["time_s"] for p in rc], last[ek])
                   if last else None)
        last_measured[quantity] = dict(
            error=last[ek] if last else None, mitransient_s=last["time_s"] if last else None,
            mitransient_spp=last["samples"] if last else None, refnlos_s=tr_last,
            ratio=(last["time_s"] / tr_last) if (last and tr_last) else None,
            half_height_m=HALF_HEIGHT_M if transient else best_h)
        for target in (0.05, 0.01):
            tr = interp_time_to([p[ek] for p in rc], [p["time_s"] for p in rc], target)
            tm = interp_time_to([p[ek] for p in mc], [p["time_s"] for p in mc], target)
            summary[f"{quantity}@{target:g}"] = dict(
                refnlos_s=tr, mitransient_s=tm,
                half_height_m=HALF_HEIGHT_M if transient else best_h,
                ratio=(tm / tr) if (tr and tm) else None,
                mitransient_extrapolated_s=_extrapolate([p[ek] for p in mc],
                                                        [p["time_s"] for p in mc], target),
                refnlos_extrapolated_s=_extrapolate([p[ek] for p in rc],
                                                    [p["time_s"] for p in rc], target))
    record.update(extruded_quadrature=_quadrature_sizes())
    record.update(kind="mitransient", scene=sc.name, extruded=extruded, runs=REPEATS,
                  runs_short=reps_for(None), half_height_m=HALF_HEIGHT_M,
                  steady_half_heights_m=list(STEADY_HALF_HEIGHTS_M), best_steady_half_height_m=best_h,
                  transient_min_half_height_m=h_min, t_max_m=t_max,
                  settings="transient_path, max_depth 3, 1 mm strip emitter (area sampling), "
                           "warm-up at every point's size",
                  ref_paths=REF_PATHS if extruded else None, ref_error=ref_err,
                  curves=curves, summary=summary, last_measured=last_measured,
                  n_spads=sc.spads.count,
                  n_bins=sc.capture.n_bins)
    assert all(curves.values())
    if not SMOKE:
        for c in curves.values():
            k = "transient_error" if "transient_error" in c[0] and "steady_error" not in c[0] \
                else "steady_error"
            assert len(c) == 1 or c[-1][k] < c[0][k]   # one point: below STOP at once


def _two_halves(sc, paths, seeds, **kw):
    """(reference H, its own relative L2 error): the mean of two independent connect renders
    of paths / 2 each; ‖a − b‖ / 2 has the standard deviation of the mean."""
    a, b = (refnlos.render(sc, samples=paths // 2, estimator="connect", threads=2, seed=s,
                           **kw).H.astype(np.float64) for s in seeds)
    ref = 0.5 * (a + b)
    return ref, float(np.linalg.norm(a - b) / (2 * np.linalg.norm(ref)))


def _min_wall_distance(sc) -> float:
    """Smallest distance of the hidden geometry's end points from the relay wall's line (both
    legs of a bounce-3 path are at least this long)."""
    from refnlos.scene.geometry import flatten_scene

    g = flatten_scene(sc)
    w0 = np.asarray(sc.wall.p0, float)
    nrm = np.asarray(sc.wall.normal, float)
    pts = np.concatenate([np.asarray(g.p0, float), np.asarray(g.p1, float)])
    d = np.abs((pts - w0) @ nrm)
    d = d[d > 1e-6]                       # the wall itself
    return float(d.min()) if len(d) else 0.0


def _extrapolate(errors, times, target):
    """Time to ``target`` from an error ∝ time^(-1/2) fit through the last point (only used
    when the curve itself does not reach ``target``)."""
    if not errors or min(errors) <= target:
        return None
    return float(times[-1] * (errors[-1] / target) ** 2)


BUNNY_REF_PATHS = size(2_000_000, 4_000)
KAPPA_SPADS = size(16, 2)


def _bunny():
    from _common import with_spads

    return shrink(with_capture(with_spads(scene("bunny"), 128), bounce_min=3, bounce_max=3),
                  n_spads=16)


def _kappa(sc, half_height_m):
    """Finite-height factor per SPAD, finite(h) / infinite steady state of the unoccluded
    analytic third bounce, computed on KAPPA_SPADS SPADs over the same span and interpolated
    linearly in the SPAD position (κ is smooth along the wall; the full set costs minutes)."""
    import dataclasses

    from validation import analytic
    from validation import extruded_mitsuba as em

    few = dataclasses.replace(sc, spads=dataclasses.replace(sc.spads, count=min(
        KAPPA_SPADS, sc.spads.count), points=None))
    k = em.third_bounce_steady_finite_height(few, half_height_m) / \
        analytic.third_bounce_steady(few)
    t = np.asarray(sc.wall.tangent, float)
    u_few = np.asarray(few.spads.positions(), float) @ t
    u = np.asarray(sc.spads.positions(), float) @ t
    o = np.argsort(u_few)
    return np.interp(u, u_few[o], np.asarray(k, float)[o])


def test_refnlos_vs_mitransient_bunny(record):
    """The Bunny (occluding, 779 segments, 128 SPADs), bounce 3: steady state (refnlos's
    default, auto, and connect) and transient (refnlos extruded connect; reference a long
    extruded render) against mitransient at ±10 m (transient_path, max_depth 3)."""
    import importlib.util

    pytest.importorskip("mitsuba")
    if importlib.util.find_spec("mitransient") is None:   # importing it needs a variant set
        pytest.skip("mitransient is not installed")
    from validation import extruded_mitsuba as em

    sc = _bunny()
    half = BUNNY_REF_PATHS // 2
    a = refnlos.render(sc, samples=half, estimator="connect", threads=2, seed=77).H
    b = refnlos.render(sc, samples=half, estimator="connect", threads=2, seed=78).H
    sa, sb = (np.asarray(x, np.float64).sum(-1) for x in (a, b))
    ref = 0.5 * (sa + sb)
    ref_err = float(np.linalg.norm(sa - sb) / (2 * np.linalg.norm(ref)))
    kappa = _kappa(sc, HALF_HEIGHT_M)
    # transient reference: a long refnlos extruded render (line-source delays), two halves
    ref_t, ref_err_t = _two_halves(sc, BUNNY_REF_PATHS, (79, 80), extruded=True)
    t_max = sc.capture.t_start_m + sc.capture.n_bins * sc.capture.delta_t_m
    h_min = float(np.sqrt(max(t_max ** 2 - (2 * _min_wall_distance(sc)) ** 2, 0.0)))

    def corrected(e, err=None):
        err = ref_err if err is None else err
        return float(np.sqrt(max(e * e - err * err, 0.0)))

    def refnlos_with(estimator, new_scene=True):
        def fn(n, seed):
            with _new_scene(new_scene):
                H = refnlos.render(sc, samples=n, estimator=estimator, threads=2, seed=seed).H
            e = rel_l2(np.asarray(H, np.float64).sum(-1), ref)
            return {"steady_error_raw": e, "steady_error": corrected(e)}
        return fn

    def mitsuba(spp, seed):
        tr, st = em.render_extruded(sc, spp=spp, seed=seed, return_steady=True, max_depth=3,
                                    half_height_m=HALF_HEIGHT_M)
        e = rel_l2(st, kappa * ref)
        et = rel_l2(tr, ref_t)
        return {"steady_error_raw": e, "steady_error": corrected(e),
                "transient_error_raw": et, "transient_error": corrected(et, ref_err_t)}

    curves = {"refnlos_steady": _curve(refnlos_with("auto"), R_N0, R_NMAX, "steady_error"),
              "refnlos_steady_cached": _curve(refnlos_with("auto", False), R_N0, R_NMAX,
                                              "steady_error"),
              "refnlos_steady_connect": _curve(refnlos_with("connect"), R_N0, R_NMAX,
                                               "steady_error"),
              **_transient_curves(sc, ref_t, lambda e: corrected(e, ref_err_t)),
              "mitransient": _curve(mitsuba, M_SPP0, M_SPPMAX, "steady_error")}

    def t_to(c, ek, target):
        return interp_time_to([p[ek] for p in c], [p["time_s"] for p in c], target)

    summary, last_measured = {}, {}
    mc = curves["mitransient"]
    for quantity, rkey in QUANTITIES:
        rc = curves[rkey]
        ek = "transient_error" if quantity.startswith("transient") else "steady_error"
        last = mc[-1]
        tr_last = t_to(rc, ek, last[ek])
        last_measured[quantity] = dict(
            error=last[ek], mitransient_s=last["time_s"],
            mitransient_spp=last["samples"], refnlos_s=tr_last,
            ratio=(last["time_s"] / tr_last) if tr_last else None, half_height_m=HALF_HEIGHT_M)
        for target in (0.05, 0.01):
            tr, tm = t_to(rc, ek, target), t_to(mc, ek, target)
            summary[f"{quantity}@{target:g}"] = dict(
                refnlos_s=tr, mitransient_s=tm, half_height_m=HALF_HEIGHT_M,
                ratio=(tm / tr) if (tr and tm) else None,
                mitransient_extrapolated_s=_extrapolate([p[ek] for p in mc],
                                                        [p["time_s"] for p in mc], target),
                refnlos_extrapolated_s=_extrapolate([p[ek] for p in rc],
                                                    [p["time_s"] for p in rc], target))
    record.update(extruded_quadrature=_quadrature_sizes())
    record.update(kind="mitransient_bunny", scene=sc.name, runs=REPEATS,
                  runs_short=reps_for(None), half_height_m=HALF_HEIGHT_M,
                  kappa_min=float(kappa.min()), kappa_max=float(kappa.max()),
                  settings="transient_path, max_depth 3, 1 mm strip emitter (area sampling), "
                           "warm-up at every point's size",
                  ref_paths=BUNNY_REF_PATHS, ref_error=ref_err, ref_error_transient=ref_err_t,
                  transient_min_half_height_m=h_min, t_max_m=t_max, curves=curves,
                  summary=summary,
                  last_measured=last_measured, n_spads=sc.spads.count, n_bins=sc.capture.n_bins)
    assert all(curves.values())
    if not SMOKE:
        assert mc[-1]["steady_error"] < mc[0]["steady_error"]
        assert curves["refnlos_steady"][0]["steady_error"] < 0.01   # the quadrature
